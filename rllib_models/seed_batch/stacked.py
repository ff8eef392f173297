"""N modules of one architecture, one per seed, whose parameters live in stacked tensors.

torch.func's model-ensembling recipe (``stack_module_state`` + ``functional_call`` +
``vmap``), with one change: after stacking, every seed's own module keeps working, because
each of its parameters is re-pointed at its slice of the stacked tensor (``p.data =
stacked[i]``). So

* the batched computation runs once for all seeds: ``StackedModules.vmap(fn, ...)`` calls
  ``fn(module, *args)`` with the module's parameters swapped for the stacked ones and every
  tensor argument split along its leading seed dimension;
* an optimizer writing into a stacked tensor moves every seed's module at once, and anything
  that works on one ordinary module (an evaluation rollout, a checkpoint, a method's
  ``after_update`` hook, ``RLModule.save_to_path``) works on seed i's module unchanged.

Seeds never mix: every operation inside ``vmap`` is per seed by construction, and a stacked
tensor's slices are disjoint.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch
from torch import nn


class _Apply(nn.Module):
    """``forward(*args) = fn(inner, *args)``: lets ``functional_call`` swap ``inner``'s
    parameters for the duration of any function of the module, not only its ``forward``."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner
        self.fn: Callable[..., Any] | None = None

    def forward(self, *args: Any) -> Any:
        return self.fn(self.inner, *args)


class StackedModules:
    """The modules ``modules`` (same class and sizes, one per seed) with stacked parameters.

    ``params[name]`` is [N, *shape] for each of the module's named parameters, a leaf that
    requires grad where the module's parameter does (its gradient is then [N, *shape], seed
    i's gradient in row i); ``buffers`` likewise, without gradients.
    """

    def __init__(self, modules: Sequence[nn.Module]):
        if not modules:
            raise ValueError("StackedModules needs at least one module")
        self.modules = list(modules)
        self.size = len(self.modules)
        self.device = next(self.modules[0].parameters()).device
        self.params: dict[str, torch.Tensor] = self._stack(
            [dict(m.named_parameters()) for m in self.modules], keep_grad=True)
        self.buffers: dict[str, torch.Tensor] = self._stack(
            [dict(m.named_buffers()) for m in self.modules], keep_grad=False)
        self._apply = _Apply(self.modules[0])

    def _stack(self, per_seed: list[dict[str, torch.Tensor]], keep_grad: bool
               ) -> dict[str, torch.Tensor]:
        names = list(per_seed[0])
        for i, tensors in enumerate(per_seed[1:], 1):
            if list(tensors) != names or any(
                    tensors[n].shape != per_seed[0][n].shape for n in names):
                raise ValueError(f"module {i} does not have module 0's parameters and shapes")
        stacked = {}
        for name in names:
            tensors = [seed[name] for seed in per_seed]
            value = torch.stack([t.detach() for t in tensors])
            if keep_grad:
                value.requires_grad_(tensors[0].requires_grad)
            for i, tensor in enumerate(tensors):
                tensor.data = value.data[i]  # the seed's module now reads its slice
            stacked[name] = value
        return stacked

    def param_list(self, per_seed_params: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """The stacked tensors of module 0's parameters ``per_seed_params`` (e.g. what
        ``module.critic_parameters()`` returns), in that order."""
        by_id = {id(p): name for name, p in self.modules[0].named_parameters()}
        missing = [p for p in per_seed_params if id(p) not in by_id]
        if missing:
            raise ValueError(f"{len(missing)} of the tensors are not parameters of module 0")
        return [self.params[by_id[id(p)]] for p in per_seed_params]

    def names_of(self, per_seed_params: Sequence[torch.Tensor]) -> list[str]:
        """The parameter names of module 0's tensors ``per_seed_params``."""
        by_id = {id(p): name for name, p in self.modules[0].named_parameters()}
        return [by_id[id(p)] for p in per_seed_params]

    def names_under(self, attributes: Sequence[str]) -> list[str]:
        """The parameter names of the module's attributes ``attributes`` (e.g. "actor")."""
        prefixes = tuple(f"{a}." for a in attributes)
        return [n for n in self.params if n.startswith(prefixes) or n in attributes]

    def vmap(
        self,
        fn: Callable[..., Any],
        *args: Any,
        in_dims: Any = 0,
        params: dict[str, torch.Tensor] | None = None,
        only: Sequence[str] | None = None,
        randomness: str = "different",
    ) -> Any:
        """``fn(module, *args)`` for every seed at once: the module's parameters are the
        stacked ones (``params`` overrides some of them, e.g. detached copies) and each
        tensor in ``args`` is split along dim 0 (``in_dims`` as ``torch.func.vmap``'s, for
        ``args`` only). Outputs get a leading seed dimension. ``only``: the names of the
        only parameters ``fn`` reads (each one swapped costs time; a parameter ``fn`` reads
        that is not swapped would be seed 0's for every seed, so a caller passes it only
        for functions whose parameters it knows: ``tests/test_seed_batch.py`` checks them
        against the unbatched functions). ``randomness``: what a random op inside ``fn``
        does (torch.func's setting; "different" gives each seed its own draws). Pass noise
        in ``args`` for draws that must not depend on the batch."""
        tensors = {**self.params, **(params or {})}
        if only is not None:
            tensors = {name: tensors[name] for name in only}
        prefixed = {f"inner.{k}": v for k, v in tensors.items()}
        prefixed.update({f"inner.{k}": v for k, v in self.buffers.items()})
        arg_dims = in_dims if isinstance(in_dims, tuple) else (in_dims,) * len(args)

        def one(state: dict[str, torch.Tensor], *one_args: Any) -> Any:
            return torch.func.functional_call(self._apply, state, one_args, strict=False,
                                             tie_weights=False)

        self._apply.fn = fn
        try:
            return torch.func.vmap(one, in_dims=(0, *arg_dims), randomness=randomness)(
                prefixed, *args)
        finally:
            self._apply.fn = None

    def zero_grad(self) -> None:
        for tensor in self.params.values():
            tensor.grad = None

    def state_of(self, index: int) -> dict[str, torch.Tensor]:
        """Seed ``index``'s module state (parameters and buffers) as its own tensors (copies:
        a slice saved with torch.save would carry the whole stacked storage)."""
        state = self.modules[index].state_dict()
        return {name: value.detach().clone() for name, value in state.items()}
