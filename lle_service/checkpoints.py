"""What a training checkpoint folder holds besides RLlib's files, and how to load its module.

``lle-service train`` writes ``lle_service.json`` next to RLlib's checkpoint: the resolved
experiment (so analysis commands rebuild the same env) and the MLflow run it belongs to (so
they log their artifacts to that run). No secrets: the tracking URI is stored redacted.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lle_service.config import Experiment

METADATA_FILE = "lle_service.json"
MODULE_SUBDIR = Path("learner_group") / "learner" / "rl_module" / "default_policy"


def write_checkpoint_metadata(
    path: Path, experiment: Experiment, *, run_id: str | None, tracking_uri: str | None
) -> None:
    meta = {"experiment": experiment.model_dump(mode="json"), "run_id": run_id,
            "tracking_uri": tracking_uri}
    (path / METADATA_FILE).write_text(json.dumps(meta, indent=2))


def read_checkpoint_metadata(path: str | Path) -> dict[str, Any]:
    meta_path = Path(path) / METADATA_FILE
    if not meta_path.exists():
        raise FileNotFoundError(
            f"{path}: not an lle-service checkpoint (no {METADATA_FILE}); pass the folder "
            "`lle-service train` printed as 'checkpoint'"
        )
    return json.loads(meta_path.read_text())


def load_checkpoint(path: str | Path) -> tuple[Any, Experiment, dict[str, Any]]:
    """(the learner's RLModule, the experiment, the metadata) of a training checkpoint."""
    from ray.rllib.core.rl_module.rl_module import RLModule

    meta = read_checkpoint_metadata(path)
    module_dir = Path(path) / MODULE_SUBDIR
    if not module_dir.exists():
        raise FileNotFoundError(f"{path}: no RLModule under {MODULE_SUBDIR}")
    module = RLModule.from_checkpoint(str(module_dir.resolve()))
    return module, Experiment.model_validate(meta["experiment"]), meta
