"""Is a batched sweep the same science as the unbatched one? Per method, the final normalised
scores of two sets of runs (two reports' ``tables/final_scores.csv``) compared by a two
one-sided tests procedure (Welch's t, Schuirmann's TOST) at a margin fixed beforehand, with
the 90 % Welch CI of the mean difference (the interval TOST reads) and a 95 % bootstrap CI.

    python benchmarks/batched_equivalence.py --reference docs/results/learning_regime/tables/final_scores.csv \
        --candidate <batched report>/tables/final_scores.csv --env gymnasium:Reacher-v5 --margin 0.05

Equivalent at the margin means both one-sided tests reject at alpha (default 0.05): the
90 % CI of (candidate - reference) lies inside (-margin, +margin).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from scipy import stats


def scores(path: Path, env: str) -> dict[str, np.ndarray]:
    """method -> the runs' normalised final scores for ``env``."""
    out: dict[str, list[float]] = {}
    with path.open() as handle:
        for row in csv.DictReader(handle):
            if row["env"] == env:
                out.setdefault(row["method"], []).append(float(row["normalized_score"]))
    return {m: np.asarray(v) for m, v in out.items()}


def welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """(mean(a) - mean(b), its standard error, Welch-Satterthwaite degrees of freedom)."""
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = np.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    return float(a.mean() - b.mean()), float(se), float(df)


def tost(candidate: np.ndarray, reference: np.ndarray, margin: float, alpha: float) -> dict:
    diff, se, df = welch(candidate, reference)
    p_lower = stats.t.sf((diff + margin) / se, df)   # H0: diff <= -margin
    p_upper = stats.t.cdf((diff - margin) / se, df)  # H0: diff >= +margin
    half = stats.t.ppf(1 - alpha, df) * se
    return {"diff": diff, "ci90": (diff - half, diff + half), "p_lower": float(p_lower),
            "p_upper": float(p_upper), "p_tost": float(max(p_lower, p_upper)),
            "equivalent": bool(max(p_lower, p_upper) < alpha), "df": df}


def bootstrap_ci(candidate: np.ndarray, reference: np.ndarray, reps: int = 20000,
                 seed: int = 0) -> tuple[float, float]:
    """95 % percentile CI of mean(candidate) - mean(reference), each group resampled on its
    own (a stratified bootstrap over the two groups)."""
    rng = np.random.default_rng(seed)
    a = rng.choice(candidate, (reps, len(candidate))).mean(1)
    b = rng.choice(reference, (reps, len(reference))).mean(1)
    low, high = np.percentile(a - b, [2.5, 97.5])
    return float(low), float(high)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=Path, required=True)
    parser.add_argument("--candidate", type=Path, required=True)
    parser.add_argument("--env", required=True)
    parser.add_argument("--margin", type=float, required=True)
    parser.add_argument("--alpha", type=float, default=0.05)
    args = parser.parse_args()
    reference, candidate = scores(args.reference, args.env), scores(args.candidate, args.env)
    print(f"{args.env}: candidate - reference, normalised final score, margin "
          f"+-{args.margin}, alpha {args.alpha}")
    print(f"{'method':10} {'n':>7} {'reference':>10} {'candidate':>10} {'diff':>8} "
          f"{'90% CI (Welch)':>18} {'95% CI (boot)':>18} {'p TOST':>8} equivalent")
    for method in sorted(reference):
        if method not in candidate:
            continue
        r, c = reference[method], candidate[method]
        result = tost(c, r, args.margin, args.alpha)
        boot = bootstrap_ci(c, r)
        print(f"{method:10} {len(r):>3}/{len(c):<3} {r.mean():10.3f} {c.mean():10.3f} "
              f"{result['diff']:+8.3f} [{result['ci90'][0]:+.3f}, {result['ci90'][1]:+.3f}]"
              f"   [{boot[0]:+.3f}, {boot[1]:+.3f}] {result['p_tost']:8.4f} "
              f"{'yes' if result['equivalent'] else 'no'}")


if __name__ == "__main__":
    main()
