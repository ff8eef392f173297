"""lle-service: SAC-LLE experiment orchestration (RLlib + Ray Tune + MLflow)."""

__version__ = "0.1.0"
