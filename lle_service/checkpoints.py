"""What a checkpoint folder holds besides RLlib's files, and how analysis commands load it.

Every checkpoint the service writes (``lle-service train``'s final one and every Tune trial
checkpoint of ``lle-service sweep``) gets two files of ours next to RLlib's:

* ``module_state.pt``: the learner's RL module state, a flat ``{name: tensor}`` dict saved
  with ``torch.save``; read back with ``torch.load(weights_only=True)``, whose restricted
  unpickler rebuilds tensors and plain containers only and refuses every other global;
* ``lle_service.json``: the resolved experiment (so analysis rebuilds the same module and
  env), the MLflow run it belongs to, the tracking URI (redacted), and the weights file's
  size and SHA-256 (integrity against truncated copies; not authenticity: whoever can write
  the folder can rewrite both files).

Analysis commands (``lle-service attention``, the checkpoint section of ``lle-service
report``) load only these two files: the module class and its ``model_config`` come from our
config (``lle_service.builder``), the spaces from the env registry, and the state dict is
loaded with ``strict=True``. RLlib's own files (``*.pkl``: cloudpickle of classes, connector
state, optimizer state) are never opened here: unpickling them runs whatever code whoever
wrote the folder or the MLflow artifact put in them (docs/security.md).
Resuming a sweep from its own Tune storage still restores RLlib's checkpoints: that storage
is trusted (docs/security.md).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from lle_service.config import Experiment

METADATA_FILE = "lle_service.json"
WEIGHTS_FILE = "module_state.pt"
WEIGHTS_FORMAT = "torch-state-dict-weights-only"
#: Metadata files are a few kB; anything far larger is not ours (no unbounded read).
_MAX_METADATA_BYTES = 16 * 2**20


class CheckpointError(ValueError):
    """A checkpoint folder that analysis cannot load (one line for the user)."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(2**20), b""):
            digest.update(block)
    return digest.hexdigest()


def module_state(algo: Any) -> dict[str, Any]:
    """The learner's RL module state as ``{name: tensor}`` (CPU), via RLlib's public
    ``LearnerGroup.get_weights`` (numpy arrays, also from remote learners)."""
    import numpy as np
    import torch
    from ray.rllib.core import DEFAULT_MODULE_ID

    weights = algo.learner_group.get_weights(module_ids=[DEFAULT_MODULE_ID])[DEFAULT_MODULE_ID]
    return {name: torch.from_numpy(np.ascontiguousarray(value)) for name, value in weights.items()}


def write_checkpoint_files(
    path: Path, algo: Any, experiment: Experiment, *, run_id: str | None,
    tracking_uri: str | None,
) -> dict[str, Any]:
    """Write ``module_state.pt`` and ``lle_service.json`` into the checkpoint folder
    ``path`` (next to RLlib's files); returns the metadata. ``tracking_uri`` is redacted
    again here, so no caller can store a credential by mistake."""
    return _write_files(path, module_state(algo), experiment, run_id=run_id,
                        tracking_uri=tracking_uri)


#: Where a batched seed's checkpoint keeps its RLModule (``RLModule.from_checkpoint``).
RL_MODULE_DIR = "rl_module"


def write_module_checkpoint(
    path: Path, module: Any, state: dict[str, Any], experiment: Experiment, *,
    run_id: str | None, tracking_uri: str | None,
) -> dict[str, Any]:
    """A checkpoint of one module (a seed of a batched trial, ``orchestration.seed_batch``):
    ``module_state.pt`` (``state``: its own tensors) and ``lle_service.json``, as
    ``write_checkpoint_files`` writes them, and the module's own RLlib checkpoint under
    ``rl_module/`` (``RLModule.from_checkpoint`` loads it)."""
    module.save_to_path(str(path / RL_MODULE_DIR))
    return _write_files(path, state, experiment, run_id=run_id, tracking_uri=tracking_uri)


def _write_files(path: Path, state: dict[str, Any], experiment: Experiment, *,
                 run_id: str | None, tracking_uri: str | None) -> dict[str, Any]:
    import torch

    from lle_service.tracking import redact_uri

    weights_path = path / WEIGHTS_FILE
    tmp = path / f".{WEIGHTS_FILE}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, weights_path)  # never a half-written weights file under the real name
    meta = {
        "experiment": experiment.model_dump(mode="json"),
        "run_id": run_id,
        "tracking_uri": redact_uri(tracking_uri) if tracking_uri else None,
        "weights": {"file": WEIGHTS_FILE, "format": WEIGHTS_FORMAT,
                    "bytes": weights_path.stat().st_size, "sha256": _sha256(weights_path)},
    }
    (path / METADATA_FILE).write_text(json.dumps(meta, indent=2))
    return meta


def read_checkpoint_metadata(path: str | Path) -> dict[str, Any]:
    """The parsed ``lle_service.json`` of a checkpoint folder (JSON only: nothing runs)."""
    meta_path = Path(path) / METADATA_FILE
    if not meta_path.is_file():
        raise CheckpointError(
            f"{path}: not an lle-service checkpoint (no {METADATA_FILE}); pass the folder "
            "`lle-service train` printed as 'checkpoint'"
        )
    if meta_path.stat().st_size > _MAX_METADATA_BYTES:
        raise CheckpointError(f"{meta_path}: larger than {_MAX_METADATA_BYTES} bytes; not ours")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{meta_path}: not valid JSON ({err})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("experiment"), dict):
        raise CheckpointError(f"{meta_path}: has no 'experiment' mapping")
    return meta


def _load_weights(path: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """The state dict of ``module_state.pt``: checked against the metadata's size and
    SHA-256, then ``torch.load(weights_only=True)`` (tensors and plain containers only)."""
    import pickle

    import torch

    info = meta.get("weights")
    if not isinstance(info, dict) or info.get("format") != WEIGHTS_FORMAT:
        raise CheckpointError(
            f"{path}: has no weights-only module file (written before lle-service saved "
            f"{WEIGHTS_FILE}); analysis never unpickles RLlib's files: retrain, or restore "
            "the run from its own trusted storage and save it again")
    weights_path = path / WEIGHTS_FILE
    if not weights_path.is_file():
        raise CheckpointError(f"{path}: {WEIGHTS_FILE} is missing")
    if weights_path.stat().st_size != info.get("bytes") or _sha256(weights_path) != info.get("sha256"):
        raise CheckpointError(f"{weights_path}: size or SHA-256 differs from {METADATA_FILE} "
                              "(truncated or modified)")
    try:
        state = torch.load(weights_path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{weights_path}: refused by the weights-only loader: "
                              f"{first[:300]}") from None
    if not (isinstance(state, dict) and state
            and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items())):
        raise CheckpointError(f"{weights_path}: not a {{name: tensor}} state dict")
    return state


def build_module(experiment: Experiment, *, with_targets: bool = False) -> Any:
    """A fresh learner-side RL module of ``experiment``: the class and ``model_config`` of
    our algorithm config (the same the learner builds), spaces from the env registry
    (declared dims, else one env build). No checkpoint involved."""
    import gymnasium as gym
    import numpy as np
    from ray.rllib.core import DEFAULT_MODULE_ID

    from lle_service.builder import build_algorithm_config
    from lle_service.envs.registry import describe_env

    dims = describe_env(experiment.env.name, experiment.env.options,
                        horizon=experiment.protocol.horizon)
    spaces = (gym.spaces.Box(-np.inf, np.inf, (dims["obs_dim"],), np.float32),
              gym.spaces.Box(-1.0, 1.0, (dims["action_dim"],), np.float32))
    spec = build_algorithm_config(experiment).get_rl_module_spec(
        spaces={DEFAULT_MODULE_ID: spaces}, inference_only=False)
    module = spec.build()
    if with_targets and hasattr(module, "make_target_networks"):
        module.make_target_networks()
    return module


def load_checkpoint(path: str | Path) -> tuple[Any, Experiment, dict[str, Any]]:
    """(the RL module, the experiment, the metadata) of a checkpoint folder, from
    ``lle_service.json`` and ``module_state.pt`` only (see the module doc)."""
    path = Path(path)
    meta = read_checkpoint_metadata(path)
    try:
        experiment = Experiment.model_validate(meta["experiment"])
    except ValueError as err:  # pydantic's ValidationError is a ValueError
        first = str(err).splitlines()[0]
        raise CheckpointError(f"{path / METADATA_FILE}: invalid experiment: {first}") from None
    state = _load_weights(path, meta)
    module = build_module(experiment, with_targets=any(k.startswith("target_") for k in state))
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{path / WEIGHTS_FILE}: does not fit the module of its "
                              f"experiment: {str(err).splitlines()[0][:300]}") from None
    module.eval()
    return module, experiment, meta
