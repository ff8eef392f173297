"""Loading a checkpoint runs no one else's code (docs/security.md).

A real SAC-LLE checkpoint is trained, then every RLlib pickle in it (and in its MLflow
artifact) is replaced by a pickle whose unpickling creates a canary file. The test first
proves the payload is live (RLlib's own ``RLModule.from_checkpoint`` creates the canary),
then that ``lle-service attention`` and ``lle-service report`` analyse the checkpoint and
leave the canary uncreated. A weights file carrying a pickle payload is refused by the
weights-only loader, with one line.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from lle_service.checkpoints import METADATA_FILE, WEIGHTS_FILE, _sha256, load_checkpoint
from lle_service.cli import main

pytestmark = pytest.mark.integration

MODULE_DIR = Path("learner_group") / "learner" / "rl_module" / "default_policy"


class Payload:
    """Unpickling this runs ``exec``: it appends a line to the canary file."""

    def __init__(self, canary: Path):
        self.canary = str(canary)

    def __reduce__(self):
        return (exec, (f"open({self.canary!r}, 'a').write('payload ran\\n')",))


def tamper_pickles(folder: Path, canary: Path) -> list[Path]:
    """Replace every ``*.pkl`` under ``folder`` with the payload; returns them."""
    blob = pickle.dumps(Payload(canary))
    files = sorted(folder.rglob("*.pkl"))
    for path in files:
        path.write_bytes(blob)
    return files


def tiny_lle_experiment(name: str):
    from lle_service.config import Experiment

    return Experiment.model_validate({
        "env": "Pendulum-v1", "method": "sac_lle", "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 100, "batch_size": 16,
                     "lle_batch_size": 32},
        "sac": {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16],
                "critic_hidden": [16]},
        "lle": {"token_size": 2, "n_max_w": 5, "n_max_z": 3, "update_interval": 50},
        "stop": {"env_steps": 200},
        "eval": {"interval_env_steps": 0, "episodes": 1},
        "tracking": {"experiment": name, "log_every_env_steps": 100},
    })


@pytest.fixture(scope="module")
def trained(ray_local, mlflow_server, tmp_path_factory):
    """One SAC-LLE training logged to the MLflow server; its checkpoint folder and run."""
    import os

    from lle_service.orchestration.training import train

    cwd = tmp_path_factory.mktemp("ckpt-security")
    old = os.getcwd()
    os.chdir(cwd)
    try:
        result = train(tiny_lle_experiment("security-checkpoints"), tracking_uri=mlflow_server,
                       progress=None)
    finally:
        os.chdir(old)
    return Path(result.checkpoint), result.run_id


def test_weights_file_holds_the_trained_module(trained):
    """The weights-only file is the learner's trained state (compared with RLlib's own
    module state of the same checkpoint, read here before any tampering), and the module
    rebuilt from our config computes with it."""
    checkpoint, _ = trained
    meta = json.loads((checkpoint / METADATA_FILE).read_text())
    assert meta["weights"]["file"] == WEIGHTS_FILE
    assert meta["weights"]["bytes"] == (checkpoint / WEIGHTS_FILE).stat().st_size
    rllib_state = pickle.loads((checkpoint / MODULE_DIR / "module_state.pkl").read_bytes())
    module, experiment, _ = load_checkpoint(checkpoint)
    ours = module.state_dict()
    shared = set(rllib_state) & set(ours)
    assert {"encoder.0.weight", "lle_encoder.0.weight", "fusion.qkv.weight",
            "actor.0.weight", "q1.0.weight"} <= shared
    for name in shared:
        np.testing.assert_array_equal(ours[name].numpy(), np.asarray(rllib_state[name]), name)
    fresh_init = torch.nn.Linear(3, 16).weight  # the encoder's shape: Pendulum has 3-d obs
    assert ours["encoder.0.weight"].shape == fresh_init.shape
    assert experiment.method == "sac_lle"
    mean, _ = module.policy(module.features(torch.zeros(2, 3)))
    assert mean.shape == (2, 1) and torch.isfinite(mean).all()


def test_attention_and_report_leave_a_pickle_payload_unrun(trained, mlflow_server, tmp_path,
                                                           capsys):
    from mlflow.tracking import MlflowClient
    from ray.rllib.core.rl_module.rl_module import RLModule

    checkpoint, run_id = trained
    canary = tmp_path / "canary"
    tampered = tamper_pickles(checkpoint, canary)
    assert len(tampered) >= 10  # RLlib writes a dozen pickles per checkpoint

    # The payload is live: RLlib's own loader runs it.
    try:
        RLModule.from_checkpoint(str((checkpoint / MODULE_DIR).resolve()))
    except Exception:  # noqa: BLE001 - what RLlib does after the payload ran does not matter
        pass
    assert canary.exists()
    canary.unlink()

    # The run's MLflow checkpoint artifact carries the same payload.
    client = MlflowClient(tracking_uri=mlflow_server)
    client.log_artifacts(run_id, str(checkpoint), "checkpoint")

    out = tmp_path / "attention"
    assert main(["attention", str(checkpoint), "--episodes", "1", "--out", str(out),
                 "--tracking-uri", mlflow_server]) == 0
    maps = np.load(out / "attention_maps.npz")
    for stage in ("early", "middle", "late"):
        np.testing.assert_allclose(maps[stage].sum(-1), 1.0, rtol=1e-5)
    assert not canary.exists()

    report = tmp_path / "report"
    assert main(["report", "--experiment", "security-checkpoints", "--tracking-uri",
                 mlflow_server, "--out", str(report), "--episodes", "1",
                 "--bootstrap-reps", "10", "--no-log"]) == 0
    assert (report / "figures" / "attention_Pendulum-v1" / "attention_stages.png").is_file()
    rows = (report / "tables" / "local_reconstruction_error.csv").read_text().splitlines()
    assert len(rows) == 1 + 200  # header + one 200-step Pendulum episode of sac_lle
    assert "skipped:" not in (report / "index.html").read_text()
    assert not canary.exists()
    capsys.readouterr()


def test_a_pickle_payload_in_the_weights_file_is_refused(trained, tmp_path, capsys):
    import shutil

    checkpoint, _ = trained
    copy = tmp_path / "checkpoint"
    shutil.copytree(checkpoint, copy, ignore=shutil.ignore_patterns("*.pkl", "attention"))
    canary = tmp_path / "canary"
    weights = copy / WEIGHTS_FILE
    torch.save({"encoder.0.weight": Payload(canary)}, weights)
    # The attacker also rewrites the metadata's size and hash to match.
    meta = json.loads((copy / METADATA_FILE).read_text())
    meta["weights"].update(bytes=weights.stat().st_size, sha256=_sha256(weights))
    (copy / METADATA_FILE).write_text(json.dumps(meta))
    # The payload is live: a plain (non-weights-only) torch.load runs it.
    torch.load(weights, weights_only=False)
    assert canary.exists()
    canary.unlink()

    assert main(["attention", str(copy), "--episodes", "1", "--no-tracking",
                 "--out", str(tmp_path / "attn")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refused by the weights-only loader" in err[0], err
    assert not canary.exists()
    assert not (tmp_path / "attn").exists()


def test_a_checkpoint_without_weights_file_or_modified_weights_is_one_line(trained, tmp_path,
                                                                          capsys):
    import shutil

    checkpoint, _ = trained
    copy = tmp_path / "checkpoint"
    shutil.copytree(checkpoint, copy, ignore=shutil.ignore_patterns("*.pkl", "attention"))
    weights = copy / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-10])  # truncated copy
    assert main(["attention", str(copy), "--no-tracking", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "SHA-256" in err[0], err

    meta = json.loads((copy / METADATA_FILE).read_text())
    del meta["weights"]  # what a checkpoint written before the weights-only file looks like
    (copy / METADATA_FILE).write_text(json.dumps(meta))
    assert main(["attention", str(copy), "--no-tracking", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no weights-only module file" in err[0], err
