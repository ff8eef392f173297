"""The configuration schema: the single source of truth for every setting of an experiment.

An experiment file (YAML) has the top-level keys ``env``, ``method``, ``protocol``, ``seed``,
``sac``, ``lle``, ``stop``, ``eval`` and ``tracking``; a sweep file holds a ``base``
experiment and a ``grid`` over environments x methods x seeds (and any hyperparameter path).
Every model forbids unknown keys, and loading reports *every* error with its file, line,
field path and what was expected before Ray or MLflow start (`load_config`).

Protocol presets are the paper's two training protocols (its hyperparameter table,
DESIGN.md §5); any field of a preset can be overridden::

    protocol: robosuite                       # the preset as is
    protocol: {preset: default, batch_size: 64, learning_starts: 1000}
"""

from __future__ import annotations

import copy
import itertools
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from lle_service.envs import get_env_spec, known_env_names
from lle_service.methods import METHODS, known_methods


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are re-validated on
    assignment, and field docs come from the ``description``s."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


PositiveInt = Annotated[int, Field(gt=0)]
NonNegativeInt = Annotated[int, Field(ge=0)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]

# --------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------


class EnvSelection(StrictModel):
    """Which environment to train on, and its options (validated by the env's own
    options model, see ``lle-service envs``)."""

    name: str = Field(description="Registered environment name (see `lle-service envs`).")
    options: dict[str, Any] = Field(
        default_factory=dict, description="Environment-specific options."
    )

    @model_validator(mode="before")
    @classmethod
    def _name_shorthand(cls, data: Any) -> Any:
        # `env: Pendulum-v1` is shorthand for `env: {name: Pendulum-v1}`.
        return {"name": data} if isinstance(data, str) else data

    @field_validator("name")
    @classmethod
    def _known_name(cls, name: str) -> str:
        if name not in known_env_names():
            raise ValueError(
                f"unknown environment {name!r}; known: {', '.join(known_env_names())}"
            )
        return name

    @model_validator(mode="after")
    def _valid_options(self) -> "EnvSelection":
        spec = get_env_spec(self.name)
        try:
            resolved = spec.options_model.model_validate(self.options)
        except ValidationError as err:
            problems = "; ".join(
                f"options.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
                for e in err.errors()
            )
            raise ValueError(f"invalid options for {self.name}: {problems}") from None
        # Store the options with their defaults filled in, so a run's params show them.
        object.__setattr__(self, "options", resolved.model_dump(mode="json"))
        return self


# --------------------------------------------------------------------------------------
# Training protocol (the paper's hyperparameter table)
# --------------------------------------------------------------------------------------

PROTOCOL_PRESETS: dict[str, dict[str, Any]] = {
    # The robosuite reference codebase's schedule: 2,500 env steps, then 1,000 updates.
    "robosuite": dict(
        batch_size=128,
        learning_starts=3_300,
        train_every=2_500,
        gradient_steps=1_000,
        actor_lr=1e-3,
        critic_lr=5e-4,
        alpha_lr=5e-4,
        policy_frequency=1,
        target_network_frequency=5,
        lle_batch_size=1_024,
        horizon=500,
    ),
    # The paper's default (CleanRL-style) SAC, used for Dexterous Gym: UTD 1.
    "default": dict(
        batch_size=256,
        learning_starts=5_000,
        train_every=1,
        gradient_steps=1,
        actor_lr=3e-4,
        critic_lr=1e-3,
        alpha_lr=1e-3,
        policy_frequency=2,
        target_network_frequency=1,
        lle_batch_size=2_048,
        horizon=None,
    ),
}


class Protocol(StrictModel):
    """The training schedule. Given as a preset name, or a mapping with ``preset`` and any
    per-field overrides; fields not given take the preset's value."""

    preset: Literal["robosuite", "default"] = Field(
        description="Base preset (DESIGN.md §5): 'robosuite' or 'default'."
    )
    batch_size: PositiveInt = Field(description="SAC minibatch size.")
    learning_starts: PositiveInt = Field(
        description="Env steps of uniform-random actions before the first update."
    )
    train_every: PositiveInt = Field(
        description="Env steps collected between training phases (1 = update after "
        "every env step). Values > 1 at gradient_steps = train_every collect K steps "
        "before K updates: faster, but the acting policy lags (not the default)."
    )
    gradient_steps: PositiveInt = Field(description="Critic updates per training phase.")
    actor_lr: PositiveFloat = Field(description="Adam learning rate of the actor.")
    critic_lr: PositiveFloat = Field(
        description="Adam learning rate of the critics and the shared reward encoder."
    )
    alpha_lr: PositiveFloat = Field(
        description="Adam learning rate of log(alpha) (CleanRL uses the Q lr)."
    )
    policy_frequency: PositiveInt = Field(
        description="Actor/alpha update period in critic updates. Every "
        "policy_frequency-th critic update is followed by policy_frequency actor and "
        "alpha steps (CleanRL's delayed update with compensation)."
    )
    target_network_frequency: PositiveInt = Field(
        description="Polyak-update the target encoder and critics every this many "
        "critic updates."
    )
    lle_batch_size: PositiveInt = Field(description="States per LLE update.")
    horizon: PositiveInt | None = Field(
        description="Episode length limit (truncation). null = the env's own default "
        "(robosuite 1,000; gymnasium envs their registered limit)."
    )

    @model_validator(mode="before")
    @classmethod
    def _expand_preset(cls, data: Any) -> Any:
        if isinstance(data, str):
            data = {"preset": data}
        if not isinstance(data, dict):
            return data  # pydantic reports the type error
        preset = data.get("preset")
        if preset not in PROTOCOL_PRESETS:
            raise ValueError(
                f"preset: unknown protocol preset {preset!r}; allowed: "
                f"{', '.join(PROTOCOL_PRESETS)}"
            )
        return {**PROTOCOL_PRESETS[preset], **data}


# --------------------------------------------------------------------------------------
# SAC, LLE, stop, eval, tracking
# --------------------------------------------------------------------------------------


class AuxiliarySettings(StrictModel):
    """The auxiliary-loss baselines' settings (methods sac_recon, sac_next, ...)."""

    weight: NonNegativeFloat = Field(
        1.0, description="Weight of the auxiliary loss in the critic loss."
    )
    hidden: PositiveInt = Field(256, description="Width of the auxiliary networks' MLPs.")
    spr_target_tau: float = Field(
        0.01, gt=0, le=1,
        description="sac_spr: EMA coefficient of the target encoder and projection, "
        "target <- tau * online + (1 - tau) * target after every critic step (1 = an "
        "undelayed copy). 0.01 is SPR's momentum 0.99 for training without augmentation.",
    )


class SACSettings(StrictModel):
    """SAC hyperparameters shared by both protocols, the backbone's sizes, and how the
    run is laid out on Ray."""

    gamma: float = Field(0.99, gt=0, le=1, description="Discount factor.")
    tau: float = Field(0.005, gt=0, le=1, description="Polyak coefficient of the targets.")
    buffer_size: PositiveInt = Field(1_000_000, description="Replay capacity in transitions.")
    initial_alpha: PositiveFloat = Field(0.2, description="Initial entropy coefficient.")
    autotune_alpha: bool = Field(True, description="Learn alpha towards the target entropy.")
    target_entropy: float | Literal["auto"] = Field(
        "auto", description="Target entropy; 'auto' = -action_dim."
    )
    feature_dim: PositiveInt = Field(
        128, description="Width d of the reward encoder's output (paper: 128)."
    )
    encoder_hidden: list[PositiveInt] = Field(
        [256], description="Hidden widths of the reward encoder D -> ... -> d."
    )
    actor_hidden: list[PositiveInt] = Field([256, 256], description="Actor head widths.")
    critic_hidden: list[PositiveInt] = Field([256, 256], description="Q head widths.")
    num_env_runners: NonNegativeInt = Field(
        0, description="Remote env-runner processes (0 = sample in the driver process)."
    )
    num_envs_per_env_runner: PositiveInt = Field(
        1, description="Vectorised envs per env runner."
    )
    auxiliary: AuxiliarySettings = Field(default_factory=AuxiliarySettings)
    torch_threads: PositiveInt = Field(
        1,
        description="torch intra-op threads per process. One is fastest for these "
        "small nets: the limit is single-threaded Python (DESIGN.md §7).",
    )


class LLESettings(StrictModel):
    """Hyperparameters of the LLE representation (paper §3, Algorithm 2; DESIGN.md §4).
    Used by the LLE methods; ignored by plain SAC."""

    window: int = Field(5, ge=2, description="Temporal window w; w-1 neighbours per state.")
    lr_w: PositiveFloat = Field(1e-2, description="Gradient-descent step size for W (eq. 1).")
    lr_z: PositiveFloat = Field(1e-3, description="Adam learning rate for z (eq. 2).")
    eps_w: NonNegativeFloat = Field(1e-15, description="Early-stopping threshold for W.")
    eps_z: NonNegativeFloat = Field(1e-10, description="Early-stopping threshold for z.")
    n_max_w: PositiveInt = Field(100, description="Maximum W steps per LLE update.")
    n_max_z: PositiveInt = Field(100, description="Maximum z steps per LLE update.")
    lambda_rec: NonNegativeFloat = Field(1.0, description="Weight of L_rec (eq. 3).")
    w_solver: Literal["gradient_descent", "closed_form"] = Field(
        "gradient_descent", description="How W is solved (paper: gradient_descent)."
    )
    closed_form_reg: PositiveFloat = Field(
        1e-3, description="Gram regulariser of the closed form, times trace(C)."
    )
    update_interval: PositiveInt | None = Field(
        None, description="Env steps between LLE updates; null = lle_batch_size."
    )
    token_size: PositiveInt = Field(
        1, description="Features per attention token (1 = the paper's scalar tokens)."
    )
    token_embed_dim: PositiveInt = Field(16, description="Attention embedding size e.")


class StopCriteria(StrictModel):
    """When a training run ends."""

    env_steps: PositiveInt = Field(description="Total environment steps to train for.")
    time_budget_s: PositiveFloat | None = Field(
        None, description="Optional wall-clock limit in seconds."
    )


class EvalSettings(StrictModel):
    """Deterministic-policy evaluation on a separate env instance."""

    interval_env_steps: NonNegativeInt = Field(
        0, description="Evaluate every this many env steps (0 = only at the end)."
    )
    episodes: PositiveInt = Field(5, description="Episodes per evaluation.")
    at_end: bool = Field(True, description="Evaluate once more after the last step.")
    train_return_window: PositiveInt = Field(
        10, description="Finished training episodes averaged in the logged training "
        "return and success rate."
    )


class TrackingSettings(StrictModel):
    """MLflow tracking. The URI resolves as --tracking-uri, then this field, then
    MLFLOW_TRACKING_URI, then a SQLite file ``mlflow.db`` in the working directory.
    Secrets (tokens) belong in MLflow's environment variables, never here."""

    enabled: bool = Field(True, description="Log this run to MLflow.")
    uri: str | None = Field(None, description="MLflow tracking URI.")
    experiment: str = Field("lle-service", min_length=1, description="MLflow experiment.")
    run_name: str | None = Field(None, description="Run name (default: env-method-seed).")
    tags: dict[str, str] = Field(default_factory=dict, description="Extra run tags.")
    log_checkpoint: bool = Field(True, description="Log the final checkpoint as artifact.")
    checkpoint_dir: str = Field(
        "checkpoints", description="Local folder for checkpoints (relative to the cwd)."
    )
    log_every_env_steps: PositiveInt = Field(
        1_000,
        description="Env steps per training iteration: one progress line and one row "
        "of metrics each (a protocol cycle is never split).",
    )


class Experiment(StrictModel):
    """One training run."""

    env: EnvSelection = Field(description="Environment and its options.")
    method: str = Field(description=f"Method name: one of {', '.join(known_methods())}.")
    protocol: Protocol = Field(
        default_factory=lambda: Protocol.model_validate("default"),
        description="Training protocol preset and overrides.",
    )
    seed: NonNegativeInt = Field(0, description="Seeds torch, numpy, envs and spaces.")
    sac: SACSettings = Field(default_factory=SACSettings)
    lle: LLESettings = Field(default_factory=LLESettings)
    stop: StopCriteria
    eval: EvalSettings = Field(default_factory=EvalSettings)
    tracking: TrackingSettings = Field(default_factory=TrackingSettings)

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str) -> str:
        if method not in METHODS:
            raise ValueError(
                f"unknown method {method!r}; allowed: {', '.join(known_methods())}"
            )
        return method

    @model_validator(mode="after")
    def _consistent(self) -> "Experiment":
        method = METHODS[self.method]
        fused_width = 2 * self.sac.feature_dim
        if method.fusion == "self_attention" and fused_width % self.lle.token_size:
            raise ValueError(
                f"lle.token_size ({self.lle.token_size}) must divide the fused width "
                f"2 * sac.feature_dim = {fused_width}"
            )
        if self.stop.env_steps < self.protocol.learning_starts:
            raise ValueError(
                f"stop.env_steps ({self.stop.env_steps}) is below "
                f"protocol.learning_starts ({self.protocol.learning_starts}): the run "
                "would never update"
            )
        return self

    @property
    def run_name(self) -> str:
        return self.tracking.run_name or f"{self.env.name}-{self.method}-s{self.seed}"

    def resolved_yaml(self) -> str:
        """The experiment with every default filled in, as YAML (logged as artifact)."""
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# --------------------------------------------------------------------------------------
# Sweeps
# --------------------------------------------------------------------------------------


class SweepGrid(StrictModel):
    """The grid of a sweep. Axes left out take the base experiment's value."""

    env: list[Union[str, dict[str, Any]]] | None = Field(
        None, min_length=1, description="Environments (names or {name, options})."
    )
    method: list[str] | None = Field(None, min_length=1, description="Method names.")
    seed: list[NonNegativeInt] | None = Field(None, min_length=1, description="Seeds.")
    params: dict[str, list[Any]] = Field(
        default_factory=dict,
        description="Dotted hyperparameter path -> values, e.g. 'lle.window': [3, 5, 7].",
    )
    variants: list[dict[str, Any]] | None = Field(
        None, min_length=1,
        description="One more axis whose values are override sets {dotted.path: value} "
        "({} = the base as is): e.g. one-at-a-time sensitivity grids, where a product of "
        "params would multiply the values of every parameter.",
    )

    @field_validator("params")
    @classmethod
    def _non_empty_axes(cls, params: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for path, values in params.items():
            if not values:
                raise ValueError(f"grid axis {path!r} has no values")
            if path.split(".")[0] in ("env", "method", "seed"):
                raise ValueError(f"use grid.{path.split('.')[0]} instead of params {path!r}")
        return params

    @field_validator("variants")
    @classmethod
    def _plain_variants(cls, variants: list[dict[str, Any]] | None):
        for variant in variants or []:
            for path in variant:
                if path.split(".")[0] in ("env", "method", "seed"):
                    raise ValueError(f"use grid.{path.split('.')[0]} instead of variant "
                                     f"path {path!r}")
        return variants


class TrialResources(StrictModel):
    """What one trial reserves on the cluster (a Tune placement group). The trial process
    runs the algorithm, its local learner and (with ``sac.num_env_runners: 0``) the
    sampling; each remote env runner of ``sac.num_env_runners`` gets a bundle of its own
    with 1 CPU on top of these."""

    cpus: PositiveFloat = Field(
        1.0, description="CPUs reserved for the trial process (learner + local sampling)."
    )
    gpus: NonNegativeFloat = Field(
        0.0, description="GPUs reserved for the trial process; > 0 puts the learner on "
        "the GPU (needs a CUDA build of torch on the workers)."
    )


class SweepCheckpointing(StrictModel):
    """Tune checkpoints of each trial: what a retried or resumed trial restarts from.

    A checkpoint is RLlib's ``Algorithm.save_to_path`` (RL module weights, the critic,
    actor, alpha and LLE optimizers' states, the update / target / LLE-schedule counters,
    the env runners' connector states and the metrics logger with the env-step counters)
    plus the trial's loop state (env steps, evaluation schedule, wall time) and its MLflow
    run id. The replay buffer is included only with ``store_buffer: true``; without it a
    restored trial starts with an empty buffer, refills it with ``protocol.learning_starts``
    env steps of its restored policy (counted in the env steps, no updates meanwhile), then
    continues updating. The last checkpoint of a trial (always written) is also logged to its
    MLflow run under ``checkpoint/``."""

    every_iterations: PositiveInt = Field(
        5, description="Checkpoint every this many training iterations (one iteration = "
        "tracking.log_every_env_steps env steps), and always after the last one."
    )
    num_to_keep: PositiveInt = Field(
        2, description="Checkpoints kept per trial (the newest ones)."
    )
    store_buffer: bool = Field(
        False, description="Include the replay buffer in checkpoints (exact resume; costs "
        "the buffer's raw size per checkpoint: (2 * obs_dim + action_dim + 5) * 4-8 bytes "
        "per stored transition)."
    )


class Sweep(StrictModel):
    """A grid of experiments sharing a base, run as one Ray Tune experiment: one trial per
    grid point, each trial one MLflow run in the MLflow experiment ``name``."""

    name: str = Field(
        min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
        description="Sweep name: the MLflow experiment of its runs and the prefix of its "
        "sweep id / Tune experiment folder (letters, digits, '_', '.', '-'). Overrides "
        "base.tracking.experiment.",
    )
    base: dict[str, Any] = Field(description="The base experiment (same keys as one).")
    grid: SweepGrid = Field(default_factory=SweepGrid)
    resources_per_trial: TrialResources = Field(default_factory=TrialResources)
    max_concurrent_trials: PositiveInt | None = Field(
        None, description="Upper bound on trials running at once (null = what fits)."
    )
    checkpoint: SweepCheckpointing = Field(default_factory=SweepCheckpointing)
    max_failures: NonNegativeInt = Field(
        2, description="Retries of a failed trial, each from its last checkpoint; a trial "
        "failing once more is marked FAILED (in Tune and in MLflow)."
    )

    def expand(self) -> list[Experiment]:
        """Every experiment of the grid, validated (raises ConfigError listing all)."""
        experiments, errors = _expand_sweep(self)
        if errors:
            raise ConfigError(errors)
        return experiments


def _set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ValueError(f"{dotted!r}: {key!r} is not a mapping")
    node[leaf] = value


VARIANTS_AXIS = "variants"


def sweep_axes(sweep: Sweep) -> list[tuple[str, list[Any]]]:
    """The grid's axes, in expansion order: env, method, seed, the params paths, then
    ``variants`` (whose values are override sets)."""
    grid = sweep.grid
    axes: list[tuple[str, list[Any]]] = []
    if grid.env is not None:
        axes.append(("env", grid.env))
    if grid.method is not None:
        axes.append(("method", grid.method))
    if grid.seed is not None:
        axes.append(("seed", grid.seed))
    axes.extend(grid.params.items())
    if grid.variants is not None:
        axes.append((VARIANTS_AXIS, grid.variants))
    return axes


def apply_grid_point(base: dict[str, Any], point: dict[str, Any]) -> dict[str, Any]:
    """The experiment data of one grid point ``{axis: value}`` on ``base`` (a copy)."""
    data = copy.deepcopy(base)
    for path, value in point.items():
        if path == VARIANTS_AXIS:
            for sub_path, sub_value in value.items():
                _set_path(data, sub_path, sub_value)
        else:
            _set_path(data, path, value)
    return data


def _expand_sweep(sweep: Sweep, source: str = "<sweep>") -> tuple[list[Experiment], list[str]]:
    axes = sweep_axes(sweep)
    experiments: list[Experiment] = []
    errors: list[str] = []
    seen: set[str] = set()
    for combo in itertools.product(*(values for _, values in axes)):
        data = apply_grid_point(sweep.base, {path: v for (path, _), v in zip(axes, combo)})
        label = ", ".join(f"{path}={value!r}" for (path, _), value in zip(axes, combo))
        try:
            experiments.append(Experiment.model_validate(data))
        except ValidationError as err:
            for line in format_validation_error(err, source=source, prefix="base"):
                # The same bad value shows up in many combinations: report it once.
                msg = f"{line} [grid point: {label or 'base'}]"
                key = line
                if key not in seen:
                    seen.add(key)
                    errors.append(msg)
    return experiments, errors


# --------------------------------------------------------------------------------------
# Loading YAML with precise error messages
# --------------------------------------------------------------------------------------


class ConfigError(ValueError):
    """A config file failed to load; ``errors`` holds one line per problem."""

    def __init__(self, errors: list[str]):
        self.errors = errors
        super().__init__("\n".join(errors))


def _line_index(node: yaml.Node, path: tuple = ()) -> dict[tuple, int]:
    """Map each key path of a composed YAML document to its 1-based line number."""
    index = {path: node.start_mark.line + 1}
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = path + (key_node.value,)
            index.update(_line_index(value_node, key))
            index[key] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            index.update(_line_index(item, path + (str(i),)))
    return index


def format_validation_error(
    err: ValidationError,
    *,
    source: str,
    lines: dict[tuple, int] | None = None,
    prefix: str | None = None,
) -> list[str]:
    """One ``file:line: field.path: message (got value)`` line per pydantic error."""
    out = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"] if not str(p).startswith("function-")]
        full = ([prefix] if prefix else []) + loc
        line = None
        if lines:
            probe = tuple(full)
            while probe and probe not in lines:
                probe = probe[:-1]
            line = lines.get(probe)
        where = f"{source}:{line}" if line else source
        field = ".".join(full) or "<top level>"
        msg = e["msg"].removeprefix("Value error, ")
        got = ""
        if e["type"] not in ("missing",) and "input" in e and not isinstance(
            e["input"], dict
        ):
            got = f" (got {e['input']!r})"
        out.append(f"{where}: {field}: {msg}{got}")
    return out


def _is_sweep(data: dict[str, Any]) -> bool:
    return "base" in data or "grid" in data


def parse_config(
    data: Any, *, source: str = "<config>", lines: dict[tuple, int] | None = None
) -> Union[Experiment, Sweep]:
    """Validate a parsed mapping as an experiment or (if it has base/grid) a sweep."""
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: expected a mapping at the top level, got {type(data).__name__}"])
    model = Sweep if _is_sweep(data) else Experiment
    try:
        config = model.model_validate(data)
    except ValidationError as err:
        errors = format_validation_error(err, source=source, lines=lines)
        if model is Sweep and isinstance(data.get("base"), dict):
            # Also report the base experiment's own problems with their lines.
            try:
                Experiment.model_validate(data["base"])
            except ValidationError as base_err:
                errors += format_validation_error(
                    base_err, source=source, lines=lines, prefix="base"
                )
        raise ConfigError(errors) from None
    if isinstance(config, Sweep):
        _, errors = _expand_sweep(config, source=source)
        if errors:
            # Point at the grid line where we can; the message names the field.
            raise ConfigError(errors)
    return config


def load_config(path: str | Path) -> Union[Experiment, Sweep]:
    """Load and validate an experiment or sweep YAML file; raises ConfigError."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError([f"{source}: cannot read: {err.strerror}"]) from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{source}:{mark.line + 1}" if mark else source
        raise ConfigError([f"{where}: invalid YAML: {getattr(err, 'problem', err)}"]) from None
    lines = _line_index(node) if node is not None else {}
    return parse_config(data, source=source, lines=lines)


def load_experiment(path: str | Path) -> Experiment:
    config = load_config(path)
    if not isinstance(config, Experiment):
        raise ConfigError([f"{path}: is a sweep file; use `lle-service sweep` for it"])
    return config


def apply_overrides(experiment: Experiment, overrides: list[str]) -> Experiment:
    """Apply ``dotted.path=value`` overrides (values parsed as YAML) and re-validate."""
    data = experiment.model_dump(mode="json")
    for item in overrides:
        if "=" not in item:
            raise ConfigError([f"--set {item!r}: expected dotted.path=value"])
        path, raw = item.split("=", 1)
        _set_path(data, path.strip(), yaml.safe_load(raw))
    try:
        return Experiment.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source="--set")) from None
