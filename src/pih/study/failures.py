"""Why an insertion failed, read from its per-step trace (``pih eval --trace``).

A pure function of one episode record with a trace (:data:`pih.evaluate.TRACE_COLUMNS`: lengths
in mm, forces in N, row ``t`` after step ``t``), unit-tested on constructed traces
(``tests/test_failures.py``). The classes, checked in this order (the first that fits):

- ``stalled``: never touched the platform (hovered, or never descended, until the step limit).
- ``landing_impact``: the protective stop tripped within ``landing_steps`` control steps of the
  first contact, made before the peg entered the hole (it hit the platform too fast; one already
  deeper than ``entry_depth`` when it first touched met the wall inside and is judged below).
- ``jammed``: entered the hole (deeper than ``entry_depth``), then stopped with the tip at least
  ``jam_lateral`` off the axis (against the wall: the radial gap is half the clearance) while the
  contact force rose over the last ``window`` steps, or the stop tripped, before full depth.
- ``partial``: entered and stuck otherwise (short of full depth at the step limit, the force not
  rising).
- ``drifted``: never entered; in contact, the lateral error grew: at the end it exceeds the error
  at first contact by ``drift`` and by a factor ``drift_ratio``.
- ``pushed_misaligned``: never entered; at the end the set-point sits at least ``blocked`` below
  the tip (descent blocked by the surface, the servo pressing) with the tip more than half the
  clearance off the axis.
- ``stalled`` again for the rest of the pegs that touched and never entered, neither drifting nor
  pressing down off the axis: one that hovered on the surface until the step limit, one pushed
  sideways (or up) until the stop tripped, and, under ``tilt`` and ``real``, one pressed on the
  rim while its trace read it aligned (the trace's tip is the encoders', which miss the compliant
  grip's bend, 0.5 to 1 mm there).

Full insertions are ``full``. The thresholds are :class:`FailureThresholds`; the defaults are
the scene's (0.7 mm clearance, 1 mm entry depth) and a few control steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from pih.envs.outcomes import OutcomeThresholds
from pih.sim.scene import SceneConfig

FAILURE_MODES: tuple[str, ...] = ("landing_impact", "jammed", "partial", "drifted", "pushed_misaligned", "stalled")
"""Failure classes, in the report's column order."""


@dataclass(frozen=True)
class FailureThresholds:
    """Thresholds of :func:`failure_mode` (mm, N, control steps)."""

    half_clearance: float = SceneConfig().clearance / 2 * 1000.0
    """Radial gap between peg and hole, mm (the default scene's clearance / 2)."""
    entry_depth: float = OutcomeThresholds().entry_depth * 1000.0
    """Depth below the rim inside the hole that counts as entered, mm (the outcome's)."""
    jam_lateral: float = 0.25
    """Lateral error at the end of an entered episode that puts the peg against the wall, mm."""
    landing_steps: int = 3
    """A stop within this many steps of the first contact is a landing impact."""
    window: int = 3
    """Steps over which a rising force or a stalled descent is judged."""
    blocked: float = 1.0
    """Set-point this far below the tip means the servo presses against a blocked descent, mm."""
    drift: float = 2.0
    """Growth of the lateral error while in contact that counts as drifting, mm ..."""
    drift_ratio: float = 2.0
    """... and as a factor of the error at first contact."""


def _column(trace: Mapping[str, Any], key: str) -> np.ndarray:
    return np.asarray(trace[key], dtype=float)


def failure_mode(episode: Mapping[str, Any], t: FailureThresholds = FailureThresholds()) -> str:
    """The class of one episode record (``outcome``, ``protective_stop`` and ``trace``); see the
    module docstring. :class:`ValueError` when the record has no trace."""
    if episode["outcome"] == "full":
        return "full"
    trace = episode.get("trace")
    if not trace:
        raise ValueError(f"episode {episode.get('episode')} has no trace; evaluate with trace='failures' or 'all'")
    contact = _column(trace, "contact") > 0
    if not contact.any():
        return "stalled"
    first = int(np.argmax(contact))
    last = len(contact) - 1
    stop = bool(episode.get("protective_stop", episode["outcome"] == "force_abort"))
    depth = _column(trace, "depth")
    if stop and last - first <= t.landing_steps and depth[first] <= t.entry_depth:
        return "landing_impact"
    lateral = _column(trace, "lateral_error")
    if depth.max() > t.entry_depth:
        force = _column(trace, "contact_force")
        rising = force[-1] > force[max(0, last - t.window)]
        return "jammed" if (stop or rising) and lateral[-1] >= t.jam_lateral else "partial"
    if lateral[-1] > lateral[first] + t.drift and lateral[-1] > t.drift_ratio * lateral[first]:
        return "drifted"
    pressing = _column(trace, "tip")[-1, 2] - _column(trace, "setpoint")[-1, 2]
    if pressing >= t.blocked and lateral[-1] > t.half_clearance:
        return "pushed_misaligned"
    return "stalled"


def count_modes(episodes: list[Mapping[str, Any]], t: FailureThresholds = FailureThresholds()) -> dict[str, int]:
    """Failure classes of every failed episode that kept a trace (every class a key; failures
    without a trace under ``untraced``)."""
    counts = {m: 0 for m in FAILURE_MODES}
    counts["untraced"] = 0
    for e in episodes:
        if e["outcome"] == "full":
            continue
        if not e.get("trace"):
            counts["untraced"] += 1
            continue
        counts[failure_mode(e, t)] += 1
    return counts
