"""The experiment schema: the single source of truth for every setting of one training run.

An experiment file (YAML) has the top-level keys ``env``, ``method``, ``method_options``,
``protocol``, ``seed``, ``sac``, ``lle``, ``stop``, ``eval`` and ``tracking``; each is one model
below (``method_options``: the method's own model, ``lle_service.config.methods``), and every
field carries its documentation in its ``description``. Every model forbids unknown keys.

Protocol presets are the paper's two training protocols (its hyperparameter table,
docs/design.md "Protocols"); any field of a preset can be overridden::

    protocol: robosuite                       # the preset as is
    protocol: {preset: default, batch_size: 64, learning_starts: 1000}
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal
from urllib.parse import parse_qsl, urlsplit

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from lle_service.config.errors import SECRET_ERROR, field_error, scrub_secrets, short_repr
from lle_service.config.methods import BUILTIN_METHODS, get_method, strict_options_model
from lle_service.envs import EnvCheckError, UnknownEnvironmentError, get_env_spec
from lle_service.plugins import PluginError


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are re-validated on
    assignment, every float must be finite (``inf`` / ``nan`` are errors everywhere: a
    nan would slip past every bound), and field docs come from the ``description``s."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


PositiveInt = Annotated[int, Field(gt=0)]
NonNegativeInt = Annotated[int, Field(ge=0)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]

# Upper bounds (a value no machine can serve is an error before anything starts;
# each is stated in its field's description). Far above the paper's values (widths 256,
# 500k env steps, 10 evaluation episodes), below what would exhaust a node or never end.
MAX_WIDTH = 8_192  # network widths and feature sizes
MAX_LAYERS = 16  # hidden layers per MLP
MAX_ENV_STEPS = 10**10  # step budgets and every step count
MAX_BATCH = 1 << 20  # minibatch sizes
MAX_BUFFER = 10**9  # replay capacity (the machine's memory is checked on top)
MAX_PROCESSES = 1_024  # env runners, envs per runner, threads
MAX_EPISODES = 10_000  # evaluation episodes, averaging windows
MAX_ITERATIONS = 1_000_000  # inner-loop iteration limits and update periods
#: A seed as numpy's and gymnasium's seeding takes it: an int (never a bool or a float).
MAX_SEED = 2**32 - 1
Seed = Annotated[int, Field(strict=True, ge=0, le=MAX_SEED)]
def _non_finite_path(value: Any, path: str = "") -> tuple[str, float] | None:
    """The path and value of the first non-finite float inside ``value`` (nested dicts and
    lists)."""
    if isinstance(value, float) and not math.isfinite(value):
        return path, value
    items = value.items() if isinstance(value, dict) else (
        enumerate(value) if isinstance(value, list) else ())
    for key, item in items:
        found = _non_finite_path(item, f"{path}.{key}" if path else str(key))
        if found is not None:
            return found
    return None


# --------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------


class EnvSelection(StrictModel):
    """Which environment to train on, and its options (validated by the env's own
    options model, see ``lle-service envs``). A Gymnasium id (``gymnasium:<id>``) is built
    once here, in a child process, to check its options and learn its dims (cached per id
    and options: a sweep builds each once)."""

    name: str = Field(
        description="Environment name: a built-in or installed one (see `lle-service envs`), "
        "or any Gymnasium id as gymnasium:<id> (gymnasium:<module>:<id> imports <module> "
        "first)."
    )
    options: dict[str, Any] = Field(
        default_factory=dict, description="Environment-specific options (for a Gymnasium id: "
        "gymnasium.make keyword arguments)."
    )

    @model_validator(mode="before")
    @classmethod
    def _name_shorthand(cls, data: Any) -> Any:
        # `env: Pendulum-v1` is shorthand for `env: {name: Pendulum-v1}`.
        return {"name": data} if isinstance(data, str) else data

    @field_validator("name")
    @classmethod
    def _known_name(cls, name: str) -> str:
        try:
            get_env_spec(name)  # an installed plugin's entry points are read only here
        except UnknownEnvironmentError as err:
            raise ValueError(err.describe(short_repr(name))) from None
        except EnvCheckError as err:
            raise ValueError(err.message) from None
        except PluginError as err:
            raise ValueError(str(err)) from None
        return name

    @model_validator(mode="after")
    def _valid_options(self) -> "EnvSelection":
        spec = get_env_spec(self.name)
        bad = _non_finite_path(self.options)
        if bad is not None:  # the env options models are not ours: finiteness checked here
            path, value = bad
            raise field_error(f"options.{path}", "Input should be a finite number", value,
                              related=("options",))
        try:
            resolved = spec.options_model.model_validate(self.options)
        except ValidationError as err:
            # One line, named by the first bad option (the others follow in its message).
            problems = [(".".join(["options", *(str(p) for p in e["loc"])]),
                         e["msg"].removeprefix("Value error, "), e.get("input"))
                        for e in err.errors()]
            (field, message, got), rest = problems[0], problems[1:]
            message += "".join(f"; {f}: {m}" for f, m, _ in rest)
            raise field_error(field, message, None if isinstance(got, dict) else got,
                              related=("options",)) from None
        try:
            spec.declared_shape(resolved)  # a Gymnasium id is built once here (cached)
        except EnvCheckError as err:
            raise field_error(err.field, err.message, related=("options", "name")) from None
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
        description="Base preset (docs/design.md §5): 'robosuite' or 'default'."
    )
    batch_size: PositiveInt = Field(
        le=MAX_BATCH, description="SAC minibatch size (at most 2^20 and sac.buffer_size)."
    )
    learning_starts: PositiveInt = Field(
        le=MAX_ENV_STEPS,
        description="Env steps of uniform-random actions before the first update (at most "
        "10^10).",
    )
    train_every: PositiveInt = Field(
        le=MAX_ENV_STEPS,
        description="Env steps collected between training phases (1 = update after "
        "every env step). Values > 1 at gradient_steps = train_every collect K steps "
        "before K updates: faster, but the acting policy lags (not the default). At most "
        "10^10."
    )
    gradient_steps: PositiveInt = Field(
        le=MAX_ITERATIONS, description="Critic updates per training phase (at most 10^6)."
    )
    actor_lr: PositiveFloat = Field(description="Adam learning rate of the actor.")
    critic_lr: PositiveFloat = Field(
        description="Adam learning rate of the critics and the shared reward encoder."
    )
    alpha_lr: PositiveFloat = Field(
        description="Adam learning rate of log(alpha) (CleanRL uses the Q lr)."
    )
    policy_frequency: PositiveInt = Field(
        le=MAX_ITERATIONS,
        description="Actor/alpha update period in critic updates. Every "
        "policy_frequency-th critic update is followed by policy_frequency actor and "
        "alpha steps (CleanRL's delayed update with compensation). At most 10^6."
    )
    target_network_frequency: PositiveInt = Field(
        le=MAX_ITERATIONS,
        description="Polyak-update the target encoder and critics every this many "
        "critic updates (at most 10^6)."
    )
    lle_batch_size: PositiveInt = Field(
        le=MAX_BATCH,
        description="States per LLE update (at most 2^20 and, for the LLE methods, "
        "sac.buffer_size).",
    )
    horizon: PositiveInt | None = Field(
        le=MAX_ENV_STEPS,
        description="Episode length limit (truncation). null = the env's own default "
        "(robosuite 1,000; gymnasium envs their registered limit). At most 10^10."
    )

    @model_validator(mode="before")
    @classmethod
    def _expand_preset(cls, data: Any) -> Any:
        if isinstance(data, str):
            data = {"preset": data}
        if not isinstance(data, dict):
            return data  # pydantic reports the type error
        preset = data.get("preset")
        if not isinstance(preset, str) or preset not in PROTOCOL_PRESETS:
            raise ValueError(
                f"preset: unknown protocol preset {short_repr(preset)}; allowed: "
                f"{', '.join(PROTOCOL_PRESETS)}"
            )
        return {**PROTOCOL_PRESETS[preset], **data}


# --------------------------------------------------------------------------------------
# SAC, LLE, stop, eval, tracking
# --------------------------------------------------------------------------------------


class AuxiliarySettings(StrictModel):
    """The auxiliary-loss slot of the backbone, for every method with an auxiliary loss
    (sac_recon, sac_spr, ..., and installed ones); a method's own options are its
    ``method_options``."""

    weight: NonNegativeFloat = Field(
        1.0, description="Weight of the auxiliary loss in the critic loss."
    )
    hidden: PositiveInt = Field(
        256, le=MAX_WIDTH, description="Width of the auxiliary networks' MLPs (the built-in "
        "baselines'; a loss reads it as self.hidden; at most 8,192)."
    )

    @model_validator(mode="before")
    @classmethod
    def _moved(cls, data: Any) -> Any:
        if isinstance(data, dict) and "spr_target_tau" in data:
            raise field_error("spr_target_tau", "moved to method_options.target_tau (method "
                              "sac_spr)", data["spr_target_tau"])
        return data


class SACSettings(StrictModel):
    """SAC hyperparameters shared by both protocols, the backbone's sizes, and how the
    run is laid out on Ray."""

    gamma: float = Field(0.99, gt=0, lt=1, description="Discount factor, in (0, 1).")
    tau: float = Field(
        0.005, gt=0, le=1, description="Polyak coefficient of the targets, in (0, 1]."
    )
    buffer_size: PositiveInt = Field(
        1_000_000, le=MAX_BUFFER,
        description="Replay capacity in transitions (at most 10^9; validation also "
        "checks that the buffer, (8 * obs_dim + 4 * action_dim + 38) bytes per transition, "
        "fits the memory available, times max_concurrent_trials in a sweep).",
    )
    initial_alpha: PositiveFloat = Field(0.2, description="Initial entropy coefficient.")
    autotune_alpha: bool = Field(True, description="Learn alpha towards the target entropy.")
    target_entropy: float | Literal["auto"] = Field(
        "auto", description="Target entropy; 'auto' = -action_dim."
    )
    feature_dim: PositiveInt = Field(
        128, le=MAX_WIDTH,
        description="Width d of the reward encoder's output (paper: 128; at most 8,192).",
    )
    encoder_hidden: list[Annotated[int, Field(gt=0, le=MAX_WIDTH)]] = Field(
        [256], max_length=MAX_LAYERS,
        description="Hidden widths of the reward encoder D -> ... -> d (at most 16 layers "
        "of at most 8,192).",
    )
    actor_hidden: list[Annotated[int, Field(gt=0, le=MAX_WIDTH)]] = Field(
        [256, 256], max_length=MAX_LAYERS,
        description="Actor head widths (at most 16 layers of at most 8,192).",
    )
    critic_hidden: list[Annotated[int, Field(gt=0, le=MAX_WIDTH)]] = Field(
        [256, 256], max_length=MAX_LAYERS,
        description="Q head widths (at most 16 layers of at most 8,192).",
    )
    num_env_runners: NonNegativeInt = Field(
        0, le=MAX_PROCESSES,
        description="Remote env-runner processes (0 = sample in the driver process; at "
        "most 1,024; validation also checks their memory, ~0.5 GiB each, against the "
        "machine's).",
    )
    num_envs_per_env_runner: PositiveInt = Field(
        1, le=MAX_PROCESSES, description="Vectorised envs per env runner (at most 1,024)."
    )
    auxiliary: AuxiliarySettings = Field(default_factory=AuxiliarySettings)
    architecture: Literal["shared_encoder", "vanilla"] = Field(
        "shared_encoder",
        description="Network layout. 'shared_encoder' (every paper method): a reward "
        "encoder D -> 256 -> feature_dim shared by the actor and both critics. 'vanilla' "
        "(method sac only): CleanRL's layout, independent actor and twin critic MLPs "
        "(actor_hidden, critic_hidden) on the raw observation, no encoder; the reference "
        "point against an independent SAC implementation (docs/design.md §4).",
    )
    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto",
        description="Where the learner (networks, optimizers, updates) runs: 'cuda' (the "
        "first GPU visible to the process, through RLlib's num_gpus_per_learner; in a sweep, "
        "reserve one with resources_per_trial.gpus), 'cpu', or 'auto' (cuda if torch sees a "
        "GPU, else cpu). Env runners always act on the CPU.",
    )
    compile: bool = Field(
        False,
        description="torch.compile (inductor) the update's loss functions, forward and "
        "backward. Compiling runs during the first updates (tens of seconds to minutes, "
        "inside the first training iteration's time; benchmarks/update_cost.py reports it "
        "and the per-update gain, docs/throughput.md).",
    )
    torch_threads: PositiveInt = Field(
        1, le=MAX_PROCESSES,
        description="torch intra-op threads per process. One is fastest for these "
        "small nets: the limit is single-threaded Python (docs/design.md §7). At most 1,024.",
    )


class LLESettings(StrictModel):
    """Hyperparameters of the LLE representation (paper §3, Algorithm 2; docs/design.md §4).
    Used by the LLE methods; ignored by plain SAC."""

    window: int = Field(
        5, ge=2, le=1_000,
        description="Temporal window w; w-1 neighbours per state. At most 1,000 and, for "
        "the LLE methods, at most the episode length (protocol.horizon, else the env's "
        "default horizon).",
    )
    lr_w: PositiveFloat = Field(
        1e-2, description="w_solver gradient_descent: step size for W (eq. 1) on each "
        "neighbourhood's Gram matrix normalised to mean squared neighbour distance 1 "
        "(scale-free; the stable step is >= 0.5 / (window - 1), larger steps are capped at "
        "it and logged as lle/w_capped_fraction). Unused by closed_form."
    )
    lr_z: PositiveFloat = Field(1e-3, description="Adam learning rate for z (eq. 2).")
    eps_w: NonNegativeFloat = Field(
        1e-15, description="w_solver gradient_descent: early-stopping threshold on the "
        "decrease of L_W (Algorithm 2). Unused by closed_form."
    )
    eps_z: NonNegativeFloat = Field(1e-10, description="Early-stopping threshold for z.")
    n_max_w: PositiveInt = Field(
        100, le=MAX_ITERATIONS, description="w_solver gradient_descent: maximum W steps "
        "per LLE update (at most 10^6)."
    )
    n_max_z: PositiveInt = Field(
        100, le=MAX_ITERATIONS, description="Maximum z steps per LLE update (at most 10^6)."
    )
    lambda_rec: NonNegativeFloat = Field(1.0, description="Weight of L_rec (eq. 3).")
    w_solver: Literal["gradient_descent", "closed_form"] = Field(
        "closed_form", description="How W (eq. 1) is solved: 'closed_form' (the exact "
        "regularised minimiser, the default: measured on replay data it is 10-40x faster "
        "than 100 GD steps, and the paper's GD at lr_w 1e-2 stays 2-56% above its L_W; "
        "docs/sac_lle.md) or 'gradient_descent' (the paper's Algorithm 2: projected GD "
        "with early stopping, lr_w / eps_w / n_max_w)."
    )
    closed_form_reg: PositiveFloat = Field(
        1e-3, description="Gram regulariser of the closed form, times trace(C)."
    )
    update_interval: PositiveInt | None = Field(
        None, description="LLE_Update every this many update_interval_unit (Algorithm 1's "
        "lle_update_interval); null = protocol.lle_batch_size of that unit."
    )
    update_interval_unit: Literal["updates", "env_steps"] = Field(
        "updates", description="What update_interval counts: 'updates' = SAC minibatch "
        "updates (the paper's Algorithm 1: 'training iteration mod lle_update_interval'; an "
        "LLE update runs right after every interval-th SAC update), 'env_steps' = environment "
        "steps (checked after each protocol cycle's updates). Under the robosuite protocol "
        "they give 0.98 vs 2.44 LLE updates per 1,000 SAC updates (docs/design.md §4)."
    )
    token_size: PositiveInt = Field(
        1, le=MAX_WIDTH,
        description="Features per attention token (1 = the paper's scalar tokens; at most "
        "8,192).",
    )
    token_embed_dim: PositiveInt = Field(
        16, le=1_024, description="Attention embedding size e (at most 1,024)."
    )


class StopCriteria(StrictModel):
    """When a training run ends."""

    env_steps: PositiveInt = Field(
        le=MAX_ENV_STEPS,
        description="Total environment steps to train for (at most 10^10: weeks at the "
        "fastest measured rate).",
    )
    time_budget_s: PositiveFloat | None = Field(
        None, le=366 * 86_400,
        description="Optional wall-clock limit in seconds (at most a year).",
    )


class EvalSettings(StrictModel):
    """Deterministic-policy evaluation on a separate env instance."""

    interval_env_steps: NonNegativeInt = Field(
        0, le=MAX_ENV_STEPS,
        description="Evaluate every this many env steps (0 = only at the end; at most "
        "10^10).",
    )
    episodes: PositiveInt = Field(
        5, le=MAX_EPISODES, description="Episodes per evaluation (at most 10,000)."
    )
    at_end: bool = Field(True, description="Evaluate once more after the last step.")
    train_return_window: PositiveInt = Field(
        10, le=MAX_EPISODES,
        description="Finished training episodes averaged in the logged training "
        "return and success rate (at most 10,000)."
    )


#: Query-parameter names (substrings) that carry credentials.
_SECRET_WORDS = ("token", "password", "passwd", "secret", "signature", "credential",
                 "apikey", "api_key")


class TrackingSettings(StrictModel):
    """MLflow tracking. The URI resolves as --tracking-uri, then this field, then
    MLFLOW_TRACKING_URI, then a SQLite file ``mlflow.db`` in the working directory.
    Secrets (tokens) belong in MLflow's environment variables, never here."""

    enabled: bool = Field(True, description="Log this run to MLflow.")
    uri: str | None = Field(
        None,
        description="MLflow tracking URI, without credentials: a URI with "
        "user:password@ or a credential query (?token=, ?password=, ...) is an error "
        "(use MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD / MLFLOW_TRACKING_TOKEN).",
    )
    experiment: str = Field("lle-service", min_length=1, description="MLflow experiment.")
    run_name: str | None = Field(None, description="Run name (default: env-method-seed).")
    tags: dict[str, str] = Field(default_factory=dict, description="Extra run tags.")
    log_checkpoint: bool = Field(True, description="Log the final checkpoint as artifact.")
    checkpoint_dir: str = Field(
        "checkpoints", description="Local folder for checkpoints (relative to the cwd)."
    )
    log_every_env_steps: PositiveInt = Field(
        1_000, le=MAX_ENV_STEPS,
        description="Env steps per training iteration: one progress line and one row "
        "of metrics each (a protocol cycle is never split). At most 10^10.",
    )
    retry_budget_s: PositiveFloat = Field(
        600.0,
        description="How long metric rows may wait for an unreachable tracking server: "
        "they queue locally and are resent in order (training goes on meanwhile); once "
        "the oldest unsent row is older than this, the run fails with one line naming the "
        "env steps not logged (never a silent gap).",
    )
    max_queued_rows: PositiveInt = Field(
        1_000,
        description="Bound of that local queue, in metric rows (one row per training "
        "iteration); a full queue fails the run the same way.",
    )

    @field_validator("uri")
    @classmethod
    def _no_credentials(cls, uri: str | None) -> str | None:
        # A config file is shared (git, sweep state, MLflow artifacts), a secret
        # in it leaks; MLflow reads credentials from its environment variables.
        if uri is None:
            return uri
        try:
            has_password = urlsplit(uri).password is not None
            query_keys = [k.lower() for k, _ in parse_qsl(urlsplit(uri).query)]
        except ValueError:  # not a URL (e.g. a bad IPv6 host): the pattern check remains
            has_password, query_keys = False, []
        secret_query = any(word in key for key in query_keys for word in _SECRET_WORDS)
        if has_password or secret_query or scrub_secrets(uri) != uri:
            raise PydanticCustomError(
                SECRET_ERROR,
                "credentials do not belong in a config file; remove them from the URI and "
                "set MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD (or "
                "MLFLOW_TRACKING_TOKEN) in the environment, or pass the whole URI as "
                "$MLFLOW_TRACKING_URI",
            )
        return uri


class Experiment(StrictModel):
    """One training run."""

    env: EnvSelection = Field(description="Environment and its options.")
    method: str = Field(
        description=f"Method name: one of {', '.join(sorted(BUILTIN_METHODS))}, or one an "
        "installed package adds (`lle-service methods` lists them)."
    )
    method_options: dict[str, Any] = Field(
        default_factory=dict, validate_default=True,
        description="The method's own options, validated by its options model (see "
        "`lle-service methods`); stored with its defaults filled in.",
    )
    protocol: Protocol = Field(
        default_factory=lambda: Protocol.model_validate("default"),
        description="Training protocol preset and overrides.",
    )
    seed: Seed = Field(
        0, description="Seeds torch, numpy, envs and spaces: an integer in [0, 2^32 - 1]."
    )
    sac: SACSettings = Field(default_factory=SACSettings)
    lle: LLESettings = Field(default_factory=LLESettings)
    stop: StopCriteria
    eval: EvalSettings = Field(default_factory=EvalSettings)
    tracking: TrackingSettings = Field(default_factory=TrackingSettings)

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str) -> str:
        try:
            get_method(method)  # loads an installed method's plugin on first use
        except ValueError as err:  # UnknownMethodError, PluginError: one line each
            raise ValueError(str(err)) from None
        return method

    @field_validator("method_options")
    @classmethod
    def _valid_method_options(cls, options: dict[str, Any],
                              info: ValidationInfo) -> dict[str, Any]:
        if "method" not in info.data:
            return options  # the method itself is invalid: reported there
        model = strict_options_model(get_method(info.data["method"]).options)
        # A ValidationError raised here is reported per field, as method_options.<field>.
        return model.model_validate(options).model_dump(mode="json")

    @model_validator(mode="after")
    def _consistent(self) -> "Experiment":
        method = get_method(self.method)
        if self.protocol.batch_size > self.sac.buffer_size:
            raise field_error(
                "protocol.batch_size",
                f"must be at most sac.buffer_size ({self.sac.buffer_size:,}): a minibatch "
                "cannot hold more transitions than the replay buffer",
                self.protocol.batch_size, related=("sac.buffer_size", "protocol"))
        if method.uses_lle and self.protocol.lle_batch_size > self.sac.buffer_size:
            raise field_error(
                "protocol.lle_batch_size",
                f"must be at most sac.buffer_size ({self.sac.buffer_size:,}) for the LLE "
                f"method {self.method}", self.protocol.lle_batch_size,
                related=("sac.buffer_size", "protocol", "method"))
        horizon = self.protocol.horizon or get_env_spec(self.env.name).default_horizon
        if method.uses_lle and horizon is not None and self.lle.window > horizon:
            where = "protocol.horizon" if self.protocol.horizon else f"{self.env.name}'s horizon"
            raise field_error(
                "lle.window",
                f"must be at most the episode length ({where} = {horizon}): a temporal "
                "window cannot be longer than an episode", self.lle.window,
                related=("protocol.horizon", "env"))
        fused_width = 2 * self.sac.feature_dim
        attention = "self_attention" in (method.fusion, method.second_encoder_fusion)
        if attention and fused_width % self.lle.token_size:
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

    @model_validator(mode="after")
    def _architecture_fits_method(self) -> "Experiment":
        if self.sac.architecture == "vanilla" and self.method != "sac":
            raise ValueError(
                f"sac.architecture: 'vanilla' is for method sac only (method {self.method!r} "
                "builds on the shared encoder); allowed: shared_encoder"
            )
        return self

    @property
    def run_name(self) -> str:
        return self.tracking.run_name or f"{self.env.name}-{self.method}-s{self.seed}"

    def resolved_yaml(self) -> str:
        """The experiment with every default filled in, as YAML (logged as artifact)."""
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)
