"""The LLE mathematics of SAC-LLE as pure torch functions (paper §3, eqs. 1-3, Algorithm 2).

No RLlib imports (docs/design.md §2): the RLlib learner, the plain-torch reference loop in
``benchmarks/`` and the report's metric all call these, so they cannot drift apart.
Roweis & Saul (2000) is the reading guide for the classic parts.

Shapes: B = sampled states, K = neighbours per state (window - 1), D = observation dim,
d = embedding dim. ``mask`` [B, K] bool marks the neighbour slots that exist; masked slots may
hold anything (zeros, the state itself, even NaN): every function here ignores them.

Robustness contract (the project's standard): duplicate neighbours, neighbours equal to x,
zero-variance dimensions, singular neighbourhoods, all-masked rows, K_valid = 1 and non-finite
observations never produce non-finite weights. The solvers treat a neighbour x_j with a
non-finite x_j - x_i as masked (:func:`valid_neighbour_mask`); a row with no valid neighbour
gets all-zero weights and is left out of every loss (its constraint sum_j w_ij = 1 is
infeasible: it has no term in eq. 1/2). The losses are finite whenever the embeddings in valid
slots are (keep NaN observations out of the encoder; that is the caller's business).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

__all__ = [
    "SolveInfo",
    "lle_embedding_loss",
    "lle_weight_loss",
    "local_reconstruction_error",
    "minimize_with_early_stopping",
    "project_sum_to_one",
    "reconstruction_loss",
    "solve_weights_closed_form",
    "solve_weights_gradient_descent",
    "stable_weight_step",
    "sum_zero_projector",
    "temporal_window",
    "valid_neighbour_mask",
    "weighted_neighbour_sum",
]


# --------------------------------------------------------------------------------------------
# Neighbours (docs/design.md §4 "Neighbours")
# --------------------------------------------------------------------------------------------


def temporal_window(n_before: Tensor, n_after: Tensor, window: int) -> tuple[Tensor, Tensor]:
    """Neighbour offsets for each sampled step.

    Args:
        n_before, n_after: [B] long: how many consecutive steps of the SAME episode exist
            before / after the sampled step (the caller caps them at window-1; episode
            boundaries and evicted steps are the caller's business). Values outside
            [0, window-1] are clamped.
        window: w >= 1, the number of consecutive steps in the window (paper: 5).
    Returns:
        offsets [B, w-1] long: relative step offsets, ascending, never 0 (masked slots hold 0,
        so a gather with them reads the sampled step itself, which is harmless);
        mask [B, w-1] bool.

    The window is w consecutive steps containing t, nominally [t - w//2, t - w//2 + w - 1]
    (w = 5: t-2..t+2; w = 4: t-2..t+1). Near an episode edge it slides inwards so that it keeps
    w-1 neighbours and never crosses the boundary. If the episode has fewer than w steps
    around t (n_before + n_after + 1 < w), the window starts at the episode's first available
    step and the slots past its last step are masked.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    n_before = n_before.long().clamp(0, window - 1)
    n_after = n_after.long().clamp(0, window - 1)
    # Window start s (relative to t): nominal -w//2; slide back so the end t+s+w-1 does not
    # pass the episode's end (s <= n_after - (w-1)); then forward so the start does not
    # precede the episode's start (s >= -n_before). Applied last, the start bound wins when
    # the episode is too short for both, and the end is then cut by the mask.
    start = torch.full_like(n_before, -(window // 2))
    start = torch.minimum(start, n_after - (window - 1))
    start = torch.maximum(start, -n_before)  # s <= 0 <= s + w - 1 always holds (t is inside)
    # The w-1 non-zero offsets of [s, s+w-1]: skip 0, which sits at position -s.
    idx = torch.arange(window - 1, device=n_before.device)
    offsets = start[:, None] + idx[None, :]
    offsets = offsets + (offsets >= 0).long()
    mask = (offsets <= n_after[:, None]) & (offsets >= -n_before[:, None])
    return torch.where(mask, offsets, torch.zeros_like(offsets)), mask


def valid_neighbour_mask(x: Tensor, neighbours: Tensor, mask: Tensor) -> Tensor:
    """The mask the solvers use: ``mask`` minus neighbours x_j for which x_j - x_i is not
    finite (a NaN / inf entry in x_j or x_i, or a float overflow of the difference).

    x [B, D], neighbours [B, K, D], mask [B, K] -> [B, K] bool. Pass it (not the raw mask) to
    :func:`lle_embedding_loss`, so a neighbour the solver dropped is dropped there too.
    """
    return mask.bool() & torch.isfinite(neighbours - x[:, None, :]).all(dim=-1)


def _local_gram(x: Tensor, neighbours: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """The local Gram matrix of each neighbourhood, in float64.

    x [B, D], neighbours [B, K, D], mask [B, K] -> C [B, K, K] float64 with
    C_jk = (x_j - x_i) . (x_k - x_i) on valid slots and 0 on rows / columns of invalid ones,
    and the valid mask [B, K] (as :func:`valid_neighbour_mask`).

    Why this form: under sum_j w_j = 1, x_i - sum_j w_j x_j = -sum_j w_j (x_j - x_i), so
    eq. 1 is the quadratic form w^T C w. Centring first avoids float32 cancellation when
    |x| >> |x_j - x_i| (temporal neighbours are close); the difference itself is exact to
    float32 rounding of the difference, so only the squaring needs float64. Everything after
    this is O(B K^2) instead of O(B K D). Validity is read off C's diagonal (||x_j - x_i||^2 is
    finite iff x_j - x_i is), and invalid rows / columns are cleared with torch.where, so a
    NaN in a masked slot cannot leak (0 * NaN = NaN would).
    """
    diff = (neighbours - x[:, None, :]).double()  # [B, K, D]
    gram = diff @ diff.transpose(1, 2)  # [B, K, K]
    valid = mask.bool() & torch.isfinite(gram.diagonal(dim1=1, dim2=2))
    pair = valid[:, :, None] & valid[:, None, :]
    return torch.where(pair, gram, torch.zeros_like(gram)), valid


# --------------------------------------------------------------------------------------------
# Step 1: the weights W (eq. 1)
# --------------------------------------------------------------------------------------------


def project_sum_to_one(w: Tensor, mask: Tensor) -> Tensor:
    """Euclidean projection onto {sum_j w_j = 1} over the valid entries (docs/design.md §4 Step 1).

    w [B, K], mask [B, K] -> [B, K]: w <- w - (sum(w) - 1) / K_valid on valid entries,
    masked entries 0. Rows with no valid neighbour stay all-zero.
    """
    mask = mask.bool()
    w = torch.where(mask, w, torch.zeros_like(w))
    k_valid = mask.sum(dim=-1, keepdim=True).clamp_min(1).to(w.dtype)
    # w - mean(w) + 1/K is the same map; written so that K_valid = 1 gives exactly 1.
    mean = w.sum(dim=-1, keepdim=True) / k_valid
    return torch.where(mask, (w - mean) + 1.0 / k_valid, torch.zeros_like(w))


def lle_weight_loss(x: Tensor, neighbours: Tensor, w: Tensor, mask: Tensor) -> Tensor:
    """Eq. 1: L_W = sum_i || x_i - sum_j w_ij x_j ||^2 (a sum over states, as in the paper).

    x [B, D], neighbours [B, K, D], w [B, K], mask [B, K] -> scalar.
    Masked neighbours do not enter; rows with no valid neighbour have no term (their
    neighbourhood N(i) is empty). Written literally (not in the centred form the solvers use),
    so it is also correct for w that do not sum to one.
    """
    valid = valid_neighbour_mask(x, neighbours, mask)
    nb = torch.where(valid[..., None], neighbours, torch.zeros_like(neighbours))
    w = torch.where(valid, w, torch.zeros_like(w))
    residual = x - torch.einsum("bk,bkd->bd", w, nb)
    per_state = residual.pow(2).sum(dim=-1)
    has_neighbour = valid.any(dim=-1)
    return torch.where(has_neighbour, per_state, torch.zeros_like(per_state)).sum()


@dataclass
class SolveInfo:
    """What an early-stopped minimisation did (Algorithm 2's loops).

    iterations: optimisation steps taken (calls of the step); loss: the last evaluated loss,
    i.e. the loss just before the final step, as Algorithm 2 evaluates it (the W solver's
    losses are L_W, eq. 1, summed over states, computed in float64); initial_loss: the
    first evaluated loss (before any step); stop_reason: "patience" (loss decrease < eps
    `patience` times in a row), "max_steps", or "nonfinite" (loss was NaN/inf: stopped
    without stepping on it); capped_fraction: the W solver's share of rows (with a
    neighbourhood) whose step the stability cap decided instead of lr_W.
    """

    iterations: int
    loss: float
    initial_loss: float = math.nan
    stop_reason: str = "max_steps"
    capped_fraction: float = 0.0


class EarlyStopping:
    """Algorithm 2's stopping rule for one minimisation, as a state machine (the loop of
    ``minimize_with_early_stopping``, and one per seed in a batch of seeds,
    ``rllib_models.seed_batch``).

    Per iteration: ``before_step(L_curr)`` says whether to take the step (False once the
    loss is not finite: stopped without stepping on it); after the step, ``after_step()``
    counts ``L_prev - L_curr < eps`` consecutively (a rise counts too) and says whether to go
    on (False once the count reaches ``patience``). ``done`` and ``info()`` report.
    """

    def __init__(self, *, eps: float, patience: int = 5, initial_loss: float | None = None):
        self.eps, self.patience = eps, patience
        self.prev = initial_loss
        self.first = math.nan
        self.loss = math.nan if initial_loss is None else float(initial_loss)
        self.count = 0
        self.steps = 0
        self.stop_reason: str | None = None
        self._curr = math.nan

    @property
    def done(self) -> bool:
        return self.stop_reason is not None

    def before_step(self, curr: float) -> bool:
        if self.steps == 0:
            self.first = curr
        self._curr = curr
        if not math.isfinite(curr):
            self.stop_reason = "nonfinite"
            self.loss = curr
            return False
        return True

    def after_step(self) -> bool:
        curr = self._curr
        self.steps += 1
        self.loss = curr
        if self.prev is not None and self.prev - curr < self.eps:
            self.count += 1
        else:
            self.count = 0
        self.prev = curr
        if self.count >= self.patience:
            self.stop_reason = "patience"
            return False
        return True

    def info(self) -> SolveInfo:
        return SolveInfo(self.steps, self.loss, self.first, self.stop_reason or "max_steps")


def minimize_with_early_stopping(
    loss_fn: Callable[[], Tensor],
    step_fn: Callable[[Tensor], None],
    *,
    eps: float,
    max_steps: int,
    patience: int = 5,
    initial_loss: float | None = None,
) -> SolveInfo:
    """Algorithm 2's loop shape (used for W and for the z update).

    Each iteration computes L_curr = loss_fn(), calls step_fn(L_curr) (which does backward +
    optimizer step), counts ``L_prev - L_curr < eps`` consecutively (a rise counts too), and
    stops once the count reaches ``patience`` or after ``max_steps`` steps (``EarlyStopping``).

    Algorithm 2 evaluates L_prev once before the loop; nothing changes between that and the
    first L_curr, so its first comparison is always "no improvement" (0 < eps). By default we
    skip that comparison instead of paying a forward pass for it: the loop is the paper's
    except it never stops on that spurious count. Pass ``initial_loss`` (the pre-loop value)
    to reproduce the paper literally. A non-finite loss stops the loop before step_fn sees it,
    so a NaN never reaches the optimizer.
    """
    rule = EarlyStopping(eps=eps, patience=patience, initial_loss=initial_loss)
    for _ in range(max_steps):
        loss_t = loss_fn()
        # One host sync per iteration: the stopping test needs it.
        if not rule.before_step(float(loss_t.detach())):
            break
        step_fn(loss_t)
        if not rule.after_step():
            break
    return rule.info()


def sum_zero_projector(valid: Tensor) -> Tensor:
    """P = I - 1 1^T / K_valid on each row's valid block, 0 elsewhere: valid [B, K] bool ->
    [B, K, K] float64. P projects onto {sum_j v_j = 0}, the directions W may move in."""
    vf = valid.double()
    k_valid = vf.sum(dim=-1).clamp_min(1.0)
    return torch.diag_embed(vf) - vf[:, :, None] * vf[:, None, :] / k_valid[:, None, None]


def stable_weight_step(gram: Tensor, valid: Tensor) -> Tensor:
    """The largest monotone-descent step of projected GD on w^T C w per row: gram [B, K, K]
    float64, valid [B, K] -> [B] = 0.5 / lambda_max(P C P) (inf where P C P = 0).

    On the sum-to-one set the objective is a quadratic with Hessian 2 P C P, so GD at step s
    contracts iff s < 1 / lambda_max and 0.5 / lambda_max is the classic 1/L step (L = 2
    lambda_max): every step then decreases L_W. Exact eigenvalues (K x K, batched
    ``eigvalsh``), not a norm bound, so the cap binds only where it must.
    """
    proj = sum_zero_projector(valid)
    lam = torch.linalg.eigvalsh(proj @ gram @ proj)[..., -1].clamp_min(0.0)
    return torch.where(lam > 0, 0.5 / lam.clamp_min(torch.finfo(lam.dtype).tiny),
                       torch.full_like(lam, math.inf))


def solve_weights_gradient_descent(
    x: Tensor,
    neighbours: Tensor,
    mask: Tensor,
    *,
    lr: float = 1e-2,
    eps: float = 1e-15,
    max_steps: int = 100,
    patience: int = 5,
    normalize: bool = True,
    safeguard: bool = True,
    initial_loss: float | None = None,
) -> tuple[Tensor, SolveInfo]:
    """Algorithm 2's W loop (the paper's W solver, docs/design.md §4 Step 1).

    x [B, D], neighbours [B, K, D], mask [B, K] -> W [B, K] (detached, x's dtype; rows sum to
    one over valid neighbours, masked entries 0, rows without a valid neighbour all 0) and a
    :class:`SolveInfo` whose losses are L_W (eq. 1, summed over states).

    W starts at 1/K_valid; each step is a gradient step at ``lr`` followed by the projection
    :func:`project_sum_to_one`; early stopping as :func:`minimize_with_early_stopping` on L_W
    (loss decrease < ``eps`` ``patience`` times in a row, or ``max_steps``). The whole batch
    shares one loss and one stopping decision, as in Algorithm 2.

    Implementation: on the sum-to-one set L_W = sum_i w_i^T C_i w_i with the local Gram C_i
    (:func:`_local_gram`), and the projected gradient of the literal eq. 1 equals the projected
    2 C_i w_i. The iteration runs on [B, K, K] tensors (O(B K^2) per step, no autograd graph)
    in float64; W is cast back to x's dtype at the end.

    ``normalize`` (the default): each neighbourhood's differences x_j - x_i are
    divided by their RMS length, i.e. the step uses C_i / (trace(C_i) / K_valid). W is
    invariant to that scale, and lr_W becomes a step on scale-free data: without it, lr_W
    meets the raw Gram of unscaled observations, where measured on random-action replay data
    of Lift, BlockCatchUnderarm and HalfCheetah the paper's 1e-2 diverges on every row
    (``benchmarks/lle_solver.py``, docs/sac_lle.md). Normalised, lambda_max(P C P) <= K_valid,
    so lr_W <= 0.5 / K_valid (0.125 at the paper's window 5) is never capped and lr_W decides
    the computation. ``normalize=False`` is the paper's literal step on the raw Gram.

    ``safeguard`` (on by default): each row's step is min(lr_W, :func:`stable_weight_step`),
    which makes every step a monotone decrease; the share of rows where the cap decided is
    ``SolveInfo.capped_fraction``. Without it (or with it, for a non-finite row) a row whose
    final L_W is worse than at its start (it diverged) falls back to the start 1/K_valid, so
    the weights stay finite and sum to one either way.
    """
    with torch.no_grad():
        gram, valid = _local_gram(x, neighbours, mask)  # float64
        vf = valid.double()
        k_valid = vf.sum(dim=-1, keepdim=True).clamp_min(1.0)
        has_neighbour = valid.any(dim=-1)
        w = vf / k_valid  # 1/K_valid; all-masked rows 0
        if normalize:
            trace = gram.diagonal(dim1=1, dim2=2).sum(-1, keepdim=True)  # [B, 1]
            scale = torch.where(trace > 0, trace / k_valid, torch.ones_like(trace))
        else:
            scale = torch.ones_like(k_valid)
        step = torch.full_like(k_valid, lr)  # on the (normalised) Gram C / scale
        capped_fraction = 0.0
        if safeguard:
            stable = stable_weight_step(gram / scale[:, :, None], valid)[:, None]
            capped = (stable < lr) & has_neighbour[:, None]
            capped_fraction = float(capped.sum()) / max(int(has_neighbour.sum()), 1)
            step = torch.minimum(step, stable)
        raw_step = step / scale  # the same step expressed on the raw Gram's gradient

        state: dict[str, Tensor] = {}

        def loss_fn() -> Tensor:
            cw = (gram @ w[:, :, None]).squeeze(-1)  # C w [B, K]
            state["cw"] = cw
            return (w * cw).sum()  # sum_i w_i^T C_i w_i = L_W under the constraint

        def step_fn(_: Tensor) -> None:
            w.copy_(project_sum_to_one(w - raw_step * (2.0 * state["cw"]), valid))

        info = minimize_with_early_stopping(
            loss_fn, step_fn, eps=eps, max_steps=max_steps, patience=patience,
            initial_loss=initial_loss,
        )
        info.capped_fraction = capped_fraction
        # Per-row safety net: GD must never end worse than its 1/K_valid start. Only a
        # diverged row (safeguard=False with too large an lr) trips it; it gets the start.
        w0 = vf / k_valid
        row_loss = (w * (gram @ w[:, :, None]).squeeze(-1)).sum(-1)
        row_loss0 = (w0 * (gram @ w0[:, :, None]).squeeze(-1)).sum(-1)
        ok = torch.isfinite(w).all(dim=-1) & (row_loss <= row_loss0)
        w = torch.where(ok[:, None], w, w0)
        w_out = _finite_or_uniform(project_sum_to_one(w.to(x.dtype), valid), valid)
    return w_out, info


def _finite_or_uniform(w: Tensor, valid: Tensor) -> Tensor:
    """Last line of defence: a row that is non-finite anyway falls back to 1/K_valid."""
    uniform = valid.to(w.dtype) / valid.sum(dim=-1, keepdim=True).clamp_min(1).to(w.dtype)
    ok = torch.isfinite(w).all(dim=-1, keepdim=True)
    return torch.where(ok, w, uniform)


def solve_weights_closed_form(
    x: Tensor,
    neighbours: Tensor,
    mask: Tensor,
    *,
    reg: float = 1e-3,
    floor: float = 1e-10,
) -> Tensor:
    """Classic regularised LLE weights (Roweis & Saul 2000; docs/design.md §4 `w_solver: closed_form`).

    x [B, D], neighbours [B, K, D], mask [B, K] -> W [B, K] (detached, x's dtype), rows
    summing to one over valid neighbours, masked entries 0, rows with no valid neighbour 0.

    C = (X_N - x)(X_N - x)^T [B, K, K], C += (reg + floor) * trace(C) * I, then
    w = C^-1 1 / (1^T C^-1 1), batched with torch.linalg.solve(_ex). With reg = 0 this is the
    exact constrained least-squares minimiser of eq. 1 (up to ``floor``).

    Robustness: C and the solve are float64 (C squares the data: a float32 Gram of close
    temporal neighbours loses half its digits). ``floor`` (relative to trace(C)) keeps C
    positive definite when reg = 0 and C is singular (duplicate neighbours, K_valid > D); a
    row whose neighbours all equal x (trace 0) gets C = floor * I, i.e. uniform weights (the
    brief's "tiny absolute floor"). Each row's C is first divided by trace(C) / K_valid (the
    weights are invariant to it) so the solve sees O(1) numbers at any data scale. Masked
    slots get identity rows / columns and a 0 right-hand side: they decouple with weight 0.
    """
    with torch.no_grad():
        gram, valid = _local_gram(x, neighbours, mask)  # float64
        vf = valid.double()
        k_valid = vf.sum(dim=-1).clamp_min(1.0)
        trace = gram.diagonal(dim1=1, dim2=2).sum(-1)  # [B]
        scale = torch.where(trace > 0, trace / k_valid, torch.ones_like(trace))
        gram = gram / scale[:, None, None]  # trace is now K_valid, or 0
        trace = trace / scale
        diag_add = torch.where(trace > 0, (reg + floor) * trace, torch.full_like(trace, floor))
        eye = torch.eye(gram.shape[-1], dtype=gram.dtype, device=gram.device)
        gram = gram + eye * (diag_add[:, None] * vf + (1.0 - vf))[:, :, None]
        # solve_ex: torch.linalg.solve's LU without raising on a (theoretically impossible:
        # C is positive definite) singular row; _finite_or_uniform below catches such a row.
        sol = torch.linalg.solve_ex(gram, vf[:, :, None], check_errors=False)[0].squeeze(-1)
        total = sol.sum(dim=-1, keepdim=True)  # 1^T C^-1 1 > 0 (C positive definite)
        total = torch.where(total != 0, total, torch.ones_like(total))
        # Exact sum-to-one in the output dtype (rounding of the cast), then the safety net.
        w = project_sum_to_one((sol / total).to(x.dtype), valid)
        w = _finite_or_uniform(w, valid)
    return w


# --------------------------------------------------------------------------------------------
# Step 2: the embedding (eq. 2) and the regulariser (eq. 3)
# --------------------------------------------------------------------------------------------


def weighted_neighbour_sum(w: Tensor, mask: Tensor, values: Tensor) -> Tensor:
    """sum_j w_ij v_j over valid neighbours: w [B, K], mask [B, K], values [B, K, F] -> [B, F].
    torch.where on the values so a garbage / NaN embedding in a masked slot cannot leak."""
    values = torch.where(mask.bool()[..., None], values, torch.zeros_like(values))
    w = torch.where(mask.bool(), w, torch.zeros_like(w))
    return torch.einsum("bk,bkf->bf", w, values)


def lle_embedding_loss(z: Tensor, z_neighbours: Tensor, w: Tensor, mask: Tensor) -> Tensor:
    """Eq. 2 with docs/design.md §4's mean over states: L_z = mean_i || z_i - sum_j w_ij z_j ||^2.

    z [B, d], z_neighbours [B, K, d], w [B, K], mask [B, K] -> scalar.
    Gradients flow through z_i AND the z_j (both come from the LLE encoder); w is a constant
    (detached here). The mean runs over rows with at least one valid neighbour: a row without
    one has no neighbourhood, and counting it would pull its z_i to 0. Returns 0 (with a
    graph) if no row qualifies. The squared norm sums over the d embedding dims.

    Pass the mask the solver used (:func:`valid_neighbour_mask`), so a neighbour the solver
    dropped for a non-finite observation is dropped here too (its weight is 0 already).
    """
    mask = mask.bool()
    w = w.detach()
    residual = z - weighted_neighbour_sum(w, mask, z_neighbours)
    per_state = residual.pow(2).sum(dim=-1)
    has_neighbour = mask.any(dim=-1)
    per_state = torch.where(has_neighbour, per_state, torch.zeros_like(per_state))
    return per_state.sum() / has_neighbour.sum().clamp_min(1).to(per_state.dtype)


def reconstruction_loss(x: Tensor, x_reconstructed: Tensor) -> Tensor:
    """Eq. 3 with docs/design.md §4's mean over states: L_rec = mean_i || x_i - A z_i ||^2.

    x, x_reconstructed (= A z_i, the linear decoder's output) [B, D] -> scalar. The squared
    norm sums over the D observation dims (so this is D x F.mse_loss).
    """
    return (x - x_reconstructed).pow(2).sum(dim=-1).mean()


# --------------------------------------------------------------------------------------------
# The paper's "direct evidence of neighbourhood preservation" metric (§ Results)
# --------------------------------------------------------------------------------------------


def local_reconstruction_error(
    obs: Tensor,
    embeddings: Tensor,
    k: int = 10,
    *,
    reg: float = 1e-3,
    normalize: bool = False,
    chunk_size: int = 1024,
) -> Tensor:
    """Per-state local reconstruction MSE in embedding space: obs [N, D], embeddings [N, d]
    -> [N] (input dtype of ``embeddings``).

    Definition (the paper: "for each point we find its K nearest neighbours in the original
    observation space, solve a least-squares reconstruction of that point's embedding from the
    neighbours' embeddings, and report the reconstruction MSE in embedding space"):

    1. N(i) = the k nearest states to obs_i in observation space (Euclidean), excluding i
       itself by index (not by distance: an exact duplicate of obs_i is a legitimate
       neighbour). Among exactly tied distances the choice is arbitrary; exact duplicates of
       a state have equal embeddings under a deterministic encoder, so it does not matter.
       If N - 1 < k, all other states are used.
    2. v_i = argmin_v || z_i - sum_j v_j z_j ||^2 s.t. sum_j v_j = 1, with the same
       regularisation as W (:func:`solve_weights_closed_form`, ``reg`` * trace).
       Sum-to-one (affine) LS, like W, so that shifting all embeddings by a constant leaves
       the error unchanged, and because it is exactly the reconstruction eq. 2 asks an LLE
       embedding to satisfy. Weights are fit in EMBEDDING space, as the paper says.
    3. err_i = mean over the d dims of (z_i - sum_j v_ij z_j)^2.

    It is informative only when k <= d: k neighbours span an affine subspace of dimension
    k - 1, which reproduces any z_i once k - 1 >= d. ``normalize=True`` divides by the embeddings' mean per-dim
    variance, making the metric invariant to a global rescaling of the embedding (a plain
    MSE rewards an embedding for being small). Queries are processed ``chunk_size`` rows at a
    time, so memory is O(chunk_size * N) rather than O(N^2). Distances are float64; a
    non-finite observation entry is read as 0 for the neighbour search only; a state with a
    non-finite embedding gets a non-finite error (it is not hidden).

    The paper's figure caption cites "Eq. 3" for this metric, but its text describes the
    neighbour reconstruction above; we follow the text.
    """
    n_states = obs.shape[0]
    if embeddings.shape[0] != n_states:
        raise ValueError("obs and embeddings must have the same number of rows")
    k_eff = min(k, n_states - 1)
    out = torch.zeros(n_states, dtype=embeddings.dtype, device=embeddings.device)
    if k_eff < 1:
        return out
    with torch.no_grad():
        obs64 = torch.nan_to_num(obs.double(), nan=0.0, posinf=0.0, neginf=0.0)
        z = embeddings.detach()
        sq_norm = obs64.pow(2).sum(-1)
        for lo in range(0, n_states, chunk_size):
            hi = min(lo + chunk_size, n_states)
            q = obs64[lo:hi]
            # ||a - b||^2 via the matmul identity, in float64 (cancellation is then harmless);
            # clamp the tiny negatives it can produce for duplicates.
            d2 = (sq_norm[lo:hi, None] + sq_norm[None, :] - 2.0 * q @ obs64.T).clamp_min(0)
            rows = torch.arange(lo, hi, device=obs.device)
            d2[rows - lo, rows] = math.inf  # exclude self by index
            nn_idx = torch.topk(d2, k_eff, dim=1, largest=False).indices  # [c, k]
            z_i = z[lo:hi]
            z_nb = z[nn_idx]  # [c, k, d]
            nb_mask = torch.ones(nn_idx.shape, dtype=torch.bool, device=obs.device)
            v = solve_weights_closed_form(z_i, z_nb, nb_mask, reg=reg)
            valid = valid_neighbour_mask(z_i, z_nb, nb_mask)
            recon = weighted_neighbour_sum(v, valid, z_nb)
            out[lo:hi] = (z_i - recon).pow(2).mean(dim=-1)
        if normalize:
            var = z.double().var(dim=0, unbiased=False).mean()
            out = out / var.clamp_min(torch.finfo(torch.float64).tiny).to(out.dtype)
    return out
