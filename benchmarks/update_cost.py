"""Cost of one update step, SAC against SAC-LLE, in one process: the update's speed levers
one by one.

    python benchmarks/update_cost.py [--case halfcheetah] [--rounds 7] [--updates 40]
                                     [--variants sac sac_lle_separate sac_lle ...]
    python benchmarks/update_cost.py --case halfcheetah --profile [--variants sac sac_lle]

Variants (all on the same random minibatches; the networks are the CPU preset's: d = 128,
encoders D -> 256 -> d, heads 256 x 256, self-attention fusion over tokens of 8 features):

* ``sac``: ``sac_update`` on the backbone.
* ``sac_lle_separate``: SAC-LLE's update before the levers (:func:`separate_steps_update`):
  the critic step runs the LLE encoder on s' twice (policy and target features) and on s
  once, then a separate L_rec step runs it on s again, with its own backward.
* ``sac_lle``: ``sac_update`` with the LLE optimizer: one LLE-encoder forward per input,
  critic loss and L_rec in one backward.
* ``sac_compiled`` / ``sac_lle_compiled``: ``torch.compile`` of the loss functions
  (``sac.compile``); the first update's compile time is reported separately.

The variants alternate round by round (each round: ``--updates`` updates of every variant,
the order rotating); the medians of wall and process-CPU ms per update (the CPU time is the
steadier measure on a loaded machine) and their ratios to ``sac`` are printed:

    ratio sac_lle/sac updates_per_s: 0.80 (wall), 0.81 (CPU time)

``--profile`` instead counts the floating-point operations of one update per variant
(``torch.utils.flop_counter``: matmuls, forward and backward, independent of the machine's
load) and prints each variant's top operators by CPU time (``torch.profiler``), the bound
docs/throughput.md gives for the sac_lle/sac ratio:

    flop ratio sac/sac_lle per update: 0.64
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rllib_models.lle_update import lle_reconstruction_step  # noqa: E402
from rllib_models.sac_lle_module import SACLLERLModule  # noqa: E402
from rllib_models.sac_losses import (  # noqa: E402
    actor_loss,
    alpha_loss,
    critic_loss,
    polyak_update,
    soft_td_target,
    squashed_gaussian_sample,
)
from rllib_models.sac_module import SACBackboneRLModule  # noqa: E402
from rllib_models.sac_update import (  # noqa: E402
    EAGER,
    SACCounters,
    SACHyperparameters,
    SACOptimizers,
    compiled_objectives,
    make_adam,
    sac_update,
    target_network_parameters,
)

#: obs dim, action dim, batch of the throughput cases (docs/throughput.md).
CASES = {"pendulum": (3, 1, 256), "halfcheetah": (17, 6, 256), "lift": (60, 7, 128)}
VARIANTS = ("sac", "sac_lle_separate", "sac_lle", "sac_compiled", "sac_lle_compiled")


def separate_steps_update(module, optimizers: SACOptimizers, lle_optimizer, hp, counters,
                          obs, actions, rewards, next_obs, terminateds) -> dict:
    """SAC-LLE's update before the levers, written out plainly: ``sac_update`` as it was (the
    TD target through ``features`` and ``target_q_min``, which each run the LLE encoder on
    s'), then Algorithm 1's L_rec step on its own (another LLE-encoder forward on s, another
    backward). The reference of ``tests/test_update_levers.py``."""
    stats: dict[str, torch.Tensor] = {}
    alpha = module.log_alpha.detach().exp()
    with torch.no_grad():
        next_mean, next_log_std = module.policy(module.features(next_obs))
        next_actions, next_logp = squashed_gaussian_sample(next_mean, next_log_std)
        target = soft_td_target(rewards, terminateds, module.target_q_min(next_obs, next_actions),
                                next_logp, alpha, hp.gamma)
    features = module.features(obs)
    q1, q2 = module.q_values(features, actions)
    loss_q = critic_loss(q1, q2, target)
    if not torch.isfinite(loss_q):
        counters.skipped_updates += 1
        return {}
    optimizers.critic.zero_grad(set_to_none=True)
    loss_q.backward()
    optimizers.critic.step()
    counters.critic_updates += 1
    n = counters.critic_updates
    stats["critic_loss"] = loss_q.detach()
    if n % hp.policy_frequency == 0:
        features = features.detach()
        for _ in range(hp.policy_frequency):
            mean, log_std = module.policy(features)
            pi_actions, logp = squashed_gaussian_sample(mean, log_std)
            for p in module.q_head_parameters():
                p.requires_grad_(False)
            q1_pi, q2_pi = module.q_values(features, pi_actions)
            for p in module.q_head_parameters():
                p.requires_grad_(True)
            loss_pi = actor_loss(logp, torch.min(q1_pi, q2_pi), alpha)
            optimizers.actor.zero_grad(set_to_none=True)
            loss_pi.backward()
            optimizers.actor.step()
            if hp.autotune_alpha:
                loss_alpha = alpha_loss(module.log_alpha, logp, hp.target_entropy)
                optimizers.alpha.zero_grad(set_to_none=True)
                loss_alpha.backward()
                optimizers.alpha.step()
                alpha = module.log_alpha.detach().exp()
    if n % hp.target_network_frequency == 0:
        polyak_update(*target_network_parameters(module), hp.tau)
        counters.target_updates += 1
    rec = lle_reconstruction_step(module, lle_optimizer, obs, hp.lambda_rec)
    if rec is not None:
        stats["lle_rec_loss"] = rec
    return stats


def build(variant: str, obs_dim: int, action_dim: int, token_size: int = 8, seed: int = 0):
    """(module, optimizers, lle optimizer or None) of a variant, CPU-preset networks."""
    torch.manual_seed(seed)
    space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
    if variant.startswith("sac_lle"):
        module = SACLLERLModule(observation_space=space, action_space=action_space,
                                inference_only=False, model_config={
                                    "fusion": "self_attention", "token_size": token_size})
    else:
        module = SACBackboneRLModule(observation_space=space, action_space=action_space,
                                     inference_only=False, model_config={})
    module.make_target_networks()
    optimizers = SACOptimizers(critic=make_adam(module.critic_parameters(), 1e-3),
                               actor=make_adam(module.actor_parameters(), 3e-4),
                               alpha=make_adam([module.log_alpha], 1e-3))
    lle = make_adam(module.lle_parameters(), 1e-3) if variant.startswith("sac_lle") else None
    if lle is not None and variant != "sac_lle_separate":
        optimizers.lle = lle
    return module, optimizers, lle


class Runner:
    def __init__(self, variant: str, obs_dim: int, action_dim: int, batch: int,
                 token_size: int):
        self.variant = variant
        self.module, self.optimizers, self.lle = build(variant, obs_dim, action_dim, token_size)
        self.hp = SACHyperparameters(gamma=0.99, tau=0.005, policy_frequency=2,
                                     target_network_frequency=1,
                                     target_entropy=-float(action_dim), autotune_alpha=True,
                                     lambda_rec=1.0)
        self.counters = SACCounters()
        self.objectives = compiled_objectives() if variant.endswith("compiled") else EAGER
        g = torch.Generator().manual_seed(1)
        self.batches = [(torch.randn(batch, obs_dim, generator=g),
                         torch.rand(batch, action_dim, generator=g) * 2 - 1,
                         torch.randn(batch, generator=g), torch.randn(batch, obs_dim, generator=g),
                         torch.rand(batch, generator=g) < 0.01) for _ in range(8)]
        self.i = 0

    def step(self) -> None:
        obs, actions, rewards, next_obs, terminateds = self.batches[self.i % len(self.batches)]
        self.i += 1
        if self.variant == "sac_lle_separate":
            separate_steps_update(self.module, self.optimizers, self.lle, self.hp, self.counters,
                                  obs, actions, rewards, next_obs, terminateds)
        else:
            sac_update(self.module, self.optimizers, self.hp, self.counters, obs, actions,
                       rewards, next_obs, terminateds, objectives=self.objectives)

    def time(self, n: int) -> tuple[float, float]:
        """(wall ms, CPU ms of this process) per update over ``n`` updates."""
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n):
            self.step()
        return (1e3 * (time.perf_counter() - t0) / n, 1e3 * (time.process_time() - c0) / n)


def profile(runners: dict[str, "Runner"], updates: int) -> None:
    """FLOPs per update and the top operators by self CPU time, per variant."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile
    from torch.utils.flop_counter import FlopCounterMode

    flops = {}
    for variant, runner in runners.items():
        counter = FlopCounterMode(display=False)
        with counter:
            for _ in range(updates):
                runner.step()
        flops[variant] = counter.get_total_flops() / updates
        by_op = sorted(((str(op), n / updates) for op, n in
                        counter.get_flop_counts()["Global"].items()), key=lambda x: -x[1])
        print(f"{variant}: {flops[variant] / 1e6:.1f} MFLOP per update (matmuls: "
              + ", ".join(f"{op} {n / 1e6:.1f}" for op, n in by_op) + ")")
    for variant, runner in runners.items():
        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(updates):
                runner.step()
        print(f"===== {variant}: top operators over {updates} updates")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
    for variant in runners:
        if variant != "sac":
            print(f"flop ratio sac/{variant} per update: {flops['sac'] / flops[variant]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=sorted(CASES), default="halfcheetah")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS,
                        default=["sac", "sac_lle_separate", "sac_lle"])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--updates", type=int, default=40, help="updates per variant per round")
    parser.add_argument("--token-size", type=int, default=8)
    parser.add_argument("--profile", action="store_true",
                        help="count FLOPs and profile operators instead of timing")
    args = parser.parse_args()
    torch.set_num_threads(1)
    obs_dim, action_dim, batch = CASES[args.case]
    if "sac" not in args.variants:
        args.variants.insert(0, "sac")
    print(f"case={args.case} (obs {obs_dim}, action {action_dim}, batch {batch}), token size "
          f"{args.token_size}, {args.rounds} rounds x {args.updates} updates", flush=True)
    runners = {v: Runner(v, obs_dim, action_dim, batch, args.token_size) for v in args.variants}
    for variant, runner in runners.items():  # warm-up; the compiled ones compile here
        t0 = time.perf_counter()
        for _ in range(4):
            runner.step()
        print(f"  {variant:18s} first 4 updates {time.perf_counter() - t0:7.2f} s"
              + (" (includes torch.compile)" if variant.endswith("compiled") else ""), flush=True)
    if args.profile:
        profile(runners, args.updates)
        return
    wall: dict[str, list[float]] = {v: [] for v in args.variants}
    cpu: dict[str, list[float]] = {v: [] for v in args.variants}
    for r in range(args.rounds):
        order = args.variants[r % len(args.variants):] + args.variants[:r % len(args.variants)]
        for variant in order:
            w, c = runners[variant].time(args.updates)
            wall[variant].append(w)
            cpu[variant].append(c)
        print(f"  round {r} (wall / CPU ms): " + "  ".join(
            f"{v} {wall[v][-1]:.1f}/{cpu[v][-1]:.1f}" for v in args.variants), flush=True)
    med_wall = {v: statistics.median(x) for v, x in wall.items()}
    med_cpu = {v: statistics.median(x) for v, x in cpu.items()}
    for v in args.variants:
        print(f"median {v:18s} {med_wall[v]:8.2f} ms/update wall, {med_cpu[v]:8.2f} ms CPU")
    # On a shared machine the process's CPU time is the steadier measure of the cost; the wall
    # ratio is what an idle machine would show when the two agree.
    for v in args.variants:
        if v != "sac":
            print(f"ratio {v}/sac updates_per_s: {med_wall['sac'] / med_wall[v]:.2f} (wall), "
                  f"{med_cpu['sac'] / med_cpu[v]:.2f} (CPU time)")


if __name__ == "__main__":
    main()
