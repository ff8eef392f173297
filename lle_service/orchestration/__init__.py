"""The orchestration layer: runs experiments. ``training`` (one run end to end), ``sweep``
(a grid as one Ray Tune experiment), ``jobs`` (sweeps as Ray jobs on a cluster) and
``commands`` (their command line). Never imports ``lle_service.report``."""
