"""Adam over stacked parameters [N, ...], stepping each seed only where a mask says so.

Adam is elementwise, so on stacked tensors it is N independent Adams, except for its step
count, which enters the bias corrections: here it is one count per seed (``steps`` [N]).
When every seed steps and all counts agree (the usual case), one call of torch's fused Adam
updates all seeds; otherwise each stepping seed gets its own fused call on its slices, so a
seed whose update was skipped (a non-finite loss, a period that is not due) keeps its
parameters, moments and count exactly. Both paths run torch's own fused kernel (the one
``rllib_models.sac_update.make_adam`` uses), so a seed's numbers are those of
``torch.optim.Adam(fused=True)`` on that seed alone.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch.optim.adam import adam as functional_adam


class StackedAdam:
    """Adam (defaults of ``torch.optim.Adam``: betas 0.9/0.999, eps 1e-8, no weight decay)
    over the stacked tensors ``params`` (leading dimension N, the seeds) at rate ``lr``."""

    def __init__(self, params: Sequence[torch.Tensor], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        if not self.params:
            raise ValueError("StackedAdam needs at least one parameter")
        self.size = self.params[0].shape[0]
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.contiguous_format)
                        for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.contiguous_format)
                           for p in self.params]
        #: Steps taken per seed (float32, as torch's Adam keeps its step).
        self.steps = torch.zeros(self.size, dtype=torch.float32)
        #: While every seed has stepped every time: the common count, one tensor per
        #: parameter as the fused kernel takes it (it increments them); None after a
        #: masked step, from when on the seeds step one by one.
        # (On the parameters' device, where torch's fused kernel wants its step counts.)
        self._common: list[torch.Tensor] | None = [
            torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def _adam(self, params: list[torch.Tensor], grads: list[torch.Tensor],
              exp_avg: list[torch.Tensor], exp_avg_sq: list[torch.Tensor],
              state_steps: list[torch.Tensor]) -> None:
        """One fused Adam step on these tensors (``state_steps``: the counts before this
        step, one per tensor; the kernel increments them)."""
        beta1, beta2 = self.betas
        functional_adam(params, grads, exp_avg, exp_avg_sq, [], state_steps, fused=True,
                        amsgrad=False, beta1=beta1, beta2=beta2, lr=self.lr, weight_decay=0.0,
                        eps=self.eps, maximize=False)

    @torch.no_grad()
    def step(self, mask: torch.Tensor | Sequence[bool] | None = None) -> None:
        """Step the seeds where ``mask`` [N] is true (all seeds if None), on the gradients
        the parameters hold. A parameter without a gradient steps on zeros (torch's Adam
        would skip it; every parameter of our groups gets a gradient at every step, and one
        that never had one does not move either way)."""
        mask_list = ([True] * self.size if mask is None else
                     [bool(m) for m in (mask.tolist() if torch.is_tensor(mask) else mask)])
        seeds = [i for i, m in enumerate(mask_list) if m]
        if not seeds:
            return
        data = [p.data for p in self.params]
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        if len(seeds) == self.size and self._common is not None:
            self._adam(data, grads, self.exp_avg, self.exp_avg_sq, self._common)
        else:
            self._common = None
            steps = self.steps.tolist()
            for i in seeds:
                self._adam([d[i] for d in data], [g[i] for g in grads],
                           [m[i] for m in self.exp_avg], [v[i] for v in self.exp_avg_sq],
                           [torch.tensor(steps[i], dtype=torch.float32, device=d.device)
                            for d in data])
        self.steps += torch.tensor(mask_list, dtype=torch.float32)

    # ---- checkpoints -----------------------------------------------------------------

    def state_dict(self) -> dict[str, object]:
        return {"exp_avg": [t.detach().cpu().clone() for t in self.exp_avg],
                "exp_avg_sq": [t.detach().cpu().clone() for t in self.exp_avg_sq],
                "steps": self.steps.clone(), "lr": self.lr}

    def load_state_dict(self, state: dict[str, object]) -> None:
        for name in ("exp_avg", "exp_avg_sq"):
            saved = state[name]
            mine = getattr(self, name)
            if len(saved) != len(mine) or any(a.shape != b.shape for a, b in zip(saved, mine)):
                raise ValueError(f"optimizer state {name!r} does not match the parameters")
            for target, value in zip(mine, saved):
                target.copy_(value)
        self.steps.copy_(state["steps"])
        counts = self.steps.unique()
        self._common = ([counts[0].clone().to(p.device) for p in self.params]
                        if len(counts) == 1 else None)

    def seed_state(self, index: int) -> dict[str, object]:
        """Seed ``index``'s moments and step count (copies)."""
        return {"exp_avg": [t[index].detach().clone() for t in self.exp_avg],
                "exp_avg_sq": [t[index].detach().clone() for t in self.exp_avg_sq],
                "step": float(self.steps[index])}
