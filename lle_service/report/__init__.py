"""``lle-service report``: the paper's figures and tables regenerated from MLflow.

    lle-service report --experiment NAME | --sweep-id ID [--tracking-uri URI] [--out DIR]
                       [--metric KEY] [--grid-points N] [--no-checkpoints] [--no-log] ...

Reads the training runs of an experiment (or of a sweep, by its ``sweep_id`` tag), writes a
self-contained folder (``index.html`` embedding PNG figures by relative path, CSV tables
under ``tables/``) and logs it as the artifacts (``report/``) of a new run tagged
``lle_service.report=1`` in the same experiment. Sections: learning curves (and success
rates) per environment, rliable aggregates and probabilities of improvement, the fusion and
regularizer ablations, hyperparameter sensitivity, local reconstruction error and attention
maps from checkpoints, and a compute table. Only FINISHED runs that logged the metric are
averaged; every other run is listed with the reason it was left out. The statistical
definitions are in :mod:`lle_service.report.stats`, the checkpoint analyses in
:mod:`lle_service.report.checkpoints`.

Modules: ``commands`` (CLI: report, attention), ``build`` (``build_report``), ``context``
(options and what sections share), ``selection`` (which runs are averaged), ``sections`` and
``checkpoint_section`` (the page's sections), ``data`` (MLflow reads), ``stats`` (numbers),
``plots`` (figures), ``page`` (HTML and CSV), ``checkpoints`` and ``attention`` (analyses of a
trained module). The report sits beside ``orchestration`` and never imports it.
"""
