"""Same checkpoint, same seed, same episodes: the same rollout, in any process.

The report's checkpoint section, ``benchmarks/reconstruction_controls.py`` and training's
evaluation all roll checkpoints out with ``lle_service.rollout.rollout`` and fixed seeds, and
what they measure is only comparable if a rollout is a pure function of (checkpoint, seed).
Here one saved module per env (written with the service's own checkpoint writer, loaded
with ``load_checkpoint``) is rolled out in two separate Python processes, one with one torch
thread (what training sets) and one with two (an analysis command leaves torch's default, one
per core), on a real robosuite task and a real gymnasium MuJoCo task; the per-episode
returns, observations (and, for sac_lle, attention maps) must be bit-identical. Lift is the
case that needs the env's constructor seed: its cube size is drawn when the env is built.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytestmark = pytest.mark.integration

EPISODES = 2
HORIZON = 30
SEED = 2_000_000  # the report's rollout seed

#: Rollouts in a fresh interpreter: argv = torch threads, then (checkpoint folder, output
#: .npz) pairs. One interpreter rolls out every env's checkpoint (its imports are most of it).
CHILD = """
import sys
import numpy as np
import torch
torch.set_num_threads(int(sys.argv[1]))
from lle_service.checkpoints import load_checkpoint
from lle_service.rollout import rollout
for checkpoint, out in zip(sys.argv[2::2], sys.argv[3::2]):
    module, experiment, _ = load_checkpoint(checkpoint)
    record = rollout(module, experiment, {episodes}, seed={seed},
                     record_attention=experiment.method == "sac_lle")
    arrays = {{f"obs{{i}}": o for i, o in enumerate(record.observations)}}
    arrays.update({{f"attn{{i}}": a for i, a in enumerate(record.attention or [])}})
    np.savez(out, returns=np.asarray(record.returns, np.float64), **arrays)
""".format(episodes=EPISODES, seed=SEED)
#: (env, method): a robosuite task (sac_lle, so the attention maps are compared too) and a
#: gymnasium MuJoCo task.
CASES = [("Lift", "sac_lle"), ("gymnasium:HalfCheetah-v5", "sac")]
THREADS = (1, 2)


def tiny_experiment(env: str, method: str):
    from lle_service.config import Experiment

    return Experiment.model_validate({
        "env": env, "method": method, "seed": 0,
        "protocol": {"preset": "default", "horizon": HORIZON, "learning_starts": 100,
                     "batch_size": 16, "lle_batch_size": 32},
        "sac": {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16],
                "critic_hidden": [16]},
        "lle": {"token_size": 2, "n_max_w": 5, "n_max_z": 3},
        "stop": {"env_steps": 200},
        "eval": {"interval_env_steps": 0, "episodes": 1},
        "tracking": {"enabled": False},
    })


def save_checkpoint(folder: Path, env: str, method: str) -> Path:
    """A freshly initialised (seeded) module, saved by the service's checkpoint writer."""
    import torch
    from ray.rllib.core import DEFAULT_MODULE_ID

    from lle_service.checkpoints import build_module, write_checkpoint_files

    experiment = tiny_experiment(env, method)
    torch.manual_seed(0)
    weights = {name: value.detach().numpy().copy()
               for name, value in build_module(experiment).state_dict().items()}
    # What write_checkpoint_files reads from an Algorithm: the learner's module weights.
    algo = SimpleNamespace(learner_group=SimpleNamespace(
        get_weights=lambda module_ids: {DEFAULT_MODULE_ID: weights}))
    folder.mkdir(parents=True)
    write_checkpoint_files(folder, algo, experiment, run_id=None, tracking_uri=None)
    return folder


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory) -> dict[tuple[str, str], list[Path]]:
    """Each case's checkpoint rolled out by two concurrent processes (THREADS torch threads):
    the two output files per case."""
    root = tmp_path_factory.mktemp("rollout-determinism")
    args = {threads: [] for threads in THREADS}
    outs = {}
    for i, (env, method) in enumerate(CASES):
        checkpoint = save_checkpoint(root / f"checkpoint{i}", env, method)
        outs[env, method] = [root / f"case{i}-threads{threads}.npz" for threads in THREADS]
        for threads, out in zip(THREADS, outs[env, method]):
            args[threads] += [str(checkpoint), str(out)]
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, str(threads), *args[threads]],
                              cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
             for threads in THREADS]
    for proc in procs:
        log, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, log[-3000:]
    return outs


@pytest.mark.parametrize(("env", "method"), CASES)
def test_two_processes_roll_out_identically(env, method, rollouts):
    first, second = (np.load(out) for out in rollouts[env, method])
    assert sorted(first.files) == sorted(second.files)
    assert len(first["returns"]) == EPISODES
    assert first["returns"].tolist() == second["returns"].tolist()  # exact floats
    for key in first.files:
        assert np.array_equal(first[key], second[key]), f"{env}: {key} differs"
    # Not vacuous: full-length episodes, and the reset seed changes the episode.
    assert first["obs0"].shape[0] == HORIZON
    assert not np.array_equal(first["obs0"][0], first["obs1"][0])
    if method == "sac_lle":
        assert first["attn0"].shape[0] == HORIZON
