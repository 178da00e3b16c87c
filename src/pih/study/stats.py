"""The study's statistics in one place: intervals of rates and of paired differences, verdicts.

Pure functions on arrays of 0/1 outcomes, unit-tested on constructed outcomes
(``tests/test_stats.py``) and called by the report; no plotting, no files.

Pairing. Every network of a study faces the same initial conditions: episode ``i`` of every
evaluation starts from the same peg offset relative to the hole (and, under ``random``, the same
hole), so two networks' results at episode ``i`` are a pair. A comparison's outcomes are arrays
``(S, N)``: training seed ``s`` by initial condition ``i``, 1 for a full insertion. A pooled
comparison stacks several matched pairs of networks (for example the seven controllers at K = 2
against the same seven at K = 1) as ``(P, S, N)``.

Effect: the mean paired difference ``a - b`` in full-insertion points (percent), over pairs, seeds
and initial conditions.

Interval: a two-way cluster bootstrap (:func:`paired_bootstrap`) of the crossed design: every
seed faces the same initial conditions, so a condition that one side fails under every seed is one
condition, not S independent ones. Resample the training seeds with replacement and, apart from
them, the initial conditions with replacement; a resample's mean difference is the mean of the
drawn seeds' mean differences plus the mean of the drawn conditions' mean differences (over every
seed and pair), less the overall mean; the 2.5 and 97.5 percentiles of :data:`RESAMPLES` such
means, kept within the possible -100 to +100 points (a resample of few seeds and conditions can
add up past them). Resampling whole seeds puts the seed-to-seed variation of training in the
interval (with one seed it reduces to a bootstrap over initial conditions); resampling an initial
condition for all seeds and pairs at once keeps both its correlation across seeds and the one
between the pairs of a pooled comparison. The resampling stream is seeded, so a report is
reproducible.

Exact test beside it: McNemar's exact test (:func:`mcnemar_exact`) on the discordant (seed,
initial condition, pair) cells, a two-sided binomial test with p = 1/2; it treats cells as
independent, so it ignores seed clustering and is the less conservative of the two.

Verdict (:func:`verdict`): ``supported`` when the interval lies entirely on the side the paper
claims, ``contradicted`` when it lies entirely on the other, ``undecided`` when it contains 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Z95 = 1.959963984540054
"""Standard normal quantile of 0.975."""
RESAMPLES = 10_000
"""Bootstrap resamples per interval."""
BOOTSTRAP_SEED = 20201013
"""Seed of the bootstrap's resampling stream (a report is reproducible)."""
VERDICTS: tuple[str, ...] = ("supported", "contradicted", "undecided")


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of a binomial proportion, as fractions in [0, 1].

    ``n = 0`` gives ``(0, 1)`` (nothing is known).
    """
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n], got {successes} of {n}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # at 0 or n successes the exact bound is 0 or 1; floating point lands a few ulp inside it
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


@dataclass(frozen=True)
class PairedEffect:
    """A paired difference ``a - b`` in full-insertion points with its 95 % bootstrap interval."""

    effect: float
    """Mean paired difference, percentage points."""
    low: float
    high: float
    pairs: int
    """Matched network pairs pooled (P)."""
    seeds: int
    initial_conditions: int
    a_full: float
    """Full-insertion % of side a (pooled)."""
    b_full: float
    a_only: int
    """Cells where a inserted and b did not (McNemar's discordant counts)."""
    b_only: int
    p_exact: float
    """Two-sided McNemar exact p-value."""

    @property
    def n(self) -> int:
        """Paired cells: pairs x seeds x initial conditions."""
        return self.pairs * self.seeds * self.initial_conditions

    def to_dict(self) -> dict:
        """JSON-ready dict: the effect and ``ci95`` (points), the counts, McNemar's p, and the names
        of the interval and the test."""
        return {"effect": self.effect, "ci95": [self.low, self.high], "pairs": self.pairs, "seeds": self.seeds,
                "initial_conditions": self.initial_conditions, "n": self.n, "a_full": self.a_full,
                "b_full": self.b_full, "a_only": self.a_only, "b_only": self.b_only, "p_exact": self.p_exact,
                "interval": "two-way cluster bootstrap (seeds; initial conditions shared by the seeds), "
                            f"percentile, {RESAMPLES} resamples", "exact_test": "McNemar exact, two-sided"}


def _as_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` as float arrays ``(P, S, N)`` of 0/1 (a single pair may be ``(S, N)``)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim == 2:
        a, b = a[None], b[None]
    if a.shape != b.shape or a.ndim != 3 or 0 in a.shape:
        raise ValueError(f"paired outcomes must have one non-empty shape (P, S, N), got {a.shape} and {b.shape}")
    if not (np.isin(a, (0.0, 1.0)).all() and np.isin(b, (0.0, 1.0)).all()):
        raise ValueError("paired outcomes must be 0 or 1")
    return a, b


def paired_bootstrap(a: np.ndarray, b: np.ndarray, resamples: int = RESAMPLES,
                     seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """Mean paired difference ``a - b`` (points) and its 95 % two-way (seed, initial condition) bootstrap interval.

    ``a``, ``b``: 0/1 outcomes ``(P, S, N)`` or ``(S, N)`` (pairs, training seeds, initial
    conditions); see the module docstring for the resampling.
    """
    a, b = _as_pairs(a, b)
    diff = (a - b).mean(axis=0)  # (S, N): the pairs' mean difference in each cell
    pairs, s, n = a.shape
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, s, size=(resamples, s))
    conditions = rng.integers(0, n, size=(resamples, n))  # one draw for every seed: they share the conditions
    by_seed, by_condition = diff.mean(axis=1), diff.mean(axis=0)
    seed_shift = by_seed - by_seed.mean()  # exactly 0 with one seed: the conditions' bootstrap alone, bit for bit
    means = by_condition[conditions].mean(axis=1) + seed_shift[seeds].mean(axis=1)
    # each mean is a multiple of 1 / (P N S^2); one a few ulp off 0 is 0, so the verdict reads its true sign
    means[np.abs(means) < 0.5 / (pairs * n * s * s)] = 0.0
    low, high = np.clip(np.percentile(means, [2.5, 97.5]), -1.0, 1.0)  # a difference of two rates: within +-100
    return 100.0 * float(diff.mean()), 100.0 * float(low), 100.0 * float(high)


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value for ``a_only`` and ``b_only`` discordant pairs."""
    k, m = min(a_only, b_only), a_only + b_only
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(k + 1))  # exact integers: 2.0 ** m overflows past m = 1023
    return min(1.0, 2 * tail / (1 << m))


def paired_effect(a: np.ndarray, b: np.ndarray, resamples: int = RESAMPLES) -> PairedEffect:
    """Everything the report says about one paired comparison of ``a`` against ``b``: 0/1 full
    insertions ``(P, S, N)`` or ``(S, N)`` as :func:`paired_bootstrap` takes them; the effect and
    its interval in points, McNemar's discordant counts and exact p."""
    a, b = _as_pairs(a, b)
    effect, low, high = paired_bootstrap(a, b, resamples)
    a_only, b_only = int(((a == 1) & (b == 0)).sum()), int(((a == 0) & (b == 1)).sum())
    p, s, n = a.shape
    return PairedEffect(effect, low, high, p, s, n, 100.0 * float(a.mean()), 100.0 * float(b.mean()),
                        a_only, b_only, mcnemar_exact(a_only, b_only))


def verdict(effect: PairedEffect, claimed_sign: int = 1) -> str:
    """``supported``, ``contradicted`` or ``undecided`` for a claim that ``a - b`` has the sign
    ``claimed_sign`` (+1: a is better), from where the 95 % interval lies."""
    if claimed_sign not in (1, -1):
        raise ValueError("claimed_sign must be +1 or -1")
    low, high = sorted((claimed_sign * effect.low, claimed_sign * effect.high))
    if low > 0:
        return "supported"
    if high < 0:
        return "contradicted"
    return "undecided"


def seed_mean_std(rates: list[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation of per-seed rates (std None below two seeds)."""
    if not rates:
        return None, None
    mean = sum(rates) / len(rates)
    if len(rates) < 2:
        return mean, None
    return mean, math.sqrt(sum((x - mean) ** 2 for x in rates) / (len(rates) - 1))
