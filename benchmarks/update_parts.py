"""Where SAC-LLE's update time goes, and what each candidate rewrite of it saves, in one process.

    python benchmarks/update_parts.py --parts [--case pendulum] [--updates 200]
    python benchmarks/update_parts.py --candidates [--case pendulum]

``--parts`` times ``sac_update`` for ``sac`` and ``sac_lle`` (benchmarks/update_cost.py's
CPU-preset networks and random minibatches) and splits each update's process-CPU time over
its parts: the no-grad pass over s' (``next_features``), the forward over s
(``update_features``), the heads, every ``backward()`` and every optimizer step; what is left
is the loss arithmetic and the bookkeeping. The two variants alternate; medians of
``--rounds``.

``--candidates`` times each rewrite the cost analysis considered against what it would
replace, paired and alternating in one run (medians of 12 rounds, process-CPU ms per call):

* the self-attention fusion as ``rllib_models/fusion.py`` evaluates it against the textbook
  layer (one qkv matmul chunked into three, scores divided by sqrt(e)), forward + backward
  and forward without gradients;
* the actor loss's Q with the first layer split into feature and action columns
  (``q_values_of_actions``) against Q on the concatenated input;
* an encoder over s (with gradients) and s' (without) as one batched call against two calls;
* the reward and LLE encoders' first layers on the same input as one concatenated matmul
  against two.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.update_cost import CASES, Runner  # noqa: E402
from rllib_models.fusion import SelfAttentionFusion  # noqa: E402
from rllib_models.sac_losses import actor_loss, squashed_gaussian_sample  # noqa: E402
from rllib_models.sac_module import mlp  # noqa: E402

PARTS = ("next_features", "update_features", "policy", "q_values", "q_values_of_actions",
         "target_q_min_from_features")


def paired(candidates: dict[str, Callable[[], object]], calls: int = 40,
           rounds: int = 12) -> dict[str, float]:
    """Median process-CPU ms per call of each function, alternating their order by round."""
    for fn in candidates.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in candidates}
    names = list(candidates)
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            c0 = time.process_time()
            for _ in range(calls):
                candidates[name]()
            times[name].append(1e3 * (time.process_time() - c0) / calls)
    return {name: statistics.median(t) for name, t in times.items()}


class PartTimer:
    """Process-CPU seconds per labelled part, by wrapping the module's methods, the
    optimizers' steps and ``torch.Tensor.backward`` while active."""

    def __init__(self, runner: Runner):
        self.runner = runner
        self.seconds: dict[str, float] = defaultdict(float)

    def _wrap(self, owner, name: str, label: str) -> None:
        fn = getattr(owner, name)

        def timed(*args, **kwargs):
            c0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[label] += time.process_time() - c0

        object.__setattr__(owner, name, timed)

    def __enter__(self) -> "PartTimer":
        module, optimizers = self.runner.module, self.runner.optimizers
        for name in PARTS:
            self._wrap(module, name, name)
        for name in ("critic", "actor", "alpha", "lle"):
            if getattr(optimizers, name) is not None:
                self._wrap(getattr(optimizers, name), "step", "optimizer steps")
        self._backward = torch.Tensor.backward
        timer = self

        def backward(tensor, *args, **kwargs):
            c0 = time.process_time()
            timer._backward(tensor, *args, **kwargs)
            timer.seconds["backward"] += time.process_time() - c0

        torch.Tensor.backward = backward
        return self

    def __exit__(self, *exc) -> None:
        torch.Tensor.backward = self._backward
        for name in PARTS:
            if name in vars(self.runner.module):
                object.__delattr__(self.runner.module, name)
        for name in ("critic", "actor", "alpha", "lle"):
            optimizer = getattr(self.runner.optimizers, name)
            if optimizer is not None and "step" in vars(optimizer):
                del optimizer.step


def parts(case: str, updates: int, rounds: int) -> None:
    obs_dim, action_dim, batch = CASES[case]
    runners = {v: Runner(v, obs_dim, action_dim, batch, 8) for v in ("sac", "sac_lle")}
    per_round: dict[str, list[dict[str, float]]] = {v: [] for v in runners}
    for r in range(rounds):
        for variant in (("sac", "sac_lle") if r % 2 == 0 else ("sac_lle", "sac")):
            runner = runners[variant]
            for _ in range(4):
                runner.step()
            with PartTimer(runner) as timer:
                c0 = time.process_time()
                for _ in range(updates):
                    runner.step()
                total = time.process_time() - c0
            row = {k: 1e3 * v / updates for k, v in timer.seconds.items()}
            row["rest (losses, bookkeeping)"] = 1e3 * total / updates - sum(row.values())
            row["total"] = 1e3 * total / updates
            per_round[variant].append(row)
    med = {v: {k: statistics.median(row.get(k, 0.0) for row in rows) for k in rows[0]}
           for v, rows in per_round.items()}
    print(f"case={case} (obs {obs_dim}, action {action_dim}, batch {batch}), token size 8, "
          f"{rounds} rounds x {updates} updates; process-CPU ms per update (medians)")
    print(f"{'part':30s} {'sac':>8s} {'sac_lle':>8s} {'difference':>10s}")
    for key in sorted(med["sac_lle"], key=lambda k: (k == "total", -med["sac_lle"][k])):
        a, b = med["sac"].get(key, 0.0), med["sac_lle"][key]
        print(f"{key:30s} {a:8.2f} {b:8.2f} {b - a:10.2f}")
    print(f"ratio sac_lle/sac updates_per_cpu_s: {med['sac']['total'] / med['sac_lle']['total']:.2f}")


def textbook_fusion(fusion: SelfAttentionFusion, f_cat: torch.Tensor) -> torch.Tensor:
    """The layer as written in docs/design.md §4: one qkv matmul chunked, scores / sqrt(e)."""
    b = f_cat.shape[0]
    x = fusion.token_in(f_cat.view(b, fusion.num_tokens, fusion.token_size)) + fusion.position
    q, k, v = fusion.qkv(x).chunk(3, dim=-1)
    w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(fusion.embed_dim), dim=-1)
    return f_cat + fusion.token_out(w @ v).reshape(b, -1)


def candidates(case: str) -> None:
    obs_dim, action_dim, batch = CASES[case]
    d = 128
    print(f"case={case} (obs {obs_dim}, action {action_dim}, batch {batch}); process-CPU ms "
          "per call, medians of 12 alternating rounds")
    torch.manual_seed(0)
    fusion = SelfAttentionFusion(2 * d, token_size=8, embed_dim=16)
    f_cat = torch.randn(batch, 2 * d, requires_grad=True)
    upstream = torch.randn(batch, 2 * d)  # a dense upstream gradient, as a loss gives

    def no_grad(fn: Callable[[], object]) -> Callable[[], object]:
        def run():
            with torch.no_grad():
                return fn()
        return run

    report("fusion forward + backward", paired({
        "textbook": lambda: (textbook_fusion(fusion, f_cat) * upstream).sum().backward(),
        "fusion.py": lambda: (fusion(f_cat) * upstream).sum().backward()}))
    report("fusion forward, no grad", paired({
        "textbook": no_grad(lambda: textbook_fusion(fusion, f_cat)),
        "fusion.py": no_grad(lambda: fusion(f_cat))}))

    for variant, width in (("sac", d), ("sac_lle", 2 * d)):
        module = Runner(variant, obs_dim, action_dim, batch, 8).module
        features = torch.randn(batch, width)
        for p in module.q_head_parameters():
            p.requires_grad_(False)

        def actor_step(q_fn):
            def run():
                mean, log_std = module.policy(features)
                actions, logp = squashed_gaussian_sample(mean, log_std)
                q1, q2 = q_fn(features, actions)
                module.actor.zero_grad(set_to_none=True)
                actor_loss(logp, torch.min(q1, q2), torch.tensor(0.2)).backward()
            return run

        report(f"{variant} actor step (F = {width})", paired({
            "concatenated": actor_step(module.q_values),
            "split": actor_step(module.q_values_of_actions)}))

    encoder, other = mlp(obs_dim, [256], d), mlp(obs_dim, [256], d)
    s, s_next = torch.randn(batch, obs_dim), torch.randn(batch, obs_dim)
    grad_z = torch.randn(batch, d)

    def two_calls():
        z = encoder(s)
        with torch.no_grad():
            encoder(s_next)
        (z * grad_z).sum().backward()

    def one_call():
        z = encoder(torch.cat([s, s_next]))
        (z[:batch] * grad_z).sum().backward()

    report("encoder on s (grad) and s' (no grad)",
           paired({"two calls": two_calls, "one batched call": one_call}))
    first, second = encoder[0], other[0]
    report("two encoders' first layers, no grad", paired({
        "two matmuls": no_grad(lambda: (first(s), second(s))),
        "one concatenated": no_grad(lambda: torch.nn.functional.linear(
            s, torch.cat([first.weight, second.weight]),
            torch.cat([first.bias, second.bias])).split(256, -1))}, calls=200))


def report(label: str, times: dict[str, float]) -> None:
    (a, ta), (b, tb) = times.items()
    print(f"{label:40s} {a} {ta:7.3f} ms, {b} {tb:7.3f} ms: ratio {tb / ta:.3f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=sorted(CASES), default="pendulum")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--parts", action="store_true", help="split the update's time by part")
    mode.add_argument("--candidates", action="store_true", help="time the candidate rewrites")
    parser.add_argument("--updates", type=int, default=100, help="updates per variant per round")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.parts:
        parts(args.case, args.updates, args.rounds)
    else:
        candidates(args.case)


if __name__ == "__main__":
    main()
