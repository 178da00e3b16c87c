"""Outcome classification on constructed episode states: each class, its thresholds, the priorities."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads; registers the env)
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pih.envs.outcomes import (
    OUTCOMES, PAPER_GRADES, EpisodeProgress, Outcome, OutcomeThresholds, classify, is_terminal, paper_grade,
)
from pih.errors import PihError

T = OutcomeThresholds()


def test_the_five_outcomes_are_the_documented_strings() -> None:
    assert set(OUTCOMES) == {"full", "partial", "touch", "force_abort", "no_contact"}


@pytest.mark.parametrize(
    ("progress", "expected"),
    [
        (EpisodeProgress(), Outcome.NO_CONTACT),
        (EpisodeProgress(touched=True), Outcome.TOUCH),
        (EpisodeProgress(touched=True, max_depth=T.entry_depth), Outcome.TOUCH),  # at the rim, not in
        (EpisodeProgress(touched=True, max_depth=T.entry_depth + 1e-6), Outcome.PARTIAL),
        (EpisodeProgress(touched=True, max_depth=T.full_depth - 1e-6), Outcome.PARTIAL),
        (EpisodeProgress(touched=True, max_depth=T.full_depth), Outcome.FULL),
        (EpisodeProgress(touched=True, max_depth=0.014), Outcome.FULL),
        (EpisodeProgress(touched=True, peak_force=60.0, aborted=True), Outcome.FORCE_ABORT),
    ],
)
def test_each_outcome_and_its_threshold(progress: EpisodeProgress, expected: Outcome) -> None:
    assert classify(progress, T) is expected


@pytest.mark.parametrize(
    ("progress", "expected"),
    [
        # force_abort > full > partial > touch > no_contact
        (EpisodeProgress(touched=True, max_depth=0.014, aborted=True), Outcome.FORCE_ABORT),
        (EpisodeProgress(touched=True, max_depth=0.005, aborted=True), Outcome.FORCE_ABORT),
        (EpisodeProgress(aborted=True), Outcome.FORCE_ABORT),
        (EpisodeProgress(touched=False, max_depth=0.014), Outcome.FULL),
        (EpisodeProgress(touched=False, max_depth=0.005), Outcome.PARTIAL),
    ],
)
def test_priorities_when_several_apply(progress: EpisodeProgress, expected: Outcome) -> None:
    assert classify(progress, T) is expected


def test_update_folds_maxima_and_latches_contact_and_abort() -> None:
    p = EpisodeProgress()
    p = p.update(depth=0.0, force=0.0, contact=False, thresholds=T)
    assert classify(p, T) is Outcome.NO_CONTACT
    p = p.update(depth=0.0, force=3.0, contact=True, thresholds=T)
    p = p.update(depth=0.004, force=2.0, contact=False, thresholds=T)  # contact and depth are latched
    assert (p.touched, p.max_depth, p.peak_force) == (True, 0.004, 3.0)
    assert classify(p, T) is Outcome.PARTIAL
    p = p.update(depth=0.001, force=T.force_limit, contact=True, thresholds=T)  # at the limit: no stop
    assert not p.aborted
    p = p.update(depth=0.001, force=T.force_limit + 0.1, contact=True, thresholds=T)
    assert p.aborted and p.peak_force == T.force_limit + 0.1
    p = p.update(depth=0.0, force=0.0, contact=False, thresholds=T)
    assert classify(p, T) is Outcome.FORCE_ABORT


def test_thresholds_are_configurable() -> None:
    loose = OutcomeThresholds(full_depth=0.005, entry_depth=0.0005, force_limit=10.0)
    p = EpisodeProgress(touched=True, max_depth=0.006)
    assert classify(p, T) is Outcome.PARTIAL
    assert classify(p, loose) is Outcome.FULL
    assert EpisodeProgress().update(0.0, 11.0, True, loose).aborted
    assert not EpisodeProgress().update(0.0, 11.0, True, T).aborted


def test_only_full_and_force_abort_end_an_episode() -> None:
    assert {o.value for o in Outcome if is_terminal(o)} == {"full", "force_abort"}


@pytest.mark.parametrize(
    "kwargs",
    [
        {"entry_depth": 0.0},
        {"entry_depth": 0.02},  # above full_depth
        {"full_depth": float("nan")},
        {"force_limit": 0.0},
        {"force_limit": -5.0},
        {"force_limit": float("nan")},
        {"full_depth": float("inf")},
    ],
)
def test_invalid_thresholds_raise_pih_error(kwargs: dict) -> None:
    with pytest.raises(PihError, match="invalid outcome setting"):
        OutcomeThresholds(**kwargs)


# ------------------------------------------------------------------ time order within a period
def _fold(*windows: tuple[float, float]) -> EpisodeProgress:
    """Fold (depth m, force N) windows in the given (time) order, in contact."""
    p = EpisodeProgress()
    for depth, force in windows:
        p = p.update(depth=depth, force=force, contact=True, thresholds=T)
    return p


def test_full_depth_before_the_stop_trips_is_full() -> None:
    p = _fold((0.008, 20.0), (T.full_depth, 30.0), (T.full_depth + 0.001, T.force_limit + 20.0))
    assert classify(p, T) is Outcome.FULL and not p.aborted and paper_grade(p, T) == "full"
    assert p.peak_force == 30.0  # the window after the end is not folded in


def test_the_stop_tripping_before_full_depth_is_force_abort() -> None:
    p = _fold((0.008, 20.0), (0.010, T.force_limit + 5.0), (T.full_depth + 0.001, 10.0))
    assert classify(p, T) is Outcome.FORCE_ABORT and p.aborted
    assert p.max_depth == 0.010  # nothing after the stop counts


def test_full_depth_in_the_window_that_trips_the_stop_is_full() -> None:
    p = _fold((0.008, 20.0), (T.full_depth, T.force_limit + 5.0))
    assert classify(p, T) is Outcome.FULL and not p.aborted


# ------------------------------------------------------------------ the paper's grades
@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(st.lists(st.tuples(st.floats(-0.005, 0.02), st.floats(0.0, 80.0), st.booleans()), max_size=25))
def test_the_first_terminal_event_decides_any_sequence_of_windows(windows: list[tuple[float, float, bool]]) -> None:
    """Folding any windows (end depth m, mean force N, contact): the outcome is the first window's
    whose depth so far reaches full_depth (full, even if it also trips the stop) or whose force
    passes force_limit (force_abort); nothing after it counts; with neither, where the peg got."""
    progress = EpisodeProgress()
    for depth, force, contact in windows:
        progress = progress.update(depth, force, contact, T)
    deepest, touched, want = 0.0, False, None
    for depth, force, contact in windows:
        deepest, touched = max(deepest, depth), touched or contact
        if deepest >= T.full_depth or force > T.force_limit:
            want = Outcome.FULL if deepest >= T.full_depth else Outcome.FORCE_ABORT
            break
    if want is None:
        want = Outcome.PARTIAL if deepest > T.entry_depth else Outcome.TOUCH if touched else Outcome.NO_CONTACT
    assert classify(progress, T) is want
    assert (progress.max_depth, progress.touched) == (deepest, touched)


def test_paper_grades_are_the_papers_classes() -> None:
    assert PAPER_GRADES == ("full", "partial", "touch", "no_contact")


@pytest.mark.parametrize(
    ("progress", "grade", "stop"),
    [
        (EpisodeProgress(touched=True, max_depth=T.full_depth), "full", False),
        (EpisodeProgress(touched=True, max_depth=0.004), "partial", False),  # entered, stuck
        (EpisodeProgress(touched=True, max_depth=0.004, aborted=True), "partial", True),  # entered, then stopped
        (EpisodeProgress(touched=True, max_depth=T.entry_depth, aborted=True), "touch", True),  # stopped on the rim
        (EpisodeProgress(touched=True), "touch", False),
        (EpisodeProgress(), "no_contact", False),
    ],
)
def test_paper_grade_counts_where_the_peg_got_and_flags_the_stop(progress: EpisodeProgress, grade: str,
                                                                  stop: bool) -> None:
    assert paper_grade(progress, T) == grade
    assert progress.aborted is stop
    if stop:
        assert classify(progress, T) is Outcome.FORCE_ABORT
