"""Hostile and mistaken input to the config layer: a corpus of bad files,
sweeps and ``--set`` overrides, each run through the real command line
(``lle_service.cli.main`` in-process, and a handful in fresh ``python -m lle_service.cli``
processes). Every case must exit with the documented code (``validate``: 1; ``train``,
``sweep``, ``submit``: 2), print exactly the expected number of lines, name the field (or
the file problem), stay short, print no traceback and echo no secret.

Also here: finiteness and the new ranges on the schema directly, the replay buffer's byte
formula against the real buffer, the memory check's arithmetic, and that a sweep is
expanded (and every grid point validated) exactly once from ``validate`` to the trial specs.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import textwrap
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

from lle_service.cli import main
from lle_service.config import ConfigError, Experiment, Sweep, load_config
from lle_service.config.errors import MAX_GOT_CHARS, MAX_LINE_CHARS, scrub_secrets, short_repr
from lle_service.config.resources import (
    PROCESS_BYTES,
    check_memory,
    replay_buffer_bytes,
)
from lle_service.config.yaml_io import MAX_FILE_BYTES

REPO = Path(__file__).resolve().parents[1]

GOOD = "env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\n"
LLE = "env: Pendulum-v1\nmethod: sac_lle\nstop: {env_steps: 6000}\n"
SWEEP = textwrap.dedent("""\
    name: s
    base:
      env: Pendulum-v1
      method: sac
      stop: {env_steps: 6000}
""")
#: A sweep whose trials evaluate every 2,000 env steps (what a scheduler compares).
EVALUATED_SWEEP = SWEEP.replace("  stop:", "  eval: {interval_env_steps: 2000}\n  stop:")
BOMB = "".join(
    f"{name}: &{name} [{', '.join([f'*{prev}'] * 9) if prev else ', '.join(['lol'] * 9)}]\n"
    for prev, name in zip([None, "a", "b", "c", "d", "e", "f", "g"], "abcdefgh")
)
SECRETS = ("s3cr3tPW", "tokSECRET123", "hunter2SECRET", "pwSECRETq", "p%40ssSECRET")


@dataclass(frozen=True)
class Case:
    """One bad input. ``text``: a file's content (str or bytes) or a builder
    ``tmp_path -> path``; ``sets``: ``--set`` arguments for ``train`` on a good file;
    ``field``: a substring every error line (after ``file[:line]: ``) must contain;
    ``lines``: the number of error lines."""

    id: str
    field: str
    text: str | bytes | Callable[[Path], Path] | None = None
    sets: tuple[str, ...] = ()
    lines: int = 1
    base: str = GOOD  # the file the --set cases override


def _fifo(tmp: Path) -> Path:
    path = tmp / "pipe.yaml"
    os.mkfifo(path)
    return path


def _directory(tmp: Path) -> Path:
    path = tmp / "dir.yaml"
    path.mkdir()
    return path


def _large(tmp: Path) -> Path:
    path = tmp / "large.yaml"
    path.write_text(GOOD + "# " + "x" * MAX_FILE_BYTES + "\n")
    return path


def _devnull(tmp: Path) -> Path:
    return Path(os.devnull)


def _symlink_to_fifo(tmp: Path) -> Path:
    link = tmp / "link.yaml"
    link.symlink_to(_fifo(tmp))
    return link


def _env(env: str) -> str:
    """An experiment file whose ``env`` is ``env`` (YAML)."""
    return f"env: {env}\nmethod: sac\nstop: {{env_steps: 6000}}\n"


def _deep_block(depth: int) -> str:
    return "".join(" " * i + "a:\n" for i in range(depth)) + " " * depth + "1\n"


CASES = [
    # ---- non-finite floats, anywhere (through pydantic's allow_inf_nan=False) ----------
    Case("inf-initial-alpha", "sac.initial_alpha", GOOD + "sac: {initial_alpha: .inf}\n"),
    Case("nan-target-entropy", "sac.target_entropy", GOOD + "sac: {target_entropy: .nan}\n"),
    Case("inf-actor-lr", "protocol.actor_lr",
         GOOD + "protocol: {preset: default, actor_lr: .inf}\n"),
    Case("minus-inf-critic-lr", "protocol.critic_lr",
         GOOD + "protocol: {preset: default, critic_lr: -.inf}\n"),
    Case("nan-alpha-lr", "protocol.alpha_lr", GOOD + "protocol: {preset: robosuite, "
         "alpha_lr: .NaN}\n"),
    Case("inf-lambda-rec", "lle.lambda_rec", LLE + "lle: {lambda_rec: .inf}\n"),
    Case("nan-aux-weight", "sac.auxiliary.weight", GOOD + "sac: {auxiliary: {weight: .nan}}\n"),
    Case("string-inf-lr-z", "lle.lr_z", GOOD + "lle: {lr_z: 'inf'}\n"),
    Case("overflow-tau", "sac.tau", GOOD + "sac: {tau: 1.0e+999}\n"),
    Case("inf-time-budget", "stop.time_budget_s",
         "env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000, time_budget_s: .inf}\n"),
    Case("nan-eps-w", "lle.eps_w", GOOD + "lle: {eps_w: .nan}\n"),
    Case("inf-env-option", "env.options.distance_threshold",
         "env: {name: BlockCatchUnderarm-v0, options: {distance_threshold: .inf}}\n"
         "method: sac\nstop: {env_steps: 6000}\n"),
    Case("inf-trial-cpus", "resources_per_trial.cpus",
         SWEEP + "grid: {seed: [0]}\nresources_per_trial: {cpus: .inf}\n"),
    # ---- ranges ---------------------------------------------------------------------------
    Case("gamma-one", "sac.gamma", GOOD + "sac: {gamma: 1.0}\n"),
    Case("gamma-zero", "sac.gamma", GOOD + "sac: {gamma: 0}\n"),
    Case("tau-zero", "sac.tau", GOOD + "sac: {tau: 0}\n"),
    Case("tau-above-one", "sac.tau", GOOD + "sac: {tau: 1.5}\n"),
    Case("seed-bool", "seed", GOOD + "seed: true\n"),
    Case("seed-float", "seed", GOOD + "seed: 1.5\n"),
    Case("seed-string", "seed", GOOD + "seed: '3'\n"),
    Case("seed-2-32", "seed", GOOD + "seed: 4294967296\n"),
    Case("seed-negative", "seed", GOOD + "seed: -1\n"),
    Case("batch-above-buffer", "protocol.batch_size", GOOD + "sac: {buffer_size: 100}\n"),
    Case("lle-batch-above-buffer", "protocol.lle_batch_size", LLE + "sac: {buffer_size: 1000}\n"),
    Case("window-above-env-horizon", "lle.window", LLE + "lle: {window: 201}\n"),
    Case("window-above-protocol-horizon", "lle.window",
         LLE + "protocol: {preset: default, horizon: 10}\nlle: {window: 11}\n"),
    Case("window-above-dexgym-horizon", "lle.window",
         "env: PenCatchOverarm-v0\nmethod: concat\nstop: {env_steps: 6000}\n"
         "lle: {window: 76}\n"),
    # ---- sizes no machine serves ----------------------------------------------------------
    Case("buffer-above-memory", "sac.buffer_size",
         "env: Lift\nmethod: sac\nstop: {env_steps: 6000}\nsac: {buffer_size: 1000000000}\n"),
    Case("buffer-above-bound", "sac.buffer_size", GOOD + "sac: {buffer_size: 10000000000}\n"),
    Case("env-runners-above-memory", "sac.num_env_runners",
         GOOD + "sac: {num_env_runners: 1000}\n"),
    Case("env-runners-above-bound", "sac.num_env_runners",
         GOOD + "sac: {num_env_runners: 5000}\n"),
    Case("width-above-bound", "sac.actor_hidden.0", GOOD + "sac: {actor_hidden: [100000]}\n"),
    Case("too-many-layers", "sac.critic_hidden", GOOD + f"sac: {{critic_hidden: {[8] * 20}}}\n"),
    Case("feature-dim-above-bound", "sac.feature_dim", GOOD + "sac: {feature_dim: 1000000}\n"),
    Case("aux-width-above-bound", "sac.auxiliary.hidden",
         GOOD + "sac: {auxiliary: {hidden: 1000000}}\n"),
    Case("env-steps-above-bound", "stop.env_steps",
         "env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 100000000000}\n"),
    Case("eval-episodes-above-bound", "eval.episodes", GOOD + "eval: {episodes: 1000000}\n"),
    Case("gradient-steps-above-bound", "protocol.gradient_steps",
         GOOD + "protocol: {preset: default, gradient_steps: 1000000000}\n"),
    Case("n-max-w-above-bound", "lle.n_max_w", GOOD + "lle: {n_max_w: 1000000000}\n"),
    Case("threads-above-bound", "sac.torch_threads", GOOD + "sac: {torch_threads: 100000}\n"),
    # ---- keys written twice ---------------------------------------------------------------
    Case("flow-key-twice", "sac.gamma", GOOD + "sac: {gamma: 0.9, gamma: 0.95}\n"),
    Case("top-level-key-twice", "method", GOOD + "method: sac_lle\n"),
    Case("sweep-base-key-twice", "base.stop", SWEEP + "  stop: {env_steps: 7000}\n"
         "grid: {seed: [0]}\n"),
    # ---- paths and shapes -----------------------------------------------------------------
    Case("preset-list", "protocol", GOOD + "protocol: {preset: [default]}\n"),
    Case("preset-null", "protocol", GOOD + "protocol: {preset: null}\n"),
    Case("protocol-number", "protocol", GOOD + "protocol: 5\n"),
    Case("params-through-number", "grid.params.sac.gamma.x",
         SWEEP + "grid:\n  params: {sac.gamma.x: [1]}\n"),
    Case("params-through-base-list", "grid.params.sac.actor_hidden.0",
         SWEEP.replace("  stop:", "  sac: {actor_hidden: [32]}\n  stop:")
         + "grid:\n  params: {sac.actor_hidden.0: [16]}\n"),
    Case("variant-through-number", "grid.variants.sac.tau.x",
         SWEEP + "grid:\n  variants: [{}, {sac.tau.x: 1}]\n"),
    Case("params-empty-path-part", "grid.params", SWEEP + "grid:\n  params: {sac..tau: [0.1]}\n"),
    Case("params-empty-axis", "grid.params", SWEEP + "grid:\n  params: {sac.tau: []}\n"),
    # ---- grids ----------------------------------------------------------------------------
    Case("duplicate-seeds", "grid.seed", SWEEP + "grid: {seed: [0, 1, 1]}\n"),
    Case("duplicate-methods", "grid.method", SWEEP + "grid: {method: [sac, sac_lle, sac]}\n"),
    Case("duplicate-envs", "grid.env",
         SWEEP + "grid: {env: [Pendulum-v1, {name: Pendulum-v1}]}\n"),
    Case("duplicate-variants", "grid.variants",
         SWEEP + "grid: {variants: [{sac.tau: 0.01}, {sac.tau: 0.01}]}\n"),
    Case("duplicate-param-values", "grid.params",
         SWEEP + "grid: {params: {sac.tau: [0.01, 0.01]}}\n"),
    Case("duplicate-grid-points", "grid",
         SWEEP + "grid:\n  variants: [{}, {sac.tau: 0.005}]\n"),
    Case("grid-seed-bool", "grid.seed.0", SWEEP + "grid: {seed: [true]}\n"),
    Case("grid-seed-2-32", "grid.seed.0", SWEEP + "grid: {seed: [4294967296]}\n"),
    Case("grid-above-default-cap", "grid",
         SWEEP + f"grid:\n  seed: {list(range(100))}\n  params: {{sac.tau: "
         f"{[round(0.001 * (i + 1), 3) for i in range(60)]}}}\n"),
    Case("grid-above-own-cap", "grid", SWEEP + "max_trials: 3\ngrid: {seed: [0, 1, 2, 3]}\n"),
    Case("sweep-concurrency-above-memory", "max_concurrent_trials",
         SWEEP.replace("Pendulum-v1", "Lift").replace("  stop:", "  sac: {buffer_size: "
                                                      "2000000}\n  stop:")
         + f"max_concurrent_trials: 100\ngrid: {{seed: {list(range(100))}}}\n"),
    Case("base-date-under-grid-seed", "base.seed",
         SWEEP + "  seed: 2020-01-01\ngrid: {seed: [0, 1]}\n"),
    Case("variant-int-key", "grid.variants.0", SWEEP + "grid: {variants: [{1: 2}]}\n"),
    Case("params-date-value", "grid.params.sac.tau.0",
         SWEEP + "grid: {params: {sac.tau: [2020-01-01]}}\n"),
    # ---- search blocks and schedulers -----------------------------------------------------
    Case("search-loguniform-from-zero", "search.space.sac.tau",
         SWEEP + "search: {num_samples: 2, space: {sac.tau: {loguniform: [0, 0.1]}}}\n"),
    # sac.tau's own range (> 0) would reject a bound of 0 anyway; lle.lambda_rec allows 0
    # and sac.target_entropy any negative float, so only loguniform's own check stops these.
    Case("search-loguniform-from-zero-where-zero-is-allowed",
         "search.space.lle.lambda_rec: loguniform needs low > 0",
         SWEEP + "search: {num_samples: 2, space: {lle.lambda_rec: {loguniform: [0, 1]}}}\n"),
    Case("search-loguniform-negative-where-negatives-are-allowed",
         "search.space.sac.target_entropy: loguniform needs low > 0",
         SWEEP + "search: {num_samples: 2, space: {sac.target_entropy: "
         "{loguniform: [-4, -1]}}}\n"),
    Case("search-bounds-unordered", "search.space.sac.tau",
         SWEEP + "search: {num_samples: 2, space: {sac.tau: {uniform: [0.5, 0.1]}}}\n"),
    Case("search-bound-inf", "search.space.sac.tau",
         SWEEP + "search: {num_samples: 2, space: {sac.tau: {loguniform: [0.001, .inf]}}}\n"),
    Case("search-unknown-distribution", "search.space.sac.tau",
         SWEEP + "search: {num_samples: 2, space: {sac.tau: {logunifrom: [0.001, 0.1]}}}\n"),
    Case("search-tau-above-one", "search.space.sac.tau",
         SWEEP + "search: {num_samples: 2, space: {sac.tau: {loguniform: [0.001, 2]}}}\n"),
    Case("search-float-for-int-field", "search.space.lle.window",
         SWEEP + "search: {num_samples: 2, space: {lle.window: {uniform: [3, 7]}}}\n"),
    Case("search-choice-out-of-range", "search.space.sac.gamma",
         SWEEP + "search: {num_samples: 2, space: {sac.gamma: {choice: [0.9, 1.5]}}}\n"),
    Case("search-choice-twice", "search.space.lle.window",
         SWEEP + "search: {num_samples: 2, space: {lle.window: {choice: [3, 3]}}}\n"),
    Case("search-path-also-on-grid", "search.space.sac.tau",
         SWEEP + "grid: {params: {sac.tau: [0.01, 0.02]}}\n"
         "search: {num_samples: 2, space: {sac.tau: {loguniform: [0.001, 0.1]}}}\n"),
    Case("search-qrandint-floats", "search.space.protocol.batch_size",
         SWEEP + "search: {num_samples: 2, space: {protocol.batch_size: "
         "{qrandint: [16.5, 64, 16]}}}\n"),
    Case("search-quniform-off-its-grid", "search.space.sac.tau",
         SWEEP + "search: {num_samples: 2, space: {sac.tau: {quniform: [0.001, 0.05, 0.01]}}}\n"),
    Case("search-seed-path", "search",
         SWEEP + "search: {num_samples: 2, space: {seed: {randint: [0, 9]}}}\n"),
    Case("search-trials-above-cap", "search",
         SWEEP + f"grid: {{seed: {list(range(10))}}}\n"
         "search: {num_samples: 1000, space: {sac.tau: {loguniform: [0.001, 0.1]}}}\n"),
    Case("search-optuna-list-choice", "search.space.sac.actor_hidden",
         SWEEP + "search: {num_samples: 2, algorithm: optuna, space: {sac.actor_hidden: "
         "{choice: [[32], [64]]}}}\n"),
    Case("search-no-samples", "search.num_samples",
         SWEEP + "search: {num_samples: 0, space: {sac.tau: {loguniform: [0.001, 0.1]}}}\n"),
    Case("search-unknown-algorithm", "search.algorithm",
         SWEEP + "search: {num_samples: 2, algorithm: hyperopt, space: "
         "{sac.tau: {loguniform: [0.001, 0.1]}}}\n"),
    Case("scheduler-grace-past-stop", "scheduler.grace_env_steps",
         EVALUATED_SWEEP + "scheduler: {type: asha, grace_env_steps: 10000}\n"),
    Case("scheduler-without-evaluations", "scheduler.metric",
         SWEEP + "scheduler: {type: asha, grace_env_steps: 1000}\n"),
    Case("scheduler-grace-before-first-evaluation", "scheduler.grace_env_steps",
         EVALUATED_SWEEP + "scheduler: {type: asha, grace_env_steps: 1000}\n"),
    Case("scheduler-asha-field-for-median", "scheduler.reduction_factor",
         EVALUATED_SWEEP + "scheduler: {type: median, grace_env_steps: 2000, "
         "reduction_factor: 2}\n"),
    Case("scheduler-unknown-type", "scheduler.type",
         EVALUATED_SWEEP + "scheduler: {type: hyperband, grace_env_steps: 2000}\n"),
    # ---- credentials ----------------------------------------------------------------------
    Case("uri-password", "tracking.uri",
         GOOD + "tracking: {uri: 'http://alice:s3cr3tPW@mlflow.example:5000'}\n"),
    Case("uri-token-query", "tracking.uri",
         GOOD + "tracking: {uri: 'https://mlflow.example/api?token=tokSECRET123'}\n"),
    Case("uri-db-password", "tracking.uri",
         GOOD + "tracking: {uri: 'postgresql://mlf:hunter2SECRET@db.example/mlflow'}\n"),
    Case("uri-password-query", "tracking.uri",
         GOOD + "tracking: {uri: 'http://mlflow.example/?a=1&password=pwSECRETq'}\n"),
    Case("uri-escaped-password", "tracking.uri",
         GOOD + "tracking: {uri: 'http://u:p%40ssSECRET@h.example'}\n"),
    Case("sweep-base-uri-password", "base.tracking.uri",
         SWEEP + "  tracking: {uri: 'http://a:s3cr3tPW@h'}\ngrid: {seed: [0]}\n"),
    Case("sweep-grid-uri-token", "base.tracking.uri",
         SWEEP + "grid:\n  params: {tracking.uri: ['http://h/?token=tokSECRET123']}\n"),
    # ---- file problems --------------------------------------------------------------------
    Case("nul-byte", "binary content", GOOD.encode() + b"\x00\x01\x02"),
    Case("not-utf8", "not UTF-8", GOOD.encode() + b"# \xff\xfe caf\xe9\n"),
    Case("control-character", "binary content", GOOD + "# \x1b[31m\n"),
    Case("over-size-cap", "1 MiB", _large),
    Case("named-pipe", "named pipe", _fifo),
    Case("symlink-to-pipe", "named pipe", _symlink_to_fifo),
    Case("character-device", "character device", _devnull),
    Case("directory", "a directory", _directory),
    Case("missing-file", "cannot read", lambda tmp: tmp / "missing.yaml"),
    Case("deep-flow-nesting", "nested deeper", "[" * 5000),
    Case("deep-block-nesting", "nested deeper", _deep_block(200)),
    Case("alias-bomb", "alias", BOMB),
    Case("recursive-alias", "recursive", GOOD + "sac: &s {x: *s}\n"),
    Case("invalid-yaml", "invalid YAML", "env: Pendulum-v1\nmethod: [sac\n"),
    Case("two-documents", "single document", GOOD + "---\n" + GOOD),
    Case("python-tag", "invalid YAML", GOOD + "seed: !!python/object/apply:os.system ['true']\n"),
    Case("top-level-list", "mapping", "- env: Pendulum-v1\n"),
    Case("empty-file", "mapping", ""),
    Case("huge-env-name", "env.name", f"env: {'A' * 200_000}\nmethod: sac\nstop: "
         "{env_steps: 6000}\n"),
    Case("huge-key", "Extra inputs", GOOD + f"? {'k' * 100_000}\n: 1\n"),
    # ---- environments: Gymnasium ids (built once, in a child) and robosuite's options ------
    Case("gym-id-unknown", "env.name: no Gymnasium environment is registered as 'Reacher-v9'; "
         "close matches: gymnasium:Reacher-v5", _env("gymnasium:Reacher-v9")),
    Case("gym-id-unversioned", "close matches: gymnasium:Hopper-v5", _env("gymnasium:Hopper")),
    Case("gym-id-malformed", "env.name: expected gymnasium:<id> or gymnasium:<module>:<id>",
         _env("'gymnasium:a:b:c'")),
    Case("gym-id-module-missing", "env.name: importing 'lle_no_such_module'",
         _env("gymnasium:lle_no_such_module:Foo-v0")),
    Case("gym-id-unknown-option", "env.options.reward_dist_weigth: not an option of Reacher-v5 "
         "(did you mean 'reward_dist_weight'?); allowed: xml_file, frame_skip",
         _env("{name: gymnasium:Reacher-v5, options: {reward_dist_weigth: 2}}")),
    Case("gym-id-unknown-option-closed-signature", "env.options.gravity: not an option of "
         "Pendulum-v1; allowed: g", _env("{name: gymnasium:Pendulum-v1, options: {gravity: 9.8}}")),
    Case("gym-id-render-mode", "env.options.render_mode: the service trains headless",
         _env("{name: gymnasium:Reacher-v5, options: {render_mode: human}}")),
    Case("gym-id-max-episode-steps", "env.options.max_episode_steps: the episode length is "
         "protocol.horizon", _env("{name: gymnasium:Reacher-v5, options: "
                                  "{max_episode_steps: 10}}")),
    Case("gym-id-bad-option-value", "env.options: building Reacher-v5 with these options failed",
         _env("{name: gymnasium:Reacher-v5, options: {frame_skip: many}}")),
    Case("gym-id-discrete-action", "env.name: CartPole-v1 has the action space Discrete(2)",
         _env("gymnasium:CartPole-v1")),
    Case("gym-id-unflattenable-observation", "env.name: the observation space of "
         "LleTest/TupleObservation-v0 cannot be flattened: a Tuple space",
         _env("gymnasium:lle_test_envs:LleTest/TupleObservation-v0")),
    Case("robosuite-unknown-robot", "env.options.robot: unknown robosuite robot 'Pandaa'; "
         "allowed: Baxter", _env("{name: Door, options: {robot: Pandaa}}")),
    Case("robosuite-unknown-controller", "env.options.controller: unknown robosuite controller "
         "'OSC'; allowed: BASIC, HYBRID_MOBILE_BASE, WHOLE_BODY_IK, JOINT_TORQUE",
         _env("{name: Lift, options: {controller: OSC}}")),
    Case("robosuite-broken-controller", "env.options.controller: unknown robosuite controller "
         "'JOINT_VELOCITY'; allowed: BASIC",
         _env("{name: Wipe, options: {controller: JOINT_VELOCITY}}")),
    Case("two-arm-one-single-arm-robot", "env.options.robots: one robot must be bimanual, "
         "Panda is single-arm", _env("{name: TwoArmLift, options: {robots: [Panda]}}")),
    Case("two-arm-three-robots", "env.options.robots: List should have at most 2 items",
         _env("{name: TwoArmHandover, options: {robots: [Panda, Panda, Panda]}}")),
    Case("two-arm-configuration", "env.options.env_configuration: 'single-robot' needs one "
         "bimanual robot", _env("{name: TwoArmTransport, options: "
                                "{env_configuration: single-robot}}")),
    Case("single-arm-task-robots-list", "env.options.robots: Extra inputs are not permitted",
         _env("{name: Lift, options: {robots: [Panda, Panda]}}")),
    # ---- --set (train) --------------------------------------------------------------------
    Case("set-through-number", "sac.gamma", sets=("sac.gamma.x=1",)),
    Case("set-through-list", "sac.actor_hidden", sets=("sac.actor_hidden.0=5",)),
    Case("set-bad-yaml", "sac.tau", sets=("sac.tau=[1, 2",)),
    Case("set-nan", "sac.target_entropy", sets=("sac.target_entropy=.nan",)),
    Case("set-inf-lr", "protocol.actor_lr", sets=("protocol.actor_lr=inf",)),
    Case("set-seed-bool", "seed", sets=("seed=true",)),
    Case("set-no-equals", "--set", sets=("stop.env_steps",)),
    Case("set-empty-path", "--set", sets=("=5",)),
    Case("set-uri-password", "tracking.uri", sets=("tracking.uri=http://u:s3cr3tPW@h",)),
    Case("set-buffer-above-memory", "sac.buffer_size", sets=("sac.buffer_size=1000000000",)),
    Case("set-window-above-horizon", "lle.window", sets=("lle.window=300",), base=LLE),
    Case("set-recursive-alias", "recursive", sets=("sac.tau=&a [*a]",)),
    Case("set-alias-bomb", "alias", sets=(
        "sac.tau={a: &a [x,x,x,x,x,x,x,x,x,x], b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a,*a], "
        "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b,*b], d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c,*c], "
        "e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d,*d], f: [*e,*e,*e,*e,*e,*e,*e,*e,*e,*e]}",)),
    Case("set-two-problems", "sac.", sets=("sac.gamma=2", "sac.tau=0"), lines=2),
]
assert len(CASES) >= 60 and len({c.id for c in CASES}) == len(CASES)

_LOCATION = re.compile(r"^(--set[^:]*|[^:]+(:\d+)?): ")


def _materialise(case: Case, tmp_path: Path) -> Path:
    if callable(case.text):
        return case.text(tmp_path)
    path = tmp_path / "config.yaml"
    if case.sets:
        path.write_text(case.base)
    elif isinstance(case.text, bytes):
        path.write_bytes(case.text)
    else:
        path.write_text(case.text)
    return path


def _assert_error_lines(case: Case, lines: list[str], output: str) -> None:
    assert "Traceback" not in output, output
    assert len(lines) == case.lines, output
    for line in lines:
        assert case.field in line, (case.field, output)
        assert len(line) <= MAX_LINE_CHARS, len(line)
        got = re.search(r"\(got (.*)\)", line)
        assert got is None or len(got.group(1)) <= MAX_GOT_CHARS, line
    for secret in SECRETS:
        assert secret not in output, output


@pytest.fixture
def no_training(monkeypatch):
    """A tripwire: the bad input must stop the command before it trains or starts a
    sweep (the real modules would start Ray)."""

    def tripped(*args, **kwargs):
        raise AssertionError("validation let a bad input through")

    for name, attr in (("lle_service.orchestration.training", "train"),
                       ("lle_service.orchestration.sweep.driver", "run_sweep")):
        monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(**{attr: tripped}))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_per_problem_naming_the_field(case, tmp_path, capsys,
                                                             no_training):
    path = _materialise(case, tmp_path)
    if case.sets:
        argv = ["train", str(path), "--no-tracking"]
        for item in case.sets:
            argv += ["--set", item]
        rc = main(argv)
        out, err = capsys.readouterr()
        assert rc == 2, err
        assert out == ""
        lines = err.splitlines()
    else:
        rc = main(["validate", str(path)])
        out, err = capsys.readouterr()
        assert rc == 1, (out, err)
        assert out == ""
        header, *lines = err.splitlines()
        assert header == f"INVALID {path}: {case.lines} error(s)", err
        assert all(line.startswith("  ") for line in lines), err
        lines = [line[2:] for line in lines]
        for line in lines:
            assert line.startswith(str(path)), line  # file[:line]: first
    _assert_error_lines(case, lines, out + err)
    for line in lines:
        assert _LOCATION.match(line), line


SWEEP_CASES = [c for c in CASES if isinstance(c.text, str) and c.text.startswith("name:")]


@pytest.mark.parametrize("command", ["train", "sweep", "submit"])
def test_run_commands_exit_2_with_the_same_lines(command, tmp_path, capsys, no_training):
    """train/sweep/submit print the error lines themselves (no INVALID header), exit 2."""
    experiment = next(c for c in CASES if c.id == "nan-target-entropy")
    sweep = next(c for c in CASES if c.id == "duplicate-seeds")
    case = experiment if command == "train" else sweep
    path = _materialise(case, tmp_path)
    argv = [command, str(path)] + (["--address", "http://127.0.0.1:9"]
                                   if command == "submit" else [])
    assert main(argv) == 2
    out, err = capsys.readouterr()
    lines = err.splitlines()
    _assert_error_lines(case, lines, out + err)
    assert lines[0].startswith(f"{path}:")


def test_line_numbers_point_at_the_bad_value(tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text("env: Pendulum-v1\nmethod: sac_lle\nstop: {env_steps: 6000}\n"
                    "sac:\n  buffer_size: 5000\n  gamma: .nan\nlle:\n  window: 300\n"
                    "protocol: {preset: default, lle_batch_size: 64}\n")
    assert main(["validate", str(path)]) == 1
    lines = capsys.readouterr().err.splitlines()[1:]
    assert lines == [f"  {path}:6: sac.gamma: Input should be a finite number (got nan)"]
    path.write_text(path.read_text().replace("gamma: .nan", "gamma: 0.9"))
    assert main(["validate", str(path)]) == 1
    line = capsys.readouterr().err.splitlines()[1]
    assert line.startswith(f"  {path}:8: lle.window: must be at most the episode length "
                           "(Pendulum-v1's horizon = 200)"), line
    path.write_text(path.read_text() + "seed: 3\nseed: 4\n")
    assert main(["validate", str(path)]) == 1
    assert capsys.readouterr().err.splitlines()[1] == (
        f"  {path}:11: seed: key 'seed' written twice (first on line 10)")


# ---- fresh processes ---------------------------------------------------------------------


SUBPROCESS_CASES = ["named-pipe", "alias-bomb", "deep-flow-nesting", "not-utf8",
                    "uri-password", "grid-above-default-cap", "set-bad-yaml"]


@pytest.mark.parametrize("case_id", SUBPROCESS_CASES)
def test_bad_input_in_a_fresh_process(case_id, tmp_path):
    case = next(c for c in CASES if c.id == case_id)
    path = _materialise(case, tmp_path)
    if case.sets:
        argv = ["train", str(path), "--no-tracking"] + [a for s in case.sets for a in
                                                        ("--set", s)]
    else:
        argv = ["validate", str(path)]
    res = subprocess.run([sys.executable, "-m", "lle_service.cli", *argv], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.stdout == ""
    lines = res.stderr.splitlines()
    if case.sets:
        assert res.returncode == 2, res.stderr
    else:
        assert res.returncode == 1, res.stderr
        assert lines[0] == f"INVALID {path}: 1 error(s)"
        lines = [line.removeprefix("  ") for line in lines[1:]]
    _assert_error_lines(case, lines, res.stderr)


# ---- the schema, directly ------------------------------------------------------------------

MINIMAL = {"env": "Pendulum-v1", "method": "sac", "stop": {"env_steps": 6000}}


def _float_fields(model: type, prefix: str = ""):
    """Every float field of the experiment schema (nested models walked), as dotted paths."""
    from pydantic import BaseModel

    for name, field in model.model_fields.items():
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from _float_fields(annotation, f"{prefix}{name}.")
        elif "float" in str(annotation) or annotation is float:
            yield f"{prefix}{name}"


FLOAT_FIELDS = sorted(set(_float_fields(Experiment)))


def test_the_schema_has_the_float_fields_the_issue_names():
    for path in ("sac.initial_alpha", "sac.target_entropy", "sac.auxiliary.weight",
                 "lle.lambda_rec", "sac.gamma", "sac.tau", "lle.lr_z"):
        assert path in FLOAT_FIELDS


@pytest.mark.parametrize("path", FLOAT_FIELDS)
@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_every_float_field_rejects_non_finite_values(path, value):
    from lle_service.config import apply_overrides

    experiment = Experiment.model_validate(MINIMAL)
    with pytest.raises(ConfigError) as info:
        apply_overrides(experiment, [f"{path}={value!r}".replace("nan", ".nan")
                                     .replace("inf", ".inf")])
    assert len(info.value.errors) == 1 and f": {path}: " in info.value.errors[0]
    assert "finite" in info.value.errors[0]


@pytest.mark.parametrize("seed", [0, 1, 2**32 - 1])
def test_seed_range_boundaries_are_accepted(seed):
    assert Experiment.model_validate({**MINIMAL, "seed": seed}).seed == seed


def test_ranges_at_their_boundaries():
    ok = Experiment.model_validate({**MINIMAL, "sac": {"tau": 1.0, "gamma": 0.999999,
                                                       "buffer_size": 256}})
    assert ok.sac.tau == 1.0 and ok.protocol.batch_size == ok.sac.buffer_size == 256
    lle = {**MINIMAL, "method": "sac_lle", "lle": {"window": 200}}
    assert Experiment.model_validate(lle).lle.window == 200  # = Pendulum's 200 steps
    # Plain SAC ignores the LLE settings: a window longer than the episode is not an error.
    assert Experiment.model_validate({**MINIMAL, "lle": {"window": 300}}).lle.window == 300


def test_short_repr_is_bounded_without_building_the_full_repr():
    nested: list = ["x"] * 10
    for _ in range(30):  # 10^30 leaves if expanded
        nested = [nested] * 10
    text = short_repr(nested)
    assert len(text) <= MAX_GOT_CHARS
    assert len(short_repr("y" * 10**6)) <= MAX_GOT_CHARS


def test_scrub_secrets():
    assert scrub_secrets("http://u:p/w#x@h:1/p") == "http://u:***@h:1/p"
    assert scrub_secrets("https://h/x?a=1&Token=abc&b=2") == "https://h/x?a=1&Token=***&b=2"
    assert scrub_secrets("http://[::1]:5000/") == "http://[::1]:5000/"


# ---- memory arithmetic -----------------------------------------------------------------


def test_replay_buffer_bytes_match_the_real_buffer():
    from rllib_models.replay_buffer import TransitionRingBuffer

    for capacity, obs_dim, action_dim in ((1000, 3, 1), (257, 60, 7), (64, 140, 52)):
        buffer = TransitionRingBuffer(capacity, obs_dim, action_dim)
        assert replay_buffer_bytes(capacity, obs_dim, action_dim) == buffer.nbytes


def _sweep(concurrent: int | None, seeds: int, buffer: int) -> Sweep:
    return Sweep.model_validate({
        "name": "m", "max_concurrent_trials": concurrent,
        "base": {**MINIMAL, "env": "Lift", "sac": {"buffer_size": buffer}},
        "grid": {"seed": list(range(seeds))}})


def test_memory_check_per_trial_and_times_max_concurrent_trials():
    per_trial = 10_000 * (8 * 60 + 4 * 7 + 38) + PROCESS_BYTES  # Lift: obs 60, action 7
    assert check_memory(_sweep(None, 8, 10_000), source="s", available=per_trial) == []
    assert check_memory(_sweep(4, 8, 10_000), source="s", available=4 * per_trial) == []
    [line] = check_memory(_sweep(4, 8, 10_000), source="s", available=4 * per_trial - 1)
    assert line.startswith("s: max_concurrent_trials: 4 trials at once")
    # Concurrency is capped by the number of trials.
    assert check_memory(_sweep(100, 2, 10_000), source="s", available=2 * per_trial) == []
    [line] = check_memory(_sweep(None, 2, 10_000), source="s", available=per_trial - 1)
    assert line.startswith("s: base.sac.buffer_size: a trial needs")
    experiment = Experiment.model_validate({**MINIMAL, "env": "Lift",
                                            "sac": {"buffer_size": 10_000}})
    buffer_only = 10_000 * (8 * 60 + 4 * 7 + 38)  # `train`: no process of its own counted
    assert check_memory(experiment, source="f", available=buffer_only) == []
    [line] = check_memory(experiment, source="f", available=buffer_only - 1)
    assert line.startswith("f: sac.buffer_size: the run needs")


def test_undeclared_dims_are_not_guessed():
    experiment = Experiment.model_validate({
        **MINIMAL, "env": {"name": "Lift", "options": {"obs_keys": ["robot0_proprio-state"]}},
        "sac": {"buffer_size": 10**9}})
    assert check_memory(experiment, source="f", available=1) == []


# ---- one expansion -----------------------------------------------------------------------


@pytest.fixture
def count_validations(monkeypatch):
    calls = {"n": 0}
    original = Experiment.model_validate.__func__

    def counting(cls, *args, **kwargs):
        calls["n"] += 1
        return original(cls, *args, **kwargs)

    monkeypatch.setattr(Experiment, "model_validate", classmethod(counting))
    return calls


def test_a_sweep_is_expanded_once_from_validate_to_the_trial_specs(tmp_path, capsys,
                                                                   count_validations):
    from lle_service.orchestration.sweep.specs import trial_experiment, trial_specs

    path = tmp_path / "s.yaml"
    path.write_text(SWEEP + "grid:\n  seed: [0, 1, 2]\n  params: {sac.tau: [0.01, 0.02]}\n")
    assert main(["validate", str(path)]) == 0
    assert "with 6 trial(s)" in capsys.readouterr().out
    assert count_validations["n"] == 6  # each grid point once, nothing else

    count_validations["n"] = 0
    sweep = load_config(path)
    assert count_validations["n"] == 6
    specs = trial_specs(sweep)
    assert len(specs) == 6 and len(sweep.expand()) == 6
    import json

    meta = {"name": sweep.name, "base": json.dumps(sweep.base), "axes": list(specs[4]["point"])}
    label, experiment = trial_experiment(specs[4]["point"], meta)  # what Tune calls per trial
    assert count_validations["n"] == 6  # none of these validated again
    assert label == specs[4]["label"] and experiment.seed == 2 and experiment.sac.tau == 0.01
    with pytest.raises(Exception, match="frozen"):
        sweep.max_trials = 10  # a sweep's expansion cannot go stale


def test_grid_cap_is_checked_before_expanding(tmp_path, count_validations):
    path = tmp_path / "s.yaml"
    path.write_text(SWEEP + "grid:\n  seed: " + str(list(range(1000))) + "\n  params: "
                    "{sac.tau: " + str([0.001 * (i + 1) for i in range(1000)]) + "}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert count_validations["n"] == 0
    assert info.value.errors == [f"{path}:6: grid: 1,000,000 trials (seed 1000 x sac.tau "
                                 "1000) exceed max_trials (5,000); shrink the grid or raise "
                                 "max_trials"]
