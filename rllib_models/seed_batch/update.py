"""SAC's and SAC-LLE's updates for N seeds at once: the pure objectives of
``rllib_models.sac_update`` and ``rllib_models.lle_update`` under ``torch.func.vmap``, one
backward over the seeds' summed losses (seeds share no parameter, so each seed's gradient is
its own loss's), and per-seed bookkeeping where ``sac_update`` has Python control flow.

Everything ``sac_update`` decides per update is decided per seed here, with masks [N]: a
seed whose critic loss is not finite skips its whole update (nothing written to its weights,
moments or counters, exactly as ``sac_update`` returns early); the actor, alpha and target
periods count each seed's own critic updates; an L_rec term that is not finite skips only
that seed's LLE step. Seeds outside ``active`` are left alone entirely.

Noise: the policy samples of seed i draw from seed i's own ``torch.Generator``, in the
order ``sac_update(..., generator=...)`` draws them, so a seed's update does not depend on
which seeds share its batch (``tests/test_seed_batch.py``). A method's auxiliary loss that
draws its own random numbers (``sac_dbc``) draws them through vmap's ``randomness=
"different"``: independent across seeds, but from the global generator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from rllib_models.aux_losses import AuxiliaryLoss, AuxiliaryLossError
from rllib_models.lle import (
    EarlyStopping,
    lle_embedding_loss,
    reconstruction_loss,
    valid_neighbour_mask,
)
from rllib_models.sac_losses import alpha_loss
from rllib_models.sac_update import (
    SACCounters,
    SACHyperparameters,
    actor_objective,
    critic_objective,
)
from rllib_models.seed_batch.adam import StackedAdam
from rllib_models.seed_batch.stacked import StackedModules


class SeedBatchError(RuntimeError):
    """A method's code cannot run for a batch of seeds (one line naming it and why)."""


@dataclass
class StackedOptimizers:
    """The learner's optimizers (``rllib_models.sac_update.SACOptimizers``), stacked."""

    critic: StackedAdam
    actor: StackedAdam
    alpha: StackedAdam
    #: SAC-LLE's LLE encoder + decoder: stepped on L_rec with the critic step (``joint``
    #: False) or on its own step after the SAC update (``joint`` True); None for others.
    lle: StackedAdam | None = None
    joint: bool = False
    auxiliary: StackedAdam | None = None


#: Per-seed statistics of one batched update: name -> [N] values, and which seeds have one.
SeedStats = tuple[dict[str, torch.Tensor], dict[str, list[bool]]]


def _seed_noise(generators: Sequence[torch.Generator], mask: Sequence[bool],
                shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
    """[N, *shape] standard-normal draws, seed i's from ``generators[i]``; zeros (and no
    draw: its generator does not advance) where ``mask`` is false."""
    rows = [torch.randn(shape, generator=g, device=device) if m else
            torch.zeros(shape, device=device) for g, m in zip(generators, mask)]
    return torch.stack(rows)


def _masked_sum(values: torch.Tensor, mask: Sequence[bool]) -> torch.Tensor:
    """sum_i values[i] over the seeds in ``mask`` (the others' values, NaN perhaps, are
    left out; their gradients are then zero or NaN, which their masked steps never read)."""
    if all(mask):
        return values.sum()
    keep = torch.tensor(list(mask), device=values.device)
    return torch.where(keep, values, torch.zeros_like(values)).sum()


def _describe_vmap_failure(module: torch.nn.Module, err: Exception) -> SeedBatchError:
    auxiliary = getattr(module, "auxiliary", None)
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    who = auxiliary.describe() if auxiliary is not None else "this method"
    return SeedBatchError(
        f"{who}: its loss cannot be computed for a batch of seeds with torch.func.vmap "
        f"({type(err).__name__}: {text}); run it with seeds_per_trial: 1")


def _masked_polyak(online: list[torch.Tensor], target: list[torch.Tensor], tau: float,
                   mask: list[bool]) -> None:
    """target <- tau * online + (1 - tau) * target for the seeds in ``mask``."""
    with torch.no_grad():
        if all(mask):
            torch._foreach_lerp_(target, online, tau)
            return
        for i, m in enumerate(mask):
            if m:
                torch._foreach_lerp_([t[i] for t in target], [o[i] for o in online], tau)


def stacked_sac_update(
    stack: StackedModules,
    optimizers: StackedOptimizers,
    hp: SACHyperparameters,
    counters: Sequence[SACCounters],
    batch: dict[str, torch.Tensor],
    generators: Sequence[torch.Generator],
    active: Sequence[bool],
    target_pairs: tuple[list[torch.Tensor], list[torch.Tensor]],
    q_head_names: Sequence[str],
    actor_step_params: Sequence[str] | None = None,
) -> SeedStats:
    """One SAC update of every active seed on its own minibatch: ``batch`` holds obs /
    next_obs [N, B, D], actions [N, B, A], rewards / terminateds [N, B]. ``target_pairs`` are
    the stacked (online, target) tensors of the Polyak step, ``q_head_names`` the parameters
    the actor step must not move, ``actor_step_params`` the only parameters the actor step
    reads (None: all; ``StackedModules.vmap``'s ``only``). Returns each seed's statistics,
    where ``sac_update`` would return them (nothing for a seed whose update was skipped)."""
    module = stack.modules[0]
    n = stack.size
    obs, actions = batch["obs"], batch["actions"]
    noise_shape = tuple(actions.shape[1:])
    log_alpha = stack.params["log_alpha"]
    alpha = log_alpha.detach().exp()  # [N]
    joint = optimizers.joint
    lambda_rec = hp.lambda_rec if (optimizers.lle is not None and not joint) else 0.0
    has_rec = lambda_rec > 0  # only SAC-LLE's (non-joint) module has an lle optimizer here

    def critic(m, o, a, r, no, t, al, nz):
        loss, rec, features, stats = critic_objective(
            m, o, a, r, no, t, al, hp.gamma, hp.auxiliary_weight, lambda_rec, nz)
        return loss, (rec if rec is not None else loss.new_zeros(())), features, stats

    next_noise = _seed_noise(generators, active, noise_shape, obs.device)
    try:
        loss, rec, features, stats = stack.vmap(
            critic, obs, actions, batch["rewards"], batch["next_obs"], batch["terminateds"],
            alpha, next_noise)
    except AuxiliaryLossError:
        raise
    except (RuntimeError, ValueError, TypeError, NotImplementedError) as err:
        if getattr(module, "auxiliary", None) is None:
            raise
        raise _describe_vmap_failure(module, err) from err
    checks = torch.stack([torch.isfinite(loss), torch.isfinite(rec)]).tolist()
    finite = [bool(a) and ok for a, ok in zip(active, checks[0])]
    rec_ok = [f and ok and has_rec for f, ok in zip(finite, checks[1])]
    auxiliary = getattr(module, "auxiliary", None)
    for i in range(n):
        if active[i] and not finite[i]:
            if auxiliary is not None and auxiliary.origin is not None:
                value = float(stats[auxiliary.metric][i])
                if not torch.isfinite(torch.tensor(value)):
                    raise AuxiliaryLossError(f"{auxiliary.describe()}: its loss is {value}, "
                                             f"expected a finite scalar (seed index {i})")
            counters[i].skipped_updates += 1
    out: dict[str, torch.Tensor] = {k: v.detach() for k, v in stats.items()}
    present: dict[str, list[bool]] = {k: list(finite) for k in stats}
    if not any(finite):
        return out, present
    total = _masked_sum(loss, finite)
    if has_rec:
        total = total + _masked_sum(rec, rec_ok)
    for opt in (optimizers.critic, optimizers.auxiliary, optimizers.lle):
        if opt is not None:
            opt.zero_grad()
    total.backward()
    optimizers.critic.step(finite)
    if optimizers.auxiliary is not None:
        optimizers.auxiliary.step(finite)
    if has_rec:
        optimizers.lle.step(rec_ok)
        out["lle_rec_loss"], present["lle_rec_loss"] = rec.detach(), rec_ok
    if auxiliary is not None and type(auxiliary).after_update is not AuxiliaryLoss.after_update:
        for i in range(n):  # an EMA target (SPR): per seed, on the seed's own module
            if finite[i]:
                stack.modules[i].auxiliary.after_update(stack.modules[i])
    for i in range(n):
        if finite[i]:
            counters[i].critic_updates += 1

    due = [finite[i] and counters[i].critic_updates % hp.policy_frequency == 0
           for i in range(n)]
    if any(due):
        # The critic step's features, detached; the Q heads detached so the actor's gradient
        # reaches the actor only (sac_update freezes them instead: the same gradients).
        features = features.detach()
        frozen = {name: stack.params[name].detach() for name in q_head_names}
        for _ in range(hp.policy_frequency):
            noise = _seed_noise(generators, due, noise_shape, obs.device)
            loss_pi, logp = stack.vmap(actor_objective, features, alpha, noise, params=frozen,
                                       only=actor_step_params)
            optimizers.actor.zero_grad()
            _masked_sum(loss_pi, due).backward()
            optimizers.actor.step(due)
            if hp.autotune_alpha:
                loss_alpha = torch.func.vmap(
                    lambda la, lp: alpha_loss(la, lp, hp.target_entropy))(log_alpha, logp)
                optimizers.alpha.zero_grad()
                _masked_sum(loss_alpha, due).backward()
                optimizers.alpha.step(due)
                alpha = log_alpha.detach().exp()
                out["alpha_loss"], present["alpha_loss"] = loss_alpha.detach(), due
        out["actor_loss"], present["actor_loss"] = loss_pi.detach(), due
        out["entropy"], present["entropy"] = -logp.detach().mean(dim=-1), due
    out["alpha"], present["alpha"] = alpha, list(finite)

    targets_due = [finite[i] and counters[i].critic_updates % hp.target_network_frequency == 0
                   for i in range(n)]
    if any(targets_due):
        _masked_polyak(*target_pairs, hp.tau, targets_due)
        for i in range(n):
            if targets_due[i]:
                counters[i].target_updates += 1
    if joint:  # after the whole SAC update, as the learner's _after_sac_step
        _joint_reconstruction_step(stack, optimizers.lle, obs, hp.lambda_rec, finite, out,
                                   present)
    return out, present


def _joint_reconstruction_step(stack: StackedModules, optimizer: StackedAdam,
                               obs: torch.Tensor, lambda_rec: float, mask: list[bool],
                               out: dict[str, torch.Tensor],
                               present: dict[str, list[bool]]) -> None:
    """SAC-LLE (Joint): the L_rec step after the SAC update, on the encoder the critic step
    just moved (``rllib_models.lle_update.lle_reconstruction_step``, per seed)."""
    if lambda_rec == 0:
        return

    def rec(m, o):
        return lambda_rec * reconstruction_loss(o, m.decoder(m.lle_embedding(o)))

    loss = stack.vmap(rec, obs)
    ok = [m and f for m, f in zip(mask, torch.isfinite(loss).tolist())]
    if not any(ok):
        return
    optimizer.zero_grad()
    _masked_sum(loss, ok).backward()
    optimizer.step(ok)
    out["lle_rec_loss"], present["lle_rec_loss"] = loss.detach(), ok


def stacked_lle_embedding_update(
    stack: StackedModules,
    optimizer: StackedAdam,
    x: torch.Tensor,
    neighbours: torch.Tensor,
    mask: torch.Tensor,
    weights: torch.Tensor,
    *,
    lambda_rec: float,
    eps: float,
    max_steps: int,
    active: Sequence[bool],
) -> list[dict[str, float] | None]:
    """Algorithm 2's z loop (``rllib_models.lle_update.lle_embedding_update``) for every
    active seed: x [N, B, D], neighbours [N, B, K, D], mask [N, B, K], weights [N, B, K].
    Each seed stops by its own rule (``EarlyStopping``); a stopped seed is no longer stepped.
    Returns per seed the last losses and its iterations (None where inactive)."""
    mask = torch.func.vmap(valid_neighbour_mask)(x, neighbours, mask)

    def losses(m, xx, nb, mk, w):
        b, k, dim = nb.shape
        z_all = m.lle_embedding(torch.cat([xx, nb.reshape(b * k, dim)]))
        z, z_n = z_all[:b], z_all[b:].reshape(b, k, -1)
        return lle_embedding_loss(z, z_n, w, mk), reconstruction_loss(xx, m.decoder(z))

    rules = [EarlyStopping(eps=eps) if a else None for a in active]
    last: list[tuple[float, float] | None] = [None] * stack.size
    for _ in range(max_steps):
        running = [r is not None and not r.done for r in rules]
        if not any(running):
            break
        loss_z, loss_rec = stack.vmap(losses, x, neighbours, mask, weights)
        total = loss_z + lambda_rec * loss_rec
        values = torch.stack([total, loss_z, loss_rec]).tolist()
        stepping = []
        for i, run in enumerate(running):
            if run:
                last[i] = (values[1][i], values[2][i])
            stepping.append(run and rules[i].before_step(values[0][i]))
        if any(stepping):
            optimizer.zero_grad()
            _masked_sum(total, stepping).backward()
            optimizer.step(stepping)
        for i, stepped in enumerate(stepping):
            if stepped:
                rules[i].after_step()
    return [None if rule is None else
            {"loss_z": last[i][0], "loss_rec": last[i][1],
             "z_iterations": float(rule.info().iterations)}
            for i, rule in enumerate(rules)]
