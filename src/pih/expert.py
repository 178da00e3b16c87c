"""The paper's automated demonstrator: approach, align, insert, with the privileged hole pose.

- ``approach``: straight down until the tip touches the platform (the tared F/T force exceeds
  ``contact_force``, or the tip reaches the rim height). The set-point is aimed ``press_depth``
  below the rim, so contact is made with a small, known force.
- ``align``: slide on the surface along the straight line to the hole centre, at most
  ``align_step`` per step, keeping the set-point ``press_depth`` below the rim so the peg stays
  in contact. The lateral command is the remaining error of the *measured* tip position, so the
  set-point integrates away friction lag. Ends when the tip is within ``align_tolerance`` of the
  centre or has dropped into the hole.
- ``insert``: straight down at ``insert_step`` per step, correcting the small lateral error.

The expert tracks its own set-point (the sum of its commands from the first observation), as a
real controller on a position-controlled arm does; when the env executes something else (noise
injection, :mod:`pih.data.noise`), :meth:`ScriptedExpert.executed` tells it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pih.envs.peg_in_hole import PHASES

_APPROACH, _ALIGN, _INSERT = PHASES


@dataclass(frozen=True)
class ExpertConfig:
    """Speeds (m per control step), contact settings (m, N) and tolerances of the expert."""

    approach_step: float = 0.002
    align_step: float = 0.0015
    insert_step: float = 0.0015
    press_depth: float = 0.0006
    """Set-point depth below the rim while on the surface, m (about 3 N with the default servo)."""
    contact_force: float = 1.0
    """Tared downward force that signals contact, N."""
    align_tolerance: float = 0.00015
    """Lateral tip-to-centre distance at which alignment is done, m (under the 0.35 mm gap)."""
    drop_depth: float = 0.0005
    """Tip depth below the rim that shows the peg has dropped into the hole, m."""


class ScriptedExpert:
    """Stateful expert; call :meth:`reset` at the start of each episode, then :meth:`act`."""

    def __init__(self, config: ExpertConfig = ExpertConfig(), max_step: float = 0.002) -> None:
        self.config = config
        self.max_step = max_step
        self.phase = _APPROACH
        self._hole = np.zeros(3)
        self._setpoint = np.zeros(3)
        self._last = np.zeros(3)
        self._tare = 0.0

    def reset(self, obs: dict, hole_position: np.ndarray) -> None:
        """Start an episode: ``hole_position`` (3,) m is the rim centre, base frame (privileged)."""
        self.phase = _APPROACH
        self._hole = np.asarray(hole_position, dtype=float)
        self._setpoint = np.asarray(obs["ee"], dtype=float).copy()
        self._tare = float(obs["ft"][2])

    def act(self, obs: dict) -> tuple[np.ndarray, str]:
        """Action (3,) float32 in metres for observation ``obs``, and the phase that chose it."""
        ee = np.asarray(obs["ee"], dtype=float)
        self._advance_phase(ee, float(obs["ft"][2]))
        if self.phase == _APPROACH:
            delta = self._approach()
        elif self.phase == _ALIGN:
            delta = self._align(ee)
        else:
            delta = self._insert(ee)
        delta = np.clip(delta, -self.max_step, self.max_step)
        self._setpoint += delta
        self._last = delta
        return delta.astype(np.float32), self.phase

    def executed(self, delta: np.ndarray) -> None:
        """The env executed ``delta`` (3,) m instead of the action :meth:`act` just returned (noise
        injection): the expert's set-point follows what was executed, and it replans from there."""
        self._setpoint += np.asarray(delta, dtype=float) - self._last
        self._last = np.asarray(delta, dtype=float)

    # ------------------------------------------------------------------ phases
    def _advance_phase(self, ee: np.ndarray, fz: float) -> None:
        c = self.config
        rim = self._hole[2]
        if self.phase == _APPROACH:
            touching = (self._tare - fz) > c.contact_force or ee[2] <= rim + 0.0002
            if touching:
                self.phase = _ALIGN
        if self.phase == _ALIGN:
            error = np.linalg.norm(self._hole[:2] - ee[:2])
            if error < c.align_tolerance or ee[2] < rim - c.drop_depth:
                self.phase = _INSERT

    def _surface_dz(self, step: float) -> float:
        """Vertical command that moves the set-point towards ``press_depth`` below the rim."""
        target = self._hole[2] - self.config.press_depth
        return float(np.clip(target - self._setpoint[2], -step, step))

    def _approach(self) -> np.ndarray:
        return np.array([0.0, 0.0, self._surface_dz(self.config.approach_step)])

    def _align(self, ee: np.ndarray) -> np.ndarray:
        error = self._hole[:2] - ee[:2]
        dist = np.linalg.norm(error)
        lateral = error if dist <= self.config.align_step else error * (self.config.align_step / dist)
        return np.array([lateral[0], lateral[1], self._surface_dz(self.config.align_step)])

    def _insert(self, ee: np.ndarray) -> np.ndarray:
        lateral = np.clip(self._hole[:2] - ee[:2], -self.config.align_tolerance, self.config.align_tolerance)
        return np.array([lateral[0], lateral[1], -self.config.insert_step])
