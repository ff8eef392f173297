"""Experiment (our schema) -> ``BackboneSACConfig`` (RLlib's fluent builder).

This is the only place where schema fields meet RLlib names; every field of
``Experiment`` used for training is mapped here, so the two cannot silently diverge.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch
from ray.rllib.env.env_context import EnvContext
from ray.tune.registry import register_env

from lle_service.config import ConfigError, Experiment
from lle_service.config.methods import BUILTIN_FUSIONS, get_method, method_package
from lle_service.config.schema import MAX_PROCESSES
from lle_service.envs import make_env
from lle_service.plugins import BUILTIN_PACKAGE
from rllib_models.aux_losses import import_object, load_loss_class
from rllib_models.sac_algorithm import BackboneSACConfig

#: The name under which our env creator is registered with Ray (in every process that
#: unpickles the config: ``register_env`` travels with the function).
RLLIB_ENV_NAME = "lle_service_env"
SUCCESS_RATE = "success_rate"


class _DropMessages(logging.Filter):
    """Drops log records containing any of ``needles``: notices RLlib prints for every run
    that say nothing about it."""

    def __init__(self, *needles: str):
        super().__init__()
        self.needles = needles

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(needle in message for needle in self.needles)


# RLlib 2.60 warns on every config validation that the new API stack (the default, and
# what we use on purpose) is in use.
for _name in ("ray.rllib.algorithms.algorithm_config", "ray.rllib.algorithms.sac.sac"):
    logging.getLogger(_name).addFilter(_DropMessages("on the new API stack"))
# RLlib 2.60's own RLModule.__init__ builds its deprecated RLModuleConfig for every module
# (ray/rllib/core/rl_module/rl_module.py:463), however the module is constructed: ours are
# built with the current signature (RLModuleSpec.build: observation_space=, action_space=,
# inference_only=, model_config=), so the "RLModule(config=...) has been deprecated" warning
# it then prints once per process is about RLlib's code, not ours.
logging.getLogger("ray._common.deprecation").addFilter(
    _DropMessages("RLModule(config=[RLModuleConfig object])"))


def env_constructor_seed(seed: int | None, worker_index: int, vector_index: int) -> int | None:
    """The constructor seed of one training env: the run's seed, offset per env runner by
    ``MAX_PROCESSES`` (the most envs one runner may hold, so no two envs of a run share a
    seed) and per sub-env by its vector index; None for an unseeded run."""
    if seed is None:
        return None
    return seed + worker_index * MAX_PROCESSES + vector_index


def rllib_env_creator(env_config: dict[str, Any]):
    """Build one env of the registry inside an env runner (RLlib passes an EnvContext).

    The env gets a constructor seed (``env_constructor_seed``), not only RLlib's reset seeds:
    some envs draw randomness once, when their model is built (robosuite's object sizes,
    e.g. Lift's cube, with hard_reset off), and no reset(seed=...) redraws it, so built
    unseeded two trainings of one seed trained on differently sized cubes. Gymnasium envs
    behave as before: RLlib's first reset passes its own seed, which takes precedence over
    the constructor's, and the sub-envs' own spaces, which it seeds, are never sampled
    (warm-up actions come from the vector env's space, ``_on_environment_created``)."""
    worker_index = getattr(env_config, "worker_index", 0) or 0
    # RLlib 2.60's env runner hands the one EnvContext it made for this vector env (always
    # vector_index 0) to each of its sub-env builds, in order: counting the builds on that
    # object numbers the sub-envs. A fresh context (a rebuilt env runner's) counts from 0.
    vector_index = getattr(env_config, "vector_index", 0) or 0
    if isinstance(env_config, EnvContext):
        built = getattr(env_config, "_lle_envs_built", 0)
        env_config._lle_envs_built = built + 1
        vector_index += built
    return make_env(
        env_config["name"], env_config.get("options") or {}, horizon=env_config.get("horizon"),
        seed=env_constructor_seed(env_config.get("seed"), worker_index, vector_index),
    )


def _on_environment_created(*, env_runner, env, **kwargs) -> None:
    """Per env-runner process setup: torch threads, and the seed of the vector env's
    action space (uniform-random warm-up actions come from it; RLlib seeds the envs'
    resets but not this space)."""
    torch.set_num_threads(env_runner.config.torch_threads)
    if env_runner.config.seed is not None:
        env.action_space.seed(int(env_runner.config.seed + (env_runner.worker_index or 0)))


def _on_episode_end(*, episode, env_runner, metrics_logger, **kwargs) -> None:
    """Log the task's success flag of each finished episode, where the env reports one."""
    info = episode.get_infos(-1)
    if isinstance(info, dict) and "is_success" in info:
        metrics_logger.log_value(
            SUCCESS_RATE,
            float(bool(info["is_success"])),
            window=env_runner.config.metrics_num_episodes_for_smoothing,
        )


def method_origin(name: str) -> str | None:
    """``package:name`` of an installed method's plugin; None for a built-in method."""
    package = method_package(name)
    return None if package == BUILTIN_PACKAGE else f"{package}:{name}"


def check_method_code(experiment: Experiment) -> None:
    """Import the code the experiment's method names (its loss class, its own fusion), so a
    plugin whose code is missing or wrong is one line (ConfigError) before Ray starts."""
    spec = get_method(experiment.method)
    origin = method_origin(experiment.method)
    who = f"method {experiment.method}" + (f" (plugin {origin})" if origin else "")
    fusion = spec.second_encoder_fusion
    for field, path, kind in (("loss", spec.loss, "AuxiliaryLoss subclass"),
                              ("second_encoder_fusion",
                               fusion if fusion not in BUILTIN_FUSIONS else None, "class")):
        if path is None:
            continue
        try:
            obj = load_loss_class(path) if field == "loss" else import_object(path)
            if not isinstance(obj, type):
                raise TypeError(f"{path} is a {type(obj).__name__}, not a class")
        except Exception as err:  # a plugin's import can raise anything: one line, no trace
            text = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise ConfigError([f"{who}: {field} {path!r} (an {kind}) cannot be used: "
                               f"{type(err).__name__}{': ' + text if text else ''}"]) from None


def model_config_for(experiment: Experiment) -> dict[str, Any]:
    """The RLModule's model_config of an experiment (also used by benchmarks/)."""
    method, sac, lle = get_method(experiment.method), experiment.sac, experiment.lle
    model_config: dict[str, Any] = {
        "feature_dim": sac.feature_dim,
        "encoder_hidden": list(sac.encoder_hidden),
        "actor_hidden": list(sac.actor_hidden),
        "critic_hidden": list(sac.critic_hidden),
        "initial_alpha": sac.initial_alpha,
    }
    if sac.architecture == "vanilla":  # the schema allows it for plain SAC only
        model_config["architecture"] = "vanilla"
    if method.loss:
        model_config.update(
            auxiliary=method.loss,  # the loss class's import path, imported by the module
            auxiliary_name=experiment.method,
            auxiliary_options=method.options.model_validate(experiment.method_options),
            auxiliary_origin=method_origin(experiment.method),
            auxiliary_hidden=sac.auxiliary.hidden,
            gamma=sac.gamma,
        )
    if method.second_encoder_fusion:
        model_config.update(
            second_encoder_fusion=method.second_encoder_fusion,
            token_size=lle.token_size,
            token_embed_dim=lle.token_embed_dim,
        )
    if method.uses_lle:
        model_config.update(
            lle_encoder_hidden=list(sac.encoder_hidden),
            fusion=method.fusion or "concat",
            joint=method.joint,
            token_size=lle.token_size,
            token_embed_dim=lle.token_embed_dim,
        )
    return model_config


def lle_settings_for(experiment: Experiment) -> dict[str, Any] | None:
    """The learner's LLE settings (None for methods without the LLE branch)."""
    method, lle, protocol = get_method(experiment.method), experiment.lle, experiment.protocol
    if not method.uses_lle:
        return None
    return {
        "window": lle.window, "lr_w": lle.lr_w, "lr_z": lle.lr_z,
        "eps_w": lle.eps_w, "eps_z": lle.eps_z,
        "n_max_w": lle.n_max_w, "n_max_z": lle.n_max_z,
        "lambda_rec": lle.lambda_rec if method.lambda_rec is None else method.lambda_rec,
        "w_solver": lle.w_solver, "closed_form_reg": lle.closed_form_reg,
        "batch_size": protocol.lle_batch_size,
        "update_interval": lle.update_interval or protocol.lle_batch_size,
        "update_interval_unit": lle.update_interval_unit,
    }


def learner_device(setting: str, cuda_device_count: int) -> str:
    """``sac.device`` -> where the learner runs, "cpu" or "cuda", given how many CUDA devices
    torch sees in this process (in a Tune trial: the GPUs the trial reserved).

    Raises ConfigError (one line naming the field) for 'cuda' without a visible device."""
    if setting == "cuda" and cuda_device_count < 1:
        raise ConfigError([
            "sac.device: 'cuda' but torch sees no CUDA device in this process (a CPU build of "
            "torch, no GPU, or a sweep trial without resources_per_trial.gpus); allowed "
            "here: auto, cpu"])
    if setting == "auto":
        return "cuda" if cuda_device_count > 0 else "cpu"
    return setting


def learner_resources(device: str) -> dict[str, Any]:
    """RLlib's ``learners()`` settings placing the one local learner on ``device``: with
    num_learners=0 and num_gpus_per_learner=1 the local learner takes the process's first
    visible GPU (``ray.rllib.utils.framework.get_device``); env runners stay on the CPU."""
    return {"num_learners": 0, "num_gpus_per_learner": 1 if device == "cuda" else 0}


def build_algorithm_config(experiment: Experiment) -> BackboneSACConfig:
    """The full RLlib config of one experiment's training run."""
    register_env(RLLIB_ENV_NAME, rllib_env_creator)
    check_method_code(experiment)
    protocol, sac = experiment.protocol, experiment.sac
    model_config = model_config_for(experiment)
    lle_settings = lle_settings_for(experiment)
    config = (
        BackboneSACConfig()
        .environment(
            env=RLLIB_ENV_NAME,
            env_config={
                "name": experiment.env.name,
                "options": dict(experiment.env.options),
                "horizon": protocol.horizon,
                # The run's seed, from which each env's constructor seed is derived
                # (rllib_env_creator).
                "seed": experiment.seed,
            },
            # The policy acts in [-1, 1]; RLlib's connector rescales to the env's bounds.
            normalize_actions=True,
            clip_actions=False,
        )
        .env_runners(
            num_env_runners=sac.num_env_runners,
            num_envs_per_env_runner=sac.num_envs_per_env_runner,
            num_cpus_per_env_runner=1,
        )
        .learners(**learner_resources(learner_device(sac.device, torch.cuda.device_count())))
        .rl_module(model_config=model_config)
        .training(
            gamma=sac.gamma,
            tau=sac.tau,
            initial_alpha=sac.initial_alpha,
            target_entropy=sac.target_entropy,
            actor_lr=protocol.actor_lr,
            critic_lr=protocol.critic_lr,
            alpha_lr=protocol.alpha_lr,
            train_batch_size_per_learner=protocol.batch_size,
            num_steps_sampled_before_learning_starts=protocol.learning_starts,
            train_every=protocol.train_every,
            gradient_steps=protocol.gradient_steps,
            policy_frequency=protocol.policy_frequency,
            target_network_frequency=protocol.target_network_frequency,
            buffer_capacity=sac.buffer_size,
            autotune_alpha=sac.autotune_alpha,
            lle=lle_settings,
            auxiliary_weight=sac.auxiliary.weight,
            n_step=1,
        )
        .reporting(
            # One `Algorithm.train()` call (a progress line, a metrics row) per this
            # many env steps; a protocol cycle is never split.
            min_sample_timesteps_per_iteration=max(
                experiment.tracking.log_every_env_steps, protocol.train_every
            ),
            min_time_s_per_iteration=0,
            metrics_num_episodes_for_smoothing=experiment.eval.train_return_window,
        )
        .callbacks(
            on_environment_created=_on_environment_created,
            on_episode_end=_on_episode_end,
        )
        # log_sys_usage: Tune's per-process CPU/GPU monitor thread (it asks for GPUtil, which
        # we do not install); the runs log their own throughput.
        .debugging(seed=experiment.seed, log_level="ERROR", log_sys_usage=False)
    )
    config.torch_threads = sac.torch_threads  # read by _on_environment_created
    config.compile_update = sac.compile
    # One training_step() call per iteration's worth of cycles (metrics reduced once).
    config.cycles_per_training_step = max(
        1, experiment.tracking.log_every_env_steps // protocol.train_every)
    return config


def seed_everything(seed: int) -> None:
    """Seed the driver process (RLlib seeds its env runners and learners itself)."""
    np.random.seed(seed)
    torch.manual_seed(seed)
