"""The study's statistics on constructed outcomes: paired effects, their intervals, the exact
test and the verdicts (pih.study.stats), and the paper's questions built on them (pih.study.questions)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pih.study import stats
from pih.study.questions import Question, Side, answer, confounder_questions, paper_questions


def _outcomes(rate: float, shape: tuple[int, ...], seed: int) -> np.ndarray:
    return (np.random.default_rng(seed).random(shape) < rate).astype(float)


# ------------------------------------------------------------------ effects and intervals
def test_identical_sides_have_zero_effect_and_an_interval_of_zero() -> None:
    a = _outcomes(0.6, (3, 50), 0)
    e = stats.paired_effect(a, a.copy(), resamples=500)
    assert (e.effect, e.low, e.high, e.a_only, e.b_only, e.p_exact) == (0.0, 0.0, 0.0, 0, 0, 1.0)
    assert stats.verdict(e) == "undecided"


def test_effect_is_the_mean_paired_difference_in_points() -> None:
    a = np.zeros((2, 10))
    b = np.zeros((2, 10))
    a[:, :6] = 1  # a inserts 60 %, b inserts 30 %, b's successes inside a's
    b[:, :3] = 1
    e = stats.paired_effect(a, b, resamples=500)
    assert e.effect == pytest.approx(30.0) and (e.a_full, e.b_full) == (60.0, 30.0)
    assert (e.a_only, e.b_only, e.n) == (6, 0, 20)
    assert e.p_exact == pytest.approx(2 * 0.5 ** 6)


def test_a_large_consistent_effect_is_supported_and_its_mirror_contradicted() -> None:
    a, b = _outcomes(0.9, (3, 50), 1), _outcomes(0.3, (3, 50), 2)
    e = stats.paired_effect(a, b, resamples=2000)
    assert 0 < e.low < e.effect < e.high
    assert stats.verdict(e, +1) == "supported" and stats.verdict(e, -1) == "contradicted"
    mirror = stats.paired_effect(b, a, resamples=2000)
    assert mirror.effect == pytest.approx(-e.effect) and stats.verdict(mirror, +1) == "contradicted"


def test_a_small_effect_on_few_trials_is_undecided() -> None:
    a, b = np.zeros((1, 20)), np.zeros((1, 20))
    a[0, :11], b[0, :10] = 1, 1
    assert stats.verdict(stats.paired_effect(a, b, resamples=2000)) == "undecided"


def test_interval_covers_the_true_difference_about_95_percent_of_the_time() -> None:
    """Coverage on simulated studies: 3 seeds x 50 conditions, true rates 0.7 against 0.5."""
    hits, trials = 0, 120
    for t in range(trials):
        rng = np.random.default_rng(100 + t)
        a, b = (rng.random((3, 50)) < 0.7).astype(float), (rng.random((3, 50)) < 0.5).astype(float)
        e = stats.paired_effect(a, b, resamples=1000)
        hits += e.low <= 20.0 <= e.high
    assert 0.85 <= hits / trials <= 0.995


def test_the_interval_is_the_2_5_and_97_5_percentiles_of_the_two_way_resamples() -> None:
    """The bootstrap written out by hand for one small study: seeds drawn with replacement, then
    initial conditions with replacement, one draw for every seed, from the documented stream; a
    resample is the drawn seeds' mean plus the drawn conditions' mean, less the overall mean."""
    a, b = _outcomes(0.7, (3, 12), 3), _outcomes(0.4, (3, 12), 4)
    resamples = 400
    rng = np.random.default_rng(stats.BOOTSTRAP_SEED)
    seeds = rng.integers(0, 3, size=(resamples, 3))
    conditions = rng.integers(0, 12, size=(resamples, 12))
    diff = a - b
    means = np.array([np.mean([diff[j].mean() for j in seeds[r]]) + np.mean([diff[:, i].mean() for i in conditions[r]])
                      - diff.mean() for r in range(resamples)])
    effect, low, high = stats.paired_bootstrap(a, b, resamples)
    assert effect == pytest.approx(100.0 * diff.mean())
    assert (low, high) == pytest.approx(tuple(100.0 * np.percentile(means, [2.5, 97.5])))


def test_with_one_seed_the_interval_is_the_bootstrap_over_conditions_to_the_last_bit() -> None:
    """One training seed (`paper`): the interval is the percentile bootstrap over the initial
    conditions from the documented stream, bit for bit, so the printed digits are the ones it gives
    (README: the `paper` tables are unchanged by the two-way bootstrap), not off by a last-ulp tie."""
    a, b = _outcomes(0.6, (4, 1, 20), 11), _outcomes(0.4, (4, 1, 20), 12)
    resamples = 400
    rng = np.random.default_rng(stats.BOOTSTRAP_SEED)
    rng.integers(0, 1, size=(resamples, 1))  # the seed draw: every resample takes the one seed
    conditions = rng.integers(0, 20, size=(resamples, 20))
    means = (a - b).mean(axis=0)[0][conditions].mean(axis=1)
    expected = tuple(100.0 * float(x) for x in np.percentile(means, [2.5, 97.5]))
    _, low, high = stats.paired_bootstrap(a, b, resamples)
    assert (low, high) == expected
    assert f"{low:+.1f} {high:+.1f}" == f"{expected[0]:+.1f} {expected[1]:+.1f}"


def test_pooled_pairs_are_resampled_together_by_initial_condition() -> None:
    """The pairs of a pooled question share the study's initial conditions: one draw takes a
    condition for every pair at once. P copies of one pair therefore give that pair's interval,
    not the narrower one of P times as many independent conditions."""
    a, b = _outcomes(0.7, (2, 20), 5), _outcomes(0.4, (2, 20), 6)
    one = stats.paired_effect(a[None], b[None], resamples=2000)
    pooled = stats.paired_effect(np.stack([a] * 4), np.stack([b] * 4), resamples=2000)
    assert (pooled.effect, pooled.low, pooled.high) == pytest.approx((one.effect, one.low, one.high))
    apart = stats.paired_effect(np.concatenate([a] * 4, axis=1), np.concatenate([b] * 4, axis=1), resamples=2000)
    assert apart.high - apart.low < 0.7 * (one.high - one.low)  # what treating them as independent would claim


def test_seeds_that_repeat_one_seed_do_not_narrow_the_interval() -> None:
    """Every seed faces the same initial conditions: three seeds with one seed's outcomes carry that
    seed's information only, so their interval is the one-seed interval (a bootstrap over the
    conditions), not the one of 3 x N independent conditions (about 1/sqrt(3) as wide)."""
    a, b = _outcomes(0.7, (1, 50), 7), _outcomes(0.4, (1, 50), 8)
    one = stats.paired_effect(a, b, resamples=4000)
    copies = stats.paired_effect(np.tile(a, (3, 1)), np.tile(b, (3, 1)), resamples=4000)
    assert copies.effect == pytest.approx(one.effect)
    assert copies.high - copies.low == pytest.approx(one.high - one.low, rel=0.1)
    apart = stats.paired_effect(a.reshape(1, 50).repeat(3, axis=0).reshape(1, 150), np.tile(b, 3), resamples=4000)
    assert apart.high - apart.low < 0.7 * (copies.high - copies.low)  # what counting them as 150 would claim


def test_interval_covers_a_per_condition_effect_that_every_seed_shares() -> None:
    """Coverage when outcomes are decided by the initial condition (as for the vision-only rows,
    whose seeds agree on 94 % of them): each condition is, for all 3 seeds alike, a-only with
    probability 0.3, b-only 0.2, else a tie, so the true effect is 30 - 20 = 10 points."""
    hits, trials = 0, 150
    for t in range(trials):
        kind = np.random.default_rng(300 + t).choice(3, size=50, p=[0.3, 0.2, 0.5])  # a only, b only, tie
        a, b = np.tile((kind == 0).astype(float), (3, 1)), np.tile((kind == 1).astype(float), (3, 1))
        e = stats.paired_effect(a, b, resamples=1000)
        hits += e.low <= 10.0 <= e.high
    assert hits / trials >= 0.88  # nominal 95 %; conditions drawn per seed, as if independent, cover about 75 %


def test_seed_variation_widens_the_interval() -> None:
    """Seeds that disagree (one network much better than the others) widen the two-way interval
    beyond the one of seeds that agree, at the same mean effect."""
    n = 60
    agree_a = np.tile((np.arange(n) < 42).astype(float), (3, 1))  # 70 % every seed
    spread_a = np.stack([(np.arange(n) < m).astype(float) for m in (18, 48, 60)])  # 30 / 80 / 100 %
    b = np.tile((np.arange(n) < 30).astype(float), (3, 1))
    narrow = stats.paired_effect(agree_a, b, resamples=2000)
    wide = stats.paired_effect(spread_a, b, resamples=2000)
    assert narrow.effect == pytest.approx(wide.effect)
    assert wide.high - wide.low > 2 * (narrow.high - narrow.low)


def test_bootstrap_is_reproducible() -> None:
    a, b = _outcomes(0.6, (3, 50), 3), _outcomes(0.5, (3, 50), 4)
    assert stats.paired_bootstrap(a, b, 800) == stats.paired_bootstrap(a, b, 800)


@pytest.mark.parametrize(("a", "b", "message"), [
    (np.zeros((2, 5)), np.zeros((2, 4)), "one non-empty shape"),
    (np.full((2, 5), 0.5), np.zeros((2, 5)), "0 or 1"),
    (np.zeros((0, 5)), np.zeros((0, 5)), "one non-empty shape"),
])
def test_bad_outcome_arrays_raise(a: np.ndarray, b: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        stats.paired_effect(a, b, resamples=10)


PROPERTY = settings(max_examples=40, deadline=None, derandomize=True, database=None)
_cells = st.tuples(st.integers(1, 3), st.integers(1, 4), st.integers(1, 8)).flatmap(
    lambda shape: st.tuples(*[hnp.arrays(np.int8, shape, elements=st.integers(0, 1))] * 2))


def _exact_bounds(a: np.ndarray, b: np.ndarray, resamples: int) -> tuple[Fraction, Fraction]:
    """The documented two-way bootstrap in exact rationals (the same stream): its 2.5 and 97.5 percentiles."""
    a, b = (x.reshape((-1, *x.shape[-2:])) for x in (a, b))
    _, s, n = a.shape
    rng = np.random.default_rng(stats.BOOTSTRAP_SEED)
    seeds, conditions = rng.integers(0, s, size=(resamples, s)), rng.integers(0, n, size=(resamples, n))
    diff = [[Fraction(int((a[:, j, i] - b[:, j, i]).sum()), len(a)) for i in range(n)] for j in range(s)]
    by_seed = [sum(row) / n for row in diff]
    by_condition = [sum(diff[j][i] for j in range(s)) / s for i in range(n)]
    overall = sum(by_seed) / s
    means = sorted(sum(by_seed[j] for j in seeds[r]) / s + sum(by_condition[i] for i in conditions[r]) / n - overall
                   for r in range(resamples))

    def percentile(q: float) -> Fraction:  # numpy's linear interpolation between order statistics
        at = Fraction(q) / 100 * (resamples - 1)
        k = math.floor(at)
        return means[k] + (at - k) * (means[min(k + 1, resamples - 1)] - means[k])

    return percentile(2.5), percentile(97.5)


@PROPERTY
@given(_cells)
@example((np.zeros((1, 4, 11), np.int8), (np.eye(4, 11, dtype=np.int8) * (np.arange(4) < 3)[:, None])[None]))
def test_the_verdict_reads_the_sign_of_the_exact_interval(ab: tuple[np.ndarray, np.ndarray]) -> None:
    """The verdict is the one the bootstrap's exact interval gives: an edge that is 0 is 0, not a
    rounding a few ulp off it (the example: an upper edge of exactly 0 read as ``contradicted``)."""
    a, b = ab
    low, high = _exact_bounds(a, b, 200)
    e = stats.paired_effect(a, b, resamples=200)
    want = "supported" if low > 0 else "contradicted" if high < 0 else "undecided"
    assert stats.verdict(e, +1) == want
    assert (e.low == 0) == (low == 0) and (e.high == 0) == (high == 0)


@PROPERTY
@given(_cells)
@example((np.ones((1, 2, 2), np.int8), np.array([[[1, 0], [0, 0]]], np.int8)))
def test_swapping_the_sides_mirrors_the_effect_and_the_interval_stays_within_100_points(
        ab: tuple[np.ndarray, np.ndarray]) -> None:
    """``b - a`` is ``a - b`` mirrored (effect, interval, discordant counts, verdict of the opposite
    claim); a difference of two rates lies within -100 to +100 points and so does its interval (the
    example: two seeds by two conditions, 75 points, whose additive resamples reach 125)."""
    a, b = ab
    e, m = stats.paired_effect(a, b, resamples=200), stats.paired_effect(b, a, resamples=200)
    assert e.effect == -m.effect and (e.a_only, e.b_only) == (m.b_only, m.a_only) and e.p_exact == m.p_exact
    assert (e.low, e.high) == pytest.approx((-m.high, -m.low), abs=1e-9)
    assert -100.0 <= e.low <= e.high <= 100.0
    assert stats.verdict(e, +1) == stats.verdict(m, -1) and stats.verdict(e, -1) == stats.verdict(m, +1)
    if (a == b).all():
        assert (e.effect, e.low, e.high) == (0.0, 0.0, 0.0)


def test_mcnemar_exact_matches_the_binomial_tail() -> None:
    assert stats.mcnemar_exact(0, 0) == 1.0
    assert stats.mcnemar_exact(5, 5) == 1.0
    assert stats.mcnemar_exact(10, 0) == pytest.approx(2 * 0.5 ** 10)
    assert stats.mcnemar_exact(8, 2) == pytest.approx(2 * sum(math.comb(10, i) for i in range(3)) / 2 ** 10)
    assert stats.mcnemar_exact(2, 8) == stats.mcnemar_exact(8, 2)
    # a study's pooled question has thousands of discordant pairs: no overflow, a tail that underflows to 0
    assert stats.mcnemar_exact(1500, 0) == 0.0 and stats.mcnemar_exact(1000, 1000) == 1.0
    assert stats.mcnemar_exact(1100, 900) == pytest.approx(1.0e-5, rel=0.5)


def test_wilson_interval_and_seed_spread() -> None:
    lo, hi = stats.wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(0.8389, abs=1e-4)
    assert stats.seed_mean_std([80.0, 90.0, 100.0]) == (90.0, pytest.approx(10.0))
    assert stats.seed_mean_std([70.0]) == (70.0, None)
    assert stats.seed_mean_std([]) == (None, None)


def test_wilson_interval_of_nothing_is_everything_and_impossible_counts_raise() -> None:
    """``n = 0`` gives ``(0, 1)``; successes outside [0, n] are a ValueError; every interval holds p."""
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    for successes, n in ((-1, 10), (11, 10)):
        with pytest.raises(ValueError, match="successes must be in"):
            stats.wilson_interval(successes, n)
    for successes in range(1, 10):
        lo, hi = stats.wilson_interval(successes, 10)
        assert 0.0 <= lo <= successes / 10 <= hi <= 1.0


def test_wilson_interval_of_none_or_all_successes_reaches_0_or_1() -> None:
    """The score interval of 0 or n successes ends exactly at 0 or 1, so it holds the observed rate
    (floating point once left (10, 10) at 0.9999999999999999 and (0, 3) at 5.6e-17)."""
    for n in range(1, 30):
        assert stats.wilson_interval(0, n)[0] == 0.0 and stats.wilson_interval(n, n)[1] == 1.0


# ------------------------------------------------------------------ the paper's questions
def _table(rates: dict[str, float], seeds: int = 3, n: int = 50):
    """Outcomes of constructed networks, paired: the same initial condition is easy or hard for all."""
    difficulty = np.random.default_rng(7).random((seeds, n))

    def outcomes(network: str, protocol: str) -> dict[int, np.ndarray]:
        key = f"{network}/{protocol}"
        if key not in rates:
            return {}
        return {s: (difficulty[s] < rates[key]).astype(float) for s in range(seeds)}
    return outcomes


def test_a_question_pairs_each_network_with_its_own_protocol_and_pools_the_pairs() -> None:
    q = next(q for q in paper_questions() if q.label.startswith("K = 2 vs K = 1"))
    assert len(q.pairs) == 7
    assert q.pairs[0][0].resolved() == ("2.1", "random") and q.pairs[1][0].resolved() == ("2.2", "fixed")
    rates = {f"{k}.{i}/{'random' if i in (1, 4, 7) else 'fixed'}": (0.9 if k == 2 else 0.5)
             for k in (1, 2) for i in range(1, 8)}
    a = answer(q, _table(rates), resamples=1000)
    assert a is not None and a.verdict == "supported" and len(a.used_pairs) == 7
    assert a.effect.effect == pytest.approx(40.0, abs=4.0) and a.effect.n == 7 * 3 * 50


def test_missing_networks_drop_out_of_a_pooled_question() -> None:
    q = next(q for q in paper_questions() if q.label.startswith("K = 2 vs K = 1"))
    a = answer(q, _table({"2.1/random": 0.2, "1.1/random": 0.8}), resamples=500)
    assert a is not None and a.used_pairs == (("2.1", "1.1"),) and a.verdict == "contradicted"
    assert answer(q, _table({}), resamples=10) is None
    record = a.to_dict()  # results.json's answer: which pairs were pooled, and how many
    assert record["network_pairs"] == [["2.1", "1.1"]] and record["pairs"] == a.effect.pairs == 1


def test_a_pooled_question_needs_the_same_training_seeds_in_every_pair() -> None:
    """Pairs evaluated on different numbers of training seeds cannot be pooled into one paired
    array: no answer rather than one over mismatched seeds; a pair whose two sides ran different
    numbers of insertions drops out."""
    q = next(q for q in paper_questions() if q.label.startswith("K = 2 vs K = 1"))
    three, one = _table({"2.1/random": 0.6, "1.1/random": 0.5}), _table({"2.4/random": 0.6, "1.4/random": 0.5}, seeds=1)

    def both(network: str, protocol: str) -> dict[int, np.ndarray]:
        return three(network, protocol) or one(network, protocol)
    assert answer(q, both, resamples=50) is None

    def short(network: str, protocol: str) -> dict[int, np.ndarray]:
        got = three(network, protocol)
        return {s: v[:40] for s, v in got.items()} if network == "1.1" else got
    assert answer(q, short, resamples=50) is None  # its only pair: 50 against 40 insertions


def test_goal_independence_pairs_the_same_network_under_both_protocols() -> None:
    q = next(q for q in paper_questions() if q.question == "goal independence")
    assert all(a.network_id == b.network_id and (a.protocol, b.protocol) == ("fixed", "random") for a, b in q.pairs)
    assert len(q.pairs) == 12


def test_confounder_questions_use_the_variant_rows_and_the_paper_rows_at_k1_for_selection() -> None:
    qs = confounder_questions(["select-1step"], ["resnet", "resnet+ft"])
    horizon = next(q for q in qs if q.question == "horizon [select-1step]" and q.label.startswith("K = 2"))
    assert [(a.network_id, b.network_id) for a, b in horizon.pairs] == [("2.1@select-1step", "1.1"),
                                                                        ("2.4@select-1step", "1.4")]
    direct = next(q for q in qs if q.question == "confounder select-1step" and q.label.startswith("x.1"))
    assert [(a.network_id, b.network_id) for a, b in direct.pairs] == [("2.1", "2.1@select-1step"),
                                                                       ("3.1", "3.1@select-1step")]
    assert Side("2.1@enc-random").resolved() == ("2.1@enc-random", "random")


def test_claims_in_the_other_direction_flip_the_verdict() -> None:
    q = Question("t", "t", "b beats a", ((Side("1.1"), Side("1.4")),), sign=-1)
    a = answer(q, _table({"1.1/random": 0.3, "1.4/random": 0.9}), resamples=1000)
    assert a is not None and a.effect.effect < 0 and a.verdict == "supported"


@pytest.mark.parametrize("low, high, plus, minus", [
    (-5.0, 5.0, "undecided", "undecided"), (2.0, 9.0, "supported", "contradicted"),
    (-9.0, -2.0, "contradicted", "supported"), (0.0, 4.0, "undecided", "undecided"),
])
def test_the_verdict_reads_where_the_interval_lies_for_either_claim(low: float, high: float, plus: str,
                                                                    minus: str) -> None:
    e = stats.PairedEffect((low + high) / 2, low, high, 1, 1, 20, 50.0, 50.0, 0, 0, 1.0)
    assert (stats.verdict(e, +1), stats.verdict(e, -1)) == (plus, minus)
    with pytest.raises(ValueError, match="claimed_sign"):
        stats.verdict(e, 0)


def test_the_papers_questions_pair_the_networks_the_paper_compares() -> None:
    """Each topic's pairs, by network ID and protocol, as the paper's Table 2 discussion makes them."""
    qs = {q.label: q for q in paper_questions()}

    def pairs(label: str) -> list[tuple[str, str]]:
        return [(a.network_id, b.network_id) for a, b in qs[label].pairs]

    raw = [(f"{k}.{r}", f"{k}.{f}") for k in (1, 2, 3) for r, f in ((2, 5), (3, 6), (4, 7))]
    assert pairs("raw (x.2, x.3, x.4) vs features (x.5, x.6, x.7), K = 1, 2, 3") == raw
    for k in (1, 2, 3):
        assert pairs(f"K = {k}") == [p for p in raw if p[0].startswith(f"{k}.")]
        assert pairs(f"{k}.4, {k}.7 vs {k}.1") == [(f"{k}.4", f"{k}.1"), (f"{k}.7", f"{k}.1")]
    assert pairs("vision + FT (x.4, x.7) vs vision only (x.1), K = 1, 2, 3") == [
        (f"{k}.{i}", f"{k}.1") for k in (1, 2, 3) for i in (4, 7)]
    assert pairs("K = 3 vs K = 2, all seven controllers") == [(f"3.{i}", f"2.{i}") for i in range(1, 8)]
    for k in (2, 3):
        assert pairs(f"K = {k} vs K = 1, all seven controllers") == [(f"{k}.{i}", f"1.{i}") for i in range(1, 8)]
        assert all(pairs(f"{k}.{i} vs 1.{i}") == [(f"{k}.{i}", f"1.{i}")] for i in range(1, 8))
    ee = [(a.resolved(), b.resolved()) for a, b in qs["ee-based networks: hole fixed vs hole random"].pairs]
    assert [a[0] for a, _ in ee] == [f"{k}.{i}" for k in (1, 2, 3) for i in (2, 3, 5, 6)]
