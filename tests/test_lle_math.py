"""Unit tests of the LLE mathematics (rllib_models/lle.py; paper §3 eqs. 1-3, Algorithm 2).

Fast (whole file a few seconds on 2 CPU cores), no Ray. Every test compares against an
independent computation or a property that a wrong implementation breaks.
"""

from __future__ import annotations

import math

import pytest
import torch

from rllib_models.lle import (
    SolveInfo,
    lle_embedding_loss,
    lle_weight_loss,
    local_reconstruction_error,
    minimize_with_early_stopping,
    project_sum_to_one,
    reconstruction_loss,
    solve_weights_closed_form,
    solve_weights_gradient_descent,
    temporal_window,
    valid_neighbour_mask,
)

SOLVERS = {
    "gd": lambda x, nb, m: solve_weights_gradient_descent(x, nb, m)[0],
    "closed_form": lambda x, nb, m: solve_weights_closed_form(x, nb, m),
}


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _random_neighbourhoods(b: int, k: int, d: int, seed: int = 0, scale: float = 1.0):
    g = _gen(seed)
    x = scale * torch.randn(b, d, generator=g)
    nb = scale * torch.randn(b, k, d, generator=g)
    return x, nb, torch.ones(b, k, dtype=torch.bool)


def _in_affine_hull(b: int, k: int, d: int, seed: int = 0):
    """x_i = sum_j w_ij x_j exactly (up to float32 rounding), w summing to one (some negative)."""
    g = _gen(seed)
    nb = torch.randn(b, k, d, generator=g)
    w_true = torch.randn(b, k, generator=g).double()
    w_true = w_true - (w_true.sum(-1, keepdim=True) - 1) / k
    x = torch.einsum("bk,bkd->bd", w_true, nb.double()).float()
    return x, nb, torch.ones(b, k, dtype=torch.bool), w_true


def _random_walk_neighbourhoods(n: int, d: int, seed: int = 0):
    """x_t and its window-5 temporal neighbours x_{t-2}, x_{t-1}, x_{t+1}, x_{t+2} on a
    Gaussian random walk: close, nearly collinear neighbours (ill-conditioned Gram matrices,
    as on replay data)."""
    walk = torch.randn(n, d, generator=_gen(seed), dtype=torch.float64).cumsum(0)
    t = torch.arange(2, n - 2)
    nb = torch.stack([walk[t - 2], walk[t - 1], walk[t + 1], walk[t + 2]], dim=1)
    return walk[t].float(), nb.float(), torch.ones(len(t), 4, dtype=torch.bool)


def _assert_valid_weights(w: torch.Tensor, mask: torch.Tensor, atol: float = 1e-5) -> None:
    assert torch.isfinite(w).all()
    assert (w[~mask] == 0).all(), "masked entries must be exactly 0"
    has = mask.any(-1)
    sums = w.sum(-1)
    torch.testing.assert_close(sums[has], torch.ones_like(sums[has]), atol=atol, rtol=0)
    assert (sums[~has] == 0).all(), "rows without a valid neighbour must be all-zero"


# ------------------------------------------------------------------------------ temporal_window


def _reference_window(nb: int, na: int, w: int) -> list[int]:
    """Independent formulation: among the window starts s that keep the w steps inside the
    episode (-nb <= s and s + w - 1 <= na), take the one closest to the nominal -w//2; if none
    exists (episode too short), start at the episode's first available step and cut at its
    last one. Return the sorted non-zero offsets."""
    feasible = [s for s in range(-nb, 1) if s + w - 1 <= na]
    if feasible:
        s = min(feasible, key=lambda s: abs(s - (-(w // 2))))
        window = range(s, s + w)
    else:
        window = range(-nb, na + 1)
    return [o for o in window if o != 0]


def _window(nb: list[int], na: list[int], w: int):
    return temporal_window(torch.tensor(nb), torch.tensor(na), w)


def test_temporal_window_centre_odd_and_even():
    off, m = _window([4], [4], 5)
    assert off.tolist() == [[-2, -1, 1, 2]] and m.all()
    off, m = _window([3], [3], 4)  # even: nominal start t - 2, so t-2..t+1
    assert off.tolist() == [[-2, -1, 1]] and m.all()
    off, m = _window([1], [1], 2)
    assert off.tolist() == [[-1]] and m.all()


def test_temporal_window_slides_inwards_at_both_edges():
    # w = 5 near the start of an episode
    off, m = _window([0, 1], [4, 4], 5)
    assert off.tolist() == [[1, 2, 3, 4], [-1, 1, 2, 3]] and m.all()
    # ... and near its end
    off, m = _window([4, 4], [0, 1], 5)
    assert off.tolist() == [[-4, -3, -2, -1], [-3, -2, -1, 1]] and m.all()
    # w = 4
    off, m = _window([0, 3], [3, 0], 4)
    assert off.tolist() == [[1, 2, 3], [-3, -2, -1]] and m.all()


def test_temporal_window_short_episodes_are_masked():
    # 3-step episode around t (t first, 2 after) and a 3-step episode with t in the middle
    off, m = _window([0, 1, 0], [2, 1, 0], 5)
    assert m.tolist() == [[True, True, False, False], [True, True, False, False], [False] * 4]
    assert off.tolist() == [[1, 2, 0, 0], [-1, 1, 0, 0], [0, 0, 0, 0]]


@pytest.mark.parametrize("w", [1, 2, 3, 4, 5, 6, 7])
def test_temporal_window_matches_reference_and_never_crosses(w):
    cases = [(nb, na) for nb in range(w) for na in range(w)]
    off, m = _window([c[0] for c in cases], [c[1] for c in cases], w)
    assert off.shape == (len(cases), w - 1) and off.dtype == torch.long
    for (nb, na), o, mk in zip(cases, off.tolist(), m.tolist()):
        got = [oi for oi, mi in zip(o, mk) if mi]
        assert got == _reference_window(nb, na, w), (nb, na)
        assert all(-nb <= oi <= na and oi != 0 for oi in got)  # never crosses, never t
        assert len(got) == min(w - 1, nb + na)
        assert all(oi == 0 for oi, mi in zip(o, mk) if not mi)


def test_temporal_window_clamps_uncapped_counts():
    off, m = _window([100], [100], 5)
    assert off.tolist() == [[-2, -1, 1, 2]] and m.all()


# ------------------------------------------------------------------------- projection, eq. 1


def test_project_sum_to_one_is_the_euclidean_projection():
    g = _gen(1)
    w = torch.randn(6, 4, generator=g)
    mask = torch.tensor([[1, 1, 1, 1], [1, 0, 1, 1], [0, 0, 0, 1], [0, 0, 0, 0],
                         [1, 1, 0, 0], [1, 1, 1, 1]], dtype=torch.bool)
    p = project_sum_to_one(w, mask)
    _assert_valid_weights(p, mask, atol=1e-6)
    # The correction w - p is constant across a row's valid entries (normal of the plane).
    for i in range(6):
        d = (w[i] - p[i])[mask[i]]
        if d.numel():
            torch.testing.assert_close(d, d[0].expand_as(d))
    assert p[2].tolist() == [0.0, 0.0, 0.0, 1.0]  # K_valid = 1
    torch.testing.assert_close(project_sum_to_one(p, mask), p)  # idempotent


def test_lle_weight_loss_by_hand_and_ignores_masked_garbage():
    x = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    nb = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [math.nan, 7.0]],
                       [[5.0, 5.0], [1.0, 1.0], [2.0, 2.0]]])
    w = torch.tensor([[0.5, 0.5, 123.0], [1.0, 0.0, 0.0]])
    mask = torch.tensor([[True, True, False], [False, False, False]])
    # row 0: x - (0.5, 0.5) = (0.5, 1.5) -> 2.5; row 1 has no neighbourhood -> no term
    assert lle_weight_loss(x, nb, w, mask).item() == pytest.approx(2.5)


# ------------------------------------------------------------------------------ the W solvers


def test_gradient_descent_matches_closed_form_on_random_neighbourhoods():
    """Tolerance 2e-5 absolute on weights of O(0.1-1): reg = 1e-9 makes the closed form's
    bias ~1e-9; the (safeguarded) GD converges geometrically on these well-conditioned
    neighbourhoods (K=4 < D=60), so 400 steps reach float32 rounding (~1e-7); the margin covers
    the worst-conditioned of the 512 rows."""
    x, nb, m = _random_neighbourhoods(512, 4, 60, seed=2)
    w_cf = solve_weights_closed_form(x, nb, m, reg=1e-9)
    w_gd, info = solve_weights_gradient_descent(x, nb, m, lr=10.0, eps=0.0, max_steps=400)
    assert info.iterations == 400 and info.loss < info.initial_loss
    # SolveInfo's losses are eq. 1 summed over states: the initial one is L_W at W = 1/K
    assert info.initial_loss == pytest.approx(
        lle_weight_loss(x, nb, torch.full_like(w_gd, 0.25), m).item(), rel=1e-5)
    assert info.loss == pytest.approx(lle_weight_loss(x, nb, w_cf, m).item(), rel=1e-4)
    torch.testing.assert_close(w_gd, w_cf, atol=2e-5, rtol=0)
    # ... and the converged GD is genuinely different from its 1/K start.
    assert (w_gd - 0.25).abs().max() > 0.1


def test_gradient_descent_at_the_papers_lr_converges_when_the_lr_is_stable():
    """The paper's literal step (raw Gram, no cap), at lr = 1e-2, on neighbourhoods where lr is
    below 0.5 / lambda_max (scale 0.3, D = 60): plain projected GD (Algorithm 2) reaches the
    exact minimiser. 3e-4 is float32 GD after 1000 steps at this (slower) rate."""
    x, nb, m = _random_neighbourhoods(256, 4, 60, seed=3, scale=0.3)
    w_cf = solve_weights_closed_form(x, nb, m, reg=1e-9)
    w_gd, info = solve_weights_gradient_descent(
        x, nb, m, lr=1e-2, eps=0.0, max_steps=1000, normalize=False, safeguard=False)
    assert info.stop_reason == "max_steps"
    torch.testing.assert_close(w_gd, w_cf, atol=3e-4, rtol=0)
    w_safe, info_safe = solve_weights_gradient_descent(
        x, nb, m, lr=1e-2, eps=0.0, max_steps=1000, normalize=False)
    torch.testing.assert_close(w_safe, w_gd, atol=1e-6, rtol=0)  # the cap is inactive here
    assert info_safe.capped_fraction == 0.0


def test_safeguard_prevents_divergence_at_a_large_lr():
    x, nb, m = _random_neighbourhoods(64, 4, 60, seed=4, scale=10.0)  # lambda ~ 6000
    w_plain, info_plain = solve_weights_gradient_descent(
        x, nb, m, lr=1e-2, eps=0.0, max_steps=100, normalize=False, safeguard=False)
    # the paper's fixed step diverges here: the loss blows up (or stops on non-finite)
    assert info_plain.stop_reason == "nonfinite" or info_plain.loss > info_plain.initial_loss
    _assert_valid_weights(w_plain, m)  # ... but never returns non-finite weights
    w_safe, info_safe = solve_weights_gradient_descent(x, nb, m, lr=1e-2, eps=0.0, max_steps=100)
    assert info_safe.loss < info_safe.initial_loss
    assert lle_weight_loss(x, nb, w_safe, m) < lle_weight_loss(x, nb, torch.full_like(w_safe, 0.25), m)
    _assert_valid_weights(w_safe, m)


def test_stable_step_is_half_the_inverse_largest_eigenvalue_of_the_projected_gram():
    """Against numpy's eigvalsh of P C P written out per row (P = I - 1 1^T / K_valid)."""
    import numpy as np

    from rllib_models.lle import _local_gram, stable_weight_step

    x, nb, m = _random_neighbourhoods(40, 4, 7, seed=20, scale=3.0)
    m[:5, 3] = False  # K_valid = 3 rows
    gram, valid = _local_gram(x, nb, m)
    got = stable_weight_step(gram, valid).numpy()
    for i in range(40):
        idx = np.flatnonzero(valid[i].numpy())
        c = gram[i].numpy()[np.ix_(idx, idx)]
        p = np.eye(len(idx)) - 1.0 / len(idx)
        assert got[i] == pytest.approx(0.5 / np.linalg.eigvalsh(p @ c @ p).max(), rel=1e-10)


def test_normalised_gradient_descent_is_scale_free_and_lr_w_decides_the_step():
    """On the raw Gram of unscaled data the stability cap decides every row's step,
    so lr_W 1e-2 and 1e-1 compute the same W. Normalised per neighbourhood (the default), W
    no longer depends on the data's scale, the cap never binds at lr_W <= 0.5 / K_valid, and
    a larger lr_W gets closer to the exact minimiser in the same 100 steps."""
    x, nb, m = _random_walk_neighbourhoods(258, 20, seed=21)  # ill-conditioned, like replay
    big = 100.0
    raw = {lr: solve_weights_gradient_descent(big * x, big * nb, m, lr=lr, eps=0.0,
                                              normalize=False) for lr in (1e-2, 1e-1)}
    assert all(info.capped_fraction == 1.0 for _, info in raw.values())
    torch.testing.assert_close(raw[1e-2][0], raw[1e-1][0], atol=0, rtol=0)

    out = {lr: solve_weights_gradient_descent(x, nb, m, lr=lr, eps=0.0)
           for lr in (1e-3, 1e-2, 1e-1)}
    for lr, (w, info) in out.items():
        assert info.capped_fraction == 0.0
        for scale in (1e-3, big):
            w_s, _ = solve_weights_gradient_descent(scale * x, scale * nb, m, lr=lr, eps=0.0)
            torch.testing.assert_close(w_s, w, atol=1e-5, rtol=0)
    loss = {lr: lle_weight_loss(x.double(), nb.double(), w.double(), m).item()
            for lr, (w, _) in out.items()}
    exact = lle_weight_loss(x.double(), nb.double(),
                            solve_weights_closed_form(x, nb, m, reg=1e-9).double(), m).item()
    assert loss[1e-3] > loss[1e-2] > loss[1e-1] > exact
    assert (out[1e-1][0] - out[1e-2][0]).abs().max() > 1e-2
    # Past the stable step the cap takes over (0.5 / lambda_max <= lr on some rows).
    _, info = solve_weights_gradient_descent(x, nb, m, lr=1.0, eps=0.0)
    assert 0.0 < info.capped_fraction <= 1.0


def test_closed_form_matches_scikit_learn_barycenter_weights():
    """Independent reference: scikit-learn's LLE weights (C + reg * trace(C) I) w = 1, w / sum
    (sklearn.manifold._locally_linear.barycenter_weights), on float64 data."""
    import numpy as np
    from sklearn.manifold._locally_linear import barycenter_weights

    g = np.random.default_rng(23)
    data = g.normal(size=(300, 9)).cumsum(axis=0)  # a random walk: close temporal neighbours
    idx = np.arange(2, 298)
    neighbour_idx = np.stack([idx - 2, idx - 1, idx + 1, idx + 2], axis=1)
    for reg in (1e-3, 1e-1):
        expected = barycenter_weights(data[idx], data, neighbour_idx, reg=reg)
        got = solve_weights_closed_form(
            torch.from_numpy(data[idx]), torch.from_numpy(data[neighbour_idx]),
            torch.ones(len(idx), 4, dtype=torch.bool), reg=reg).numpy()
        # Our extra floor (1e-10 * trace) is the only difference.
        np.testing.assert_allclose(got, expected, atol=1e-7, rtol=0)
        assert np.abs(expected).max() > 0.3  # not a trivial (uniform) answer


def test_point_in_affine_hull_is_reconstructed_exactly():
    """x lies in the affine hull of its K = 4 neighbours (D = 20): both solvers (closed form
    at reg = 0) find the true weights and reconstruct x to float32 rounding. The residual is
    relative to |x| (~5-30 here), so 1e-6 means float32 accuracy."""
    x, nb, m, w_true = _in_affine_hull(256, 4, 20, seed=5)
    w_cf = solve_weights_closed_form(x, nb, m, reg=0.0)
    w_gd, _ = solve_weights_gradient_descent(x, nb, m, lr=10.0, eps=0.0, max_steps=1000)
    for w in (w_cf, w_gd):
        recon = torch.einsum("bk,bkd->bd", w.double(), nb.double())
        rel = (recon - x.double()).norm(dim=-1) / x.double().norm(dim=-1)
        assert rel.max() < 1e-6
        torch.testing.assert_close(w.double(), w_true, atol=1e-4, rtol=0)
    # the default reg = 1e-3 biases it, visibly but slightly
    w_reg = solve_weights_closed_form(x, nb, m)
    assert 1e-6 < (w_reg.double() - w_true).abs().max() < 0.5


@pytest.mark.parametrize("solver", sorted(SOLVERS))
def test_weights_sum_to_one_over_valid_neighbours(solver):
    x, nb, _ = _random_neighbourhoods(300, 4, 30, seed=6)
    g = _gen(7)
    mask = torch.rand(300, 4, generator=g) > 0.4
    mask[:10] = False  # all-masked rows
    mask[10:20] = torch.tensor([False, False, True, False])  # K_valid = 1
    nb = torch.where(mask[..., None], nb, torch.full_like(nb, math.nan))  # garbage in masked
    w = SOLVERS[solver](x, nb, mask)
    _assert_valid_weights(w, mask)
    assert (w[10:20, 2] == 1.0).all()


def _degenerate_cases():
    g = _gen(8)
    d = 12
    x = torch.randn(d, generator=g)
    nbs = torch.randn(4, d, generator=g)
    cases = {
        "all_duplicates": nbs[:1].expand(4, d),
        "two_duplicate_pairs": nbs[[0, 0, 1, 1]],
        "all_equal_x": x.expand(4, d),
        "one_equals_x": torch.cat([x[None], nbs[1:]]),
        "collinear": x + torch.tensor([1.0, 2.0, -1.0, 3.0])[:, None] * nbs[0],
    }
    zero_var = nbs.clone()  # 10 of 12 dims constant over the neighbourhood and x
    zero_var[:, 2:] = x[2:]
    cases["zero_variance_dims"] = zero_var
    xs = torch.stack([x] * len(cases))
    return list(cases), xs, torch.stack([c.contiguous() for c in cases.values()])


@pytest.mark.parametrize("solver", sorted(SOLVERS))
def test_degenerate_neighbourhoods_give_finite_weights(solver):
    names, x, nb = _degenerate_cases()
    mask = torch.ones(nb.shape[:2], dtype=torch.bool)
    w = SOLVERS[solver](x, nb, mask)
    _assert_valid_weights(w, mask)
    # neighbours all equal to x, or all duplicates: no preference, and uniform is optimal
    for name in ("all_duplicates", "all_equal_x"):
        torch.testing.assert_close(w[names.index(name)], torch.full((4,), 0.25))
    # reg = 0 must be solvable too (the floor)
    w0 = solve_weights_closed_form(x, nb, mask, reg=0.0)
    _assert_valid_weights(w0, mask)
    # x equal to a neighbour: the exact solution puts (almost) all weight on it
    assert w0[names.index("one_equals_x"), 0] > 0.999


def test_non_finite_inputs_are_dropped_not_propagated():
    x, nb, m = _random_neighbourhoods(4, 4, 8, seed=9)
    nb[0, 1, 3] = math.nan  # a valid neighbour with a NaN: treated as masked
    nb[1, 2, 0] = math.inf
    x[2, 5] = math.nan  # x itself NaN: the row has no usable neighbourhood
    valid = valid_neighbour_mask(x, nb, m)
    assert valid.tolist() == [[True, False, True, True], [True, True, False, True],
                              [False] * 4, [True] * 4]
    for solver in SOLVERS.values():
        w = solver(x, nb, m)
        _assert_valid_weights(w, valid)
    assert torch.isfinite(lle_weight_loss(x, nb, w, m))


def test_closed_form_is_scale_and_translation_invariant():
    """W depends on the geometry only: the same neighbourhood at scale 1e-6, 1 and 1e6, or
    shifted far from the origin, gets the same weights (to float32 rounding of the inputs)."""
    x, nb, m = _random_neighbourhoods(128, 4, 20, seed=10)
    w = solve_weights_closed_form(x, nb, m)
    for s in (1e-6, 1e6):
        torch.testing.assert_close(solve_weights_closed_form(s * x, s * nb, m), w,
                                   atol=1e-5, rtol=0)
    shift = torch.full((20,), 100.0)
    torch.testing.assert_close(solve_weights_closed_form(x + shift, nb + shift, m), w,
                               atol=2e-4, rtol=0)


def test_gradient_descent_early_stops_on_a_flat_loss():
    """K_valid = 1 everywhere: W = 1 from the start, L_W never moves, so Algorithm 2's loop
    stops once it has seen `patience` non-decreases: iteration 1 has nothing to compare with,
    iterations 2..6 are the five non-decreases."""
    x, nb, _ = _random_neighbourhoods(16, 4, 8, seed=11)
    mask = torch.zeros(16, 4, dtype=torch.bool)
    mask[:, 0] = True
    w, info = solve_weights_gradient_descent(x, nb, mask)
    assert info.stop_reason == "patience" and info.iterations == 6
    assert (w[:, 0] == 1).all()


# -------------------------------------------------------------------------------- eq. 2, eq. 3


def test_embedding_loss_vanishes_for_an_affine_map_only():
    x, nb, m, _ = _in_affine_hull(256, 4, 20, seed=12)
    w = solve_weights_closed_form(x, nb, m, reg=0.0)
    g = _gen(13)
    mat, bias = torch.randn(20, 16, generator=g), torch.randn(16, generator=g)
    affine = lambda v: v @ mat + bias  # noqa: E731
    nonlinear = lambda v: torch.tanh(v @ mat) + bias  # noqa: E731
    scale = affine(x).pow(2).sum(-1).mean()
    l_aff = lle_embedding_loss(affine(x), affine(nb), w, m)
    l_non = lle_embedding_loss(nonlinear(x), nonlinear(nb), w, m)
    assert l_aff / scale < 1e-9
    assert l_non / nonlinear(x).pow(2).sum(-1).mean() > 1e-2


def test_embedding_loss_gradients_reach_z_i_and_z_j():
    g = _gen(14)
    z = torch.randn(5, 3, generator=g, requires_grad=True)
    z_nb = torch.randn(5, 4, 3, generator=g, requires_grad=True)
    w = project_sum_to_one(torch.rand(5, 4, generator=g), torch.ones(5, 4, dtype=torch.bool))
    w.requires_grad_(True)
    mask = torch.ones(5, 4, dtype=torch.bool)
    mask[4] = False  # no neighbourhood: no term, no gradient
    mask[3, 1] = False
    loss = lle_embedding_loss(z, z_nb, w, mask)
    loss.backward()
    wm = torch.where(mask, w.detach(), 0.0)
    r = z.detach() - torch.einsum("bk,bkd->bd", wm, z_nb.detach())
    r[4] = 0
    n_rows = 4
    torch.testing.assert_close(z.grad, 2 * r / n_rows)  # dL/dz_i
    torch.testing.assert_close(z_nb.grad, -2 * wm[..., None] * r[:, None, :] / n_rows)  # dL/dz_j
    assert z_nb.grad[0].abs().sum() > 0 and z.grad[0].abs().sum() > 0
    assert w.grad is None  # w is a constant
    torch.testing.assert_close(loss, r.pow(2).sum() / n_rows)


def test_embedding_loss_ignores_masked_garbage_and_empty_rows():
    z = torch.ones(2, 3)
    z_nb = torch.full((2, 2, 3), math.nan)
    z_nb[0, 0] = 0.0
    w = torch.tensor([[1.0, 0.0], [0.5, 0.5]])
    mask = torch.tensor([[True, False], [False, False]])
    assert lle_embedding_loss(z, z_nb, w, mask).item() == pytest.approx(3.0)  # row 0 only
    assert lle_embedding_loss(z, z_nb, w, torch.zeros_like(mask)).item() == 0.0


def test_reconstruction_loss_sums_dims_and_averages_states():
    x = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    x_hat = torch.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    assert reconstruction_loss(x, x_hat).item() == pytest.approx((13.0 + 3.0) / 2)


# ------------------------------------------------------------------- Algorithm 2's loop shape


def _run_sequence(losses, **kw):
    seq = iter(losses)
    steps: list[float] = []
    info = minimize_with_early_stopping(
        lambda: torch.tensor(next(seq), dtype=torch.float64), lambda loss: steps.append(float(loss)), **kw)
    return info, steps


def test_early_stopping_after_exactly_patience_non_improving_steps():
    losses = [10.0, 9.0, 8.0] + [8.0] * 10
    info, steps = _run_sequence(losses, eps=1e-3, max_steps=100, patience=5)
    # iteration 1: no comparison; 2, 3 improve; 4..8 are the five non-improvements
    assert info.iterations == 8 and len(steps) == 8
    assert info.stop_reason == "patience" and info.loss == 8.0 and info.initial_loss == 10.0
    info, _ = _run_sequence(losses, eps=1e-3, max_steps=100, patience=2)
    assert info.iterations == 5


def test_early_stopping_counter_resets_and_counts_rises_and_small_decreases():
    # 4 flats, one real improvement (reset), then rises / sub-eps decreases count
    losses = [5.0, 5.0, 5.0, 5.0, 5.0, 4.0, 4.5, 4.5 - 1e-9, 4.6, 4.6, 4.6, 1.0, 1.0]
    info, _ = _run_sequence(losses, eps=1e-6, max_steps=100, patience=5)
    assert info.iterations == 11 and info.loss == 4.6


def test_early_stopping_runs_to_max_steps_while_improving():
    info, steps = _run_sequence([100.0 - i for i in range(50)], eps=0.5, max_steps=30)
    assert info.iterations == 30 and len(steps) == 30 and info.stop_reason == "max_steps"
    assert info.loss == 100.0 - 29


def test_early_stopping_literal_initial_loss_and_non_finite():
    # Algorithm 2 literally: L_prev = initial evaluation, so iteration 1 already counts
    info, _ = _run_sequence([3.0] * 10, eps=1e-3, max_steps=100, patience=5, initial_loss=3.0)
    assert info.iterations == 5
    info, _ = _run_sequence([3.0] * 10, eps=1e-3, max_steps=100, patience=5)
    assert info.iterations == 6
    info, steps = _run_sequence([3.0, 2.0, math.nan, 1.0], eps=1e-3, max_steps=100)
    assert info.stop_reason == "nonfinite" and steps == [3.0, 2.0] and info.iterations == 2
    assert isinstance(info, SolveInfo)


# ------------------------------------------------------------ local reconstruction error metric


def _plane(n: int, dim: int, seed: int):
    g = _gen(seed)
    u = torch.rand(n, 2, generator=g)
    basis = torch.randn(2, dim, generator=g)
    return u @ basis + torch.randn(dim, generator=g), g


def test_local_reconstruction_error_zero_for_affine_embedding_of_a_plane():
    obs, g = _plane(400, 10, seed=15)
    mat, bias = torch.randn(10, 16, generator=g), torch.randn(16, generator=g)
    z_aff = obs @ mat + bias
    z_rand = torch.randn(400, 16, generator=g) * z_aff.std(0)
    err_aff = local_reconstruction_error(obs, z_aff, k=6, reg=1e-9)
    err_rand = local_reconstruction_error(obs, z_rand, k=6, reg=1e-9)
    var = z_aff.var(0).mean()
    assert err_aff.shape == (400,) and torch.isfinite(err_aff).all()
    assert err_aff.max() / var < 1e-8
    assert err_rand.median() / var > 1e-2
    # the default reg barely changes the affine case, and shifting z changes nothing
    assert local_reconstruction_error(obs, z_aff, k=6).max() / var < 1e-3
    torch.testing.assert_close(local_reconstruction_error(obs, z_rand + 50.0, k=6, reg=1e-9),
                               err_rand, atol=1e-3 * float(var), rtol=1e-2)


def test_local_reconstruction_error_k1_is_the_nearest_other_state():
    g = _gen(16)
    obs = torch.randn(50, 5, generator=g)
    z = torch.randn(50, 3, generator=g)
    d2 = torch.cdist(obs.double(), obs.double())
    d2.fill_diagonal_(math.inf)
    nn = d2.argmin(1)
    expected = (z - z[nn]).pow(2).mean(-1)
    torch.testing.assert_close(local_reconstruction_error(obs, z, k=1), expected)
    # chunking does not change anything
    torch.testing.assert_close(local_reconstruction_error(obs, z, k=4, chunk_size=7),
                               local_reconstruction_error(obs, z, k=4))


def test_local_reconstruction_error_with_duplicate_states():
    obs, g = _plane(60, 6, seed=17)
    obs = torch.cat([obs, obs, obs[:5].repeat(20, 1)])  # duplicates, and a block > k
    z = torch.randn(obs.shape[0], 8, generator=g)
    z_det = torch.cat([z[:60], z[:60], z[:5].repeat(20, 1)])  # a deterministic encoder
    for emb in (z, z_det):
        err = local_reconstruction_error(obs, emb, k=5)
        assert torch.isfinite(err).all() and (err >= 0).all()
    # exact duplicates are legitimate neighbours: a deterministic embedding is reproduced
    assert local_reconstruction_error(obs, z_det, k=5, reg=1e-9).max() < 1e-8
    assert local_reconstruction_error(obs, z, k=5).mean() > 1e-2
    # normalize makes it invariant to a global scale of the embedding
    err_n = local_reconstruction_error(obs, z, k=5, normalize=True)
    torch.testing.assert_close(local_reconstruction_error(obs, 7.0 * z, k=5, normalize=True), err_n)
    torch.testing.assert_close(
        err_n, local_reconstruction_error(obs, z, k=5) / z.var(0, unbiased=False).mean())
    # degenerate sizes
    assert local_reconstruction_error(obs[:1], z[:1], k=5).tolist() == [0.0]
    assert torch.isfinite(local_reconstruction_error(obs[:3], z[:3], k=5)).all()
