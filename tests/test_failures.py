"""The failure classes read from traces, on constructed traces (pih.study.failures), and on a
real evaluation whose failures are known by construction."""

from __future__ import annotations

import numpy as np
import pytest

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
