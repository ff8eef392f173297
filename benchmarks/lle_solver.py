"""The W solvers (eq. 1) and the LLE settings' effect, measured on real replay data.

    python benchmarks/lle_solver.py [--cases lift blockcatch halfcheetah] [--z N]

For each case: a random-action warm-up buffer of the protocol's length (Lift: robosuite
preset, 3,300 steps, horizon 500; BlockCatchUnderarm-v0 and HalfCheetah-v5: default preset,
5,000 steps), then one LLE batch of the protocol's ``lle_batch_size`` states with their
temporal neighbours (window 5), as the algorithm samples it. On that batch:

* every W solver variant: the paper's literal projected GD on the raw Gram (with and without
  the stability cap), the neighbourhood-normalised GD (``rllib_models/lle.py``, the default
  GD) at several lr_W, and the closed form: L_W relative to the closed form (``w_gap``), the
  share of capped rows, the rows GD made worse than its uniform start, iterations, seconds;
* whether each setting of ``tune_configs/sensitivity_lift.yaml`` changes the computation:
  lr_W and eps_W (W and the iterations against the default), and with ``--z N`` eps_z (where
  each value would stop the z loop over N LLE updates of Algorithm 1, paper-sized encoder).

Prints one table per case; docs/sac_lle.md records a run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lle_service.envs import make_env  # noqa: E402
from rllib_models.lle import (  # noqa: E402
    lle_weight_loss,
    solve_weights_closed_form,
    solve_weights_gradient_descent,
)
from rllib_models.replay_buffer import TransitionRingBuffer  # noqa: E402

#: env, warm-up steps, LLE batch, horizon: the protocol presets' values (docs/design.md §5).
CASES = {
    "lift": ("Lift", 3300, 1024, 500),
    "blockcatch": ("BlockCatchUnderarm-v0", 5000, 2048, None),
    "halfcheetah": ("HalfCheetah-v5", 5000, 2048, None),
}
WINDOW = 5


def warm_up_buffer(case: str, seed: int = 0) -> TransitionRingBuffer:
    """A random-action warm-up buffer of the case's protocol length."""
    name, steps, batch, horizon = CASES[case]
    env = make_env(name, {}, horizon=horizon, seed=seed)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    buf = TransitionRingBuffer(steps, dim, act_dim, seed=seed)
    episode = t = 0
    for _ in range(steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buf.add(np.asarray(obs, np.float32).reshape(1, -1),
                np.asarray(action, np.float32).reshape(1, -1), np.array([reward], np.float32),
                np.asarray(next_obs, np.float32).reshape(1, -1), np.array([terminated]),
                np.array([truncated]), np.array([episode]), np.array([t]))
        t += 1
        if terminated or truncated:
            obs, _ = env.reset()
            episode, t = episode + 1, 0
        else:
            obs = next_obs
    env.close()
    return buf


def lle_batch(buf: TransitionRingBuffer, batch: int):
    """x [B, D], neighbours [B, 4, D], mask [B, 4]: one LLE batch as the algorithm samples it."""
    sampled = buf.sample(batch)
    neighbours, mask = buf.neighbours(sampled.indices, WINDOW)
    return torch.from_numpy(sampled.obs), torch.from_numpy(neighbours), torch.from_numpy(mask)


def row_losses(x, nb, m, w) -> torch.Tensor:
    """Per-state L_W in float64 [B] (eq. 1's terms)."""
    mf = m.double()
    residual = x.double() - torch.einsum("bk,bkd->bd", w.double() * mf, nb.double() * mf[..., None])
    return residual.pow(2).sum(-1)


def solver_table(x, nb, m) -> None:
    w_cf = solve_weights_closed_form(x, nb, m)
    loss_cf = float(lle_weight_loss(x.double(), nb.double(), w_cf.double(), m))
    uniform = m.double() / m.double().sum(-1, keepdim=True).clamp_min(1)
    rows0 = row_losses(x, nb, m, uniform)
    has = m.any(-1)
    print(f"  states {len(x)}, obs dim {x.shape[1]}, rows with neighbours {int(has.sum())}; "
          f"closed-form L_W {loss_cf:.4g}, uniform-W L_W {float(rows0.sum()):.4g} "
          f"(w_gap {float(rows0.sum()) / loss_cf - 1:.3g})")
    print(f"  {'solver':44s} {'w_gap':>10s} {'capped':>7s} {'worse':>6s} {'iters':>5s} "
          f"{'ms':>7s}")
    variants = [
        ("GD raw Gram, no cap, lr 1e-2 (paper literal)", dict(lr=1e-2, normalize=False, safeguard=False)),
        ("GD raw Gram, no cap, lr 1e-1", dict(lr=1e-1, normalize=False, safeguard=False)),
        ("GD raw Gram, capped, lr 1e-2", dict(lr=1e-2, normalize=False)),
        ("GD raw Gram, capped, lr 1e-1", dict(lr=1e-1, normalize=False)),
        ("GD normalised, lr 1e-3", dict(lr=1e-3)),
        ("GD normalised, lr 1e-2 (default GD)", dict(lr=1e-2)),
        ("GD normalised, lr 1e-1", dict(lr=1e-1)),
        ("GD normalised, lr 1.0", dict(lr=1.0)),
    ]
    results = {}
    for label, kwargs in variants:
        t0 = time.perf_counter()
        w, info = solve_weights_gradient_descent(x, nb, m, eps=1e-15, max_steps=100, **kwargs)
        ms = 1e3 * (time.perf_counter() - t0)
        # Rows that ended worse than the uniform start before the safety net reset them show
        # as exactly uniform rows that the closed form would move (a diverged row).
        rows = row_losses(x, nb, m, w)
        loss = float(rows.sum())
        rose = info.stop_reason == "nonfinite" or info.loss > info.initial_loss
        worse = float(((rows >= rows0 * (1 - 1e-12)) & has).sum()) / max(int(has.sum()), 1)
        results[label] = (w, info)
        print(f"  {label:44s} {loss / loss_cf - 1:10.4g} {100 * info.capped_fraction:6.1f}% "
              f"{100 * worse:5.1f}% {info.iterations:5d} {ms:7.1f}"
              + (f"  (diverged: L_W rose, stopped on {info.stop_reason})" if rose else ""))
    t0 = time.perf_counter()
    solve_weights_closed_form(x, nb, m)
    print(f"  {'closed form (reg 1e-3)':44s} {0.0:10.4g} {'':>7s} {'':>6s} {0:5d} "
          f"{1e3 * (time.perf_counter() - t0):7.1f}")

    print("  does the setting change the computation? (against the default GD, lr 1e-2, eps 1e-15)")
    w_ref, info_ref = results["GD normalised, lr 1e-2 (default GD)"]
    for lr in (1e-3, 1e-1):
        w, _ = solve_weights_gradient_descent(x, nb, m, lr=lr)
        print(f"    lle.lr_w {lr:g}: max |W - W_default| {float((w - w_ref).abs().max()):.3g}")
    for eps in (1e-17, 1e-13, 1e-11):
        w, info = solve_weights_gradient_descent(x, nb, m, lr=1e-2, eps=eps)
        print(f"    lle.eps_w {eps:g}: iterations {info.iterations} (default "
              f"{info_ref.iterations}), max |W - W_default| {float((w - w_ref).abs().max()):.3g}")
    # The stopping test compares decreases of L_W (a float64 sum) with eps: an eps below the
    # spacing of floats at L_W's magnitude can only see "no decrease".
    print(f"    L_W at the end {info_ref.loss:.4g}: float64 spacing there "
          f"{np.spacing(np.float64(info_ref.loss)):.2g}")


def stop_iteration(losses: np.ndarray, eps: float, patience: int = 5) -> int:
    """Where ``minimize_with_early_stopping`` would stop on this loss trajectory (the losses
    evaluated before each step): stopping never changes the steps before it, so one run to
    N_max answers the question for every eps."""
    count = 0
    for i, decrease in enumerate(losses[:-1] - losses[1:]):
        count = count + 1 if decrease < eps else 0
        if count >= patience:
            return i + 2
    return len(losses)


def z_table(x_batches: list, buf: TransitionRingBuffer, lle_updates: int) -> None:
    """eps_z: Algorithm 1 on the buffer for ``lle_updates`` LLE updates (z loop of 100 steps
    on a fresh batch, then 1,024 L_rec steps of batch 128 as the SAC updates take them), with
    the paper-sized LLE encoder (D -> 256 -> 128, decoder A); per update the z loop's loss
    trajectory and where each eps_z would have stopped it."""
    import gymnasium as gym

    from rllib_models.lle_update import lle_embedding_update, lle_reconstruction_step
    from rllib_models.sac_lle_module import SACLLERLModule
    from rllib_models.sac_update import make_adam

    dim = x_batches[0][0].shape[1]
    space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
    torch.manual_seed(0)
    module = SACLLERLModule(observation_space=space,
                            action_space=gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
                            inference_only=False, model_config={"fusion": "concat"})
    optimizer = make_adam(module.lle_parameters(), 1e-3)
    eps_values = (1e-12, 1e-10, 1e-8, 1e-6)
    print(f"  eps_z: {lle_updates} LLE updates (lr_z 1e-3, N_max^z 100, W closed form), "
          f"1,024 L_rec steps between them; the iteration each eps_z stops at:")
    for k in range(lle_updates):
        x, nb, m = x_batches[k] if k < len(x_batches) else x_batches[-1]
        w = solve_weights_closed_form(x, nb, m)
        losses = []
        for _ in range(100):  # one step per call: the loss it evaluated, then its step
            out = lle_embedding_update(module, optimizer, x, nb, m, w, lambda_rec=1.0,
                                       eps=-np.inf, max_steps=1)
            losses.append(np.float32(out["loss_z"]) + np.float32(out["loss_rec"]))
        losses = np.array(losses, np.float32)
        decreases = losses[:-1] - losses[1:]
        stops = ", ".join(f"{eps:g}: {stop_iteration(losses, eps)}" for eps in eps_values)
        print(f"    update {k}: L_z + L_rec {losses[0]:.4g} -> {losses[-1]:.4g} (float32 "
              f"spacing {float(np.spacing(losses[-1])):.2g}), smallest decrease "
              f"{decreases.min():.2g}, rises {int((decreases < 0).sum())}; stops at {stops}",
              flush=True)
        for _ in range(1024):
            lle_reconstruction_step(module, optimizer, torch.from_numpy(buf.sample(128).obs), 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--z", type=int, default=0, metavar="N",
                        help="also measure eps_z's effect over N LLE updates")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for case in args.cases:
        t0 = time.perf_counter()
        buf = warm_up_buffer(case)
        x, nb, m = lle_batch(buf, CASES[case][2])
        print(f"{case} ({CASES[case][0]}; warm-up {CASES[case][1]} random steps, "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)
        solver_table(x, nb, m)
        if args.z:
            batches = [(x, nb, m)] + [lle_batch(buf, CASES[case][2]) for _ in range(args.z - 1)]
            z_table(batches, buf, args.z)
        sys.stdout.flush()


if __name__ == "__main__":
    main()
