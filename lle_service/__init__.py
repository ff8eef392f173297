"""lle-service: SAC-LLE experiment orchestration (RLlib + Ray Tune + MLflow).

Layers, top down (docs/design.md "Layers"): ``cli`` -> ``orchestration`` (train, sweep,
submit) and ``report`` side by side -> ``builder`` -> ``rllib_models``, ``envs``,
``tracking``, ``checkpoints``, ``rollout``, ``config``."""

__version__ = "0.1.0"
