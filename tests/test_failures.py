"""The failure classes read from traces, on constructed traces (pih.study.failures), and on a
real evaluation whose failures are known by construction."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pih.study.failures import FAILURE_MODES, FailureThresholds, count_modes, failure_mode

T = FailureThresholds()


def _episode(outcome: str, steps: int, *, contact_from: int | None = 2, depth: list[float] | None = None,
             lateral: list[float] | None = None, force: list[float] | None = None,
             pressing: float = 0.0, stop: bool = False) -> dict:
    """A record with a constructed trace of ``steps`` steps (mm, N); ``pressing``: set-point below
    the tip at the end (mm)."""
    rows = steps + 1
    contact = [0] * rows if contact_from is None else [int(t >= contact_from) for t in range(rows)]
    tip = np.zeros((rows, 3))
    setpoint = tip.copy()
    setpoint[-1, 2] -= pressing
    return {"episode": 0, "outcome": outcome, "protective_stop": stop, "trace": {
        "contact": contact, "depth": depth or [0.0] * rows, "lateral_error": lateral or [1.0] * rows,
        "contact_force": force or [0.0] * rows, "tip": tip.tolist(), "setpoint": setpoint.tolist()}}


def test_full_insertions_are_not_failures() -> None:
    assert failure_mode({"outcome": "full"}) == "full"


def test_never_touching_is_stalled() -> None:
    assert failure_mode(_episode("no_contact", 150, contact_from=None)) == "stalled"


@pytest.mark.parametrize(("stop_after", "mode"), [(T.landing_steps, "landing_impact"), (T.landing_steps + 1, "pushed_misaligned")])
def test_a_stop_within_a_few_steps_of_landing_is_a_landing_impact(stop_after: int, mode: str) -> None:
    e = _episode("force_abort", 5 + stop_after, contact_from=5, stop=True, lateral=[3.0] * (6 + stop_after),
                 pressing=9.0)
    assert failure_mode(e) == mode


def test_entered_against_the_wall_with_force_rising_is_jammed() -> None:
    depth = [0, 0, 0, 1.5, 3.0, 3.9, 3.9, 3.9]
    force = [0, 0, 3, 3, 5, 20, 35, 51]
    e = _episode("force_abort", 7, depth=depth, lateral=[5, 3, 1, 0.34, 0.35, 0.35, 0.35, 0.35], force=force, stop=True)
    assert failure_mode(e) == "jammed"


def test_entered_near_the_axis_and_stuck_is_partial() -> None:
    depth = [0, 0, 0, 1.5, 3.0, 3.2, 3.2, 3.2]
    e = _episode("partial", 7, depth=depth, lateral=[5, 3, 1, 0.1, 0.1, 0.1, 0.1, 0.1], force=[0, 0, 3, 3, 3, 3, 3, 3])
    assert failure_mode(e) == "partial"
    on_wall_but_force_steady = _episode("partial", 7, depth=depth, lateral=[0.35] * 8, force=[3.0] * 8)
    assert failure_mode(on_wall_but_force_steady) == "partial"


def test_sliding_away_in_contact_is_drifted() -> None:
    lateral = [10, 6, 2.0, 3.0, 5.0, 8.0, 12.0]
    assert failure_mode(_episode("touch", 6, lateral=lateral)) == "drifted"
    just_under = [10, 6, 2.0, 2.5, 3.0, 3.5, 3.9]  # grew by 1.9 mm < T.drift
    assert failure_mode(_episode("touch", 6, lateral=just_under)) == "stalled"


def test_pressing_down_off_axis_on_the_surface_is_pushed_misaligned() -> None:
    e = _episode("force_abort", 20, lateral=[0.8] * 21, pressing=9.5, stop=True)
    assert failure_mode(e) == "pushed_misaligned"
    within_gap = _episode("touch", 20, lateral=[0.3] * 21, pressing=9.5)  # off by less than the gap: not misaligned
    assert failure_mode(within_gap) == "stalled"
    resting = _episode("touch", 20, lateral=[0.8] * 21, pressing=0.5)  # not pressing
    assert failure_mode(resting) == "stalled"


def test_a_failure_without_a_trace_is_an_error_and_counted_as_untraced() -> None:
    with pytest.raises(ValueError, match="has no trace"):
        failure_mode({"episode": 3, "outcome": "touch"})
    counts = count_modes([{"outcome": "touch"}, {"outcome": "full"}, _episode("no_contact", 9, contact_from=None)])
    assert counts == {**{m: 0 for m in FAILURE_MODES}, "stalled": 1, "untraced": 1}


def test_real_pushes_off_axis_are_classified_as_pushed_misaligned() -> None:
    """A policy that presses straight down from the start square's corners (far off the axis)
    trips the stop on the surface: every failure is ``pushed_misaligned``."""
    from pih.evaluate import EvalSettings, StatelessPolicy, run_chunk

    from pih.envs.peg_in_hole import EnvConfig

    settings = EvalSettings(episodes=2, hole="fixed", seed=0, batch=2, max_steps=40, peg_offset=(0.015, 0.015),
                            trace="all")
    down = StatelessPolicy(lambda obs: np.tile([0.0, 0.0, -0.002], (len(obs["ee"]), 1)), keys=("ft", "ee"))
    records = [r.to_dict() for r in run_chunk(down, EnvConfig(), [0, 1], settings)]
    assert [r["outcome"] for r in records] == ["force_abort", "force_abort"]
    assert [failure_mode(r) for r in records] == ["pushed_misaligned", "pushed_misaligned"]


# ------------------------------------------------------------------ each clause of the docstring, at its edges
ENTERED = [0, 0, 0, 1.5, 3.0, 3.9, 3.9, 3.9]
"""Depth (mm) of a 7-step episode that entered the hole and stopped short of full depth."""


def test_jammed_needs_no_stop_when_the_force_rises_against_the_wall() -> None:
    """At the step limit (no stop), on the wall, force rising over the last window: jammed (a
    classifier that asks for the stop alone calls it partial)."""
    e = _episode("partial", 7, depth=ENTERED, lateral=[5, 3, 1, 0.3, 0.3, 0.3, 0.3, 0.3],
                 force=[0, 0, 3, 3, 5, 10, 15, 20])
    assert failure_mode(e) == "jammed"


def test_jammed_needs_the_tip_against_the_wall() -> None:
    """The stop tripped with the force rising, but near the axis: partial, not jammed."""
    e = _episode("force_abort", 7, depth=ENTERED, lateral=[5, 3, 1, 0.1, 0.1, 0.1, 0.1, 0.1],
                 force=[0, 0, 3, 3, 5, 20, 35, 51], stop=True)
    assert failure_mode(e) == "partial"


def test_at_least_a_quarter_millimetre_off_the_axis_is_against_the_wall() -> None:
    """The README's jammed: tip at least 0.25 mm off the axis; 0.24 mm is near it (partial)."""
    for lateral, mode in ((0.25, "jammed"), (0.24, "partial")):
        e = _episode("force_abort", 7, depth=ENTERED, lateral=[5, 3, 1] + [lateral] * 5,
                     force=[0, 0, 3, 3, 5, 20, 35, 51], stop=True)
        assert failure_mode(e) == mode, lateral


def test_a_force_that_rose_before_the_last_window_is_not_rising() -> None:
    """Force judged over the last ``window`` steps only: risen early, then steady, at the step limit."""
    e = _episode("partial", 7, depth=ENTERED, lateral=[0.35] * 8, force=[0, 0, 3, 10, 20, 20, 20, 20])
    assert failure_mode(e) == "partial"


def test_entered_is_deeper_than_entry_depth_at_any_step() -> None:
    """A peg that went 2 mm in and came back up entered; one that reached exactly the entry depth
    (1 mm, the outcome's) or half of it did not (then it is judged on the surface: pushed)."""
    back_up = _episode("touch", 7, depth=[0, 0, 0, 1.5, 2.0, 0.5, 0.2, 0.2], lateral=[0.1] * 8, force=[3.0] * 8)
    assert failure_mode(back_up) == "partial"
    assert T.entry_depth == 1.0
    for peak in (T.entry_depth, 0.5):
        e = _episode("force_abort", 7, depth=[0, 0, 0, peak, peak, peak, peak, peak], lateral=[0.8] * 8,
                     pressing=9.5, stop=True)
        assert failure_mode(e) == "pushed_misaligned", peak


def test_drifting_needs_the_error_to_double_too() -> None:
    """Grown by 2.5 mm (over ``drift``) but from 3.0 to 5.5 mm (under twice): not drifted."""
    assert failure_mode(_episode("touch", 6, lateral=[10, 6, 3.0, 3.5, 4.5, 5.0, 5.5])) == "stalled"


def test_misaligned_is_more_than_half_the_clearance_and_pressing_at_least_blocked() -> None:
    """Half the 0.7 mm clearance is 0.35 mm: 0.5 mm off the axis pressing is pushed_misaligned,
    exactly 0.35 mm is not; a set-point exactly ``blocked`` (1 mm) below the tip presses."""
    assert T.half_clearance == pytest.approx(0.35)
    assert failure_mode(_episode("touch", 20, lateral=[0.5] * 21, pressing=9.5)) == "pushed_misaligned"
    assert failure_mode(_episode("touch", 20, lateral=[T.half_clearance] * 21, pressing=9.5)) == "stalled"
    assert failure_mode(_episode("touch", 20, lateral=[0.8] * 21, pressing=T.blocked)) == "pushed_misaligned"


def test_a_landing_impact_needs_the_stop() -> None:
    """A short episode (a small step limit) that ended soon after touching, without a stop, is no
    landing impact; a record without ``protective_stop`` reads the stop from a force_abort outcome."""
    assert failure_mode(_episode("touch", 4, contact_from=2)) == "stalled"
    e = _episode("force_abort", 6, contact_from=5, stop=True)
    del e["protective_stop"]
    assert failure_mode(e) == "landing_impact"


def test_a_peg_that_entered_before_it_first_touched_is_judged_inside_the_hole() -> None:
    """Dropped in clean, first touch the wall 2.9 mm down, stop 3 steps later: it never hit the
    platform, so no landing impact; against the wall it jammed, near the axis it is partial."""
    depth = [0.0] * 11 + [0.8, 2.9, 4.3, 5.5, 6.3]
    force = [0.0] * 11 + [6, 14, 25, 36, 48]
    for lateral, mode in ((0.36, "jammed"), (0.1, "partial")):
        e = _episode("force_abort", 15, contact_from=12, depth=depth, lateral=[5.0] * 11 + [lateral] * 5, force=force,
                     stop=True)
        assert failure_mode(e) == mode, lateral


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(st.integers(1, 10), st.sampled_from(["partial", "touch", "force_abort", "no_contact"]),
       st.sampled_from([None, False, True]), st.data())
def test_any_failed_trace_gets_one_documented_class(steps: int, outcome: str, stop: bool | None,
                                                    data: st.DataObject) -> None:
    """Whatever a failed episode's trace holds (any lengths in mm, forces in N, contacts; the stop
    flag present or not), failure_mode returns one of FAILURE_MODES and never raises."""
    def column(values: st.SearchStrategy) -> list:
        return data.draw(st.lists(values, min_size=steps, max_size=steps))

    mm = st.floats(-50.0, 50.0)
    trace = {"contact": column(st.integers(0, 1)), "depth": column(mm), "lateral_error": column(st.floats(0.0, 50.0)),
             "contact_force": column(st.floats(0.0, 200.0)), "tip": column(st.tuples(mm, mm, mm)),
             "setpoint": column(st.tuples(mm, mm, mm))}
    episode = {"episode": 0, "outcome": outcome, "trace": trace}
    if stop is not None:
        episode["protective_stop"] = stop
    assert failure_mode(episode) in FAILURE_MODES


def test_real_push_against_the_wall_after_a_clean_entry_is_jammed() -> None:
    """A policy that lowers a centred peg into the hole untouched, then pushes it sideways (2 mm a
    step) against the wall, trips the stop a few steps after the first contact: jammed."""
    from pih.evaluate import EvalSettings, StatelessPolicy, run_chunk
    from pih.sim.scene import SceneConfig

    from pih.envs.peg_in_hole import EnvConfig

    rim = SceneConfig().platform_height

    def push_when_in(obs: dict) -> np.ndarray:
        action = np.tile([0.0, 0.0, -0.002], (len(obs["ee"]), 1))
        action[obs["ee"][:, 2] < rim - 0.001, 0] = 0.002
        return action

    settings = EvalSettings(episodes=1, hole="fixed", seed=0, batch=1, max_steps=40, peg_offset=(0.0, 0.0), trace="all")
    record = run_chunk(StatelessPolicy(push_when_in, keys=("ft", "ee")), EnvConfig(), [0], settings)[0].to_dict()
    trace = record["trace"]
    first = trace["contact"].index(1)
    assert record["protective_stop"] and record["paper_outcome"] == "partial"
    assert trace["depth"][first] > T.entry_depth and record["steps"] - first <= T.landing_steps  # the case in point
    assert trace["lateral_error"][-1] >= T.jam_lateral
    assert failure_mode(record) == "jammed"
