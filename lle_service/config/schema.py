"""The experiment schema: the single source of truth for every setting of one training run.

An experiment file (YAML) has the top-level keys ``env``, ``method``, ``protocol``, ``seed``,
``sac``, ``lle``, ``stop``, ``eval`` and ``tracking``; each is one model below, and every field
carries its documentation in its ``description``. Every model forbids unknown keys.

Protocol presets are the paper's two training protocols (its hyperparameter table,
docs/design.md "Protocols"); any field of a preset can be overridden::

    protocol: robosuite                       # the preset as is
    protocol: {preset: default, batch_size: 64, learning_starts: 1000}
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from lle_service.config.methods import METHODS, known_methods
from lle_service.envs import get_env_spec, known_env_names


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
