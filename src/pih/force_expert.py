"""A force-aware expert that acts from the state it measures: recovery, as an automated insertion cell does.

The scripted expert (:mod:`pih.expert`) runs a phase machine from its own history and never
sees a state off its path. This one is a function of the state alone, so it can label any state
a learned policy reaches (DAgger, :mod:`pih.dagger`) and recover from perturbed ones (noise
injection, :mod:`pih.data.noise`). What it reads, all in the base frame:

- ``ee`` (3,) m: the measured tip; ``setpoint`` (3,) m: the servo's commanded tip position;
- ``ft`` (6,) the wrist wrench (N, N*m), tared against the reading at rest (``tare`` (3,) N,
  the peg's weight), so ``press = -(fz - tare_z)`` is the force pushing the peg up and
  ``lateral = f_xy - tare_xy`` is what the flange pushes sideways;
- the hole's rim centre (3,) m (privileged, as the paper's demonstrator has it).

Its geometric phase comes from the state: ``insert`` once the tip is ``drop_depth`` below the
rim, or on the surface within ``align_tolerance`` of the axis; ``align`` while touching the
surface elsewhere (contact force over ``contact_force``, or the tip at the rim's height);
``approach`` otherwise. Within a phase it moves as the scripted expert does (approach straight
down, align on the surface towards the axis with the set-point held ``press_depth`` below the
rim, insert at ``insert_step`` per step), and three reflexes take over where the scripted expert
would push on:

- **back off**: the press force exceeds ``backoff_force``: lift the set-point by ``backoff_step``;
- **yield**: in the hole, the lateral force exceeds ``wall_force`` (pressed against the wall):
  move the set-point against it by ``yield_gain`` m per N (``1 / servo_kp``: the move that
  relaxes the servo's lateral spring), on top of the small centring correction;
- **re-align**: in the hole, the set-point runs more than ``block_depth`` ahead of the tip
  (descent blocked, about ``servo_kp * block_depth`` N): bring the set-point back to
  ``press_depth`` below the tip and centre before descending again.

The thresholds sit above what a clean insertion meets (the scripted expert's contact force stays
under 8 N, 99.9th percentile 3.4 N; its lateral force on the surface under 1.5 N) and far below
the 50 N protective stop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pih.envs.peg_in_hole import PHASES
from pih.expert import ExpertConfig

_APPROACH, _ALIGN, _INSERT = PHASES

FORCE_AWARE = "force-aware"
"""``ForceAwareConfig.kind``: what ``pih collect --expert`` and the file's ``expert_config`` say."""


@dataclass(frozen=True)
class ForceAwareConfig(ExpertConfig):
    """The scripted expert's speeds and tolerances, plus the thresholds of the three reflexes."""

    kind: str = FORCE_AWARE
    backoff_force: float = 12.0
    """Press force (N) above which the set-point is lifted."""
    backoff_step: float = 0.001
    """Lift per step while backing off, m."""
    wall_force: float = 2.0
    """Lateral force (N) inside the hole that counts as pressed against the wall."""
    yield_gain: float = 0.0002
    """Set-point move against the lateral force, m per N (1 / the servo's 5000 N/m)."""
    block_depth: float = 0.002
    """Set-point lead below the tip inside the hole that counts as blocked descent, m (about 10 N)."""
    settle_depth: float = 0.0003
    """Set-point lead below the tip left after re-aligning, m."""


@dataclass(frozen=True)
class ExpertInput:
    """The state the force-aware expert acts from (all base frame): ``ee`` (3,) m measured tip,
    ``setpoint`` (3,) m servo set-point, ``ft`` (6,) wrench, ``tare`` (3,) N the force reading at
    rest, ``hole`` (3,) m rim centre."""

    ee: np.ndarray
    setpoint: np.ndarray
    ft: np.ndarray
    tare: np.ndarray
    hole: np.ndarray


def phase_of(state: ExpertInput, config: ForceAwareConfig) -> str:
    """The geometric phase of ``state`` (see the module docstring)."""
    rim = float(state.hole[2])
    press = float(state.tare[2] - state.ft[2])
    tip_z = float(state.ee[2])
    dist = float(np.hypot(*(state.hole[:2] - state.ee[:2])))
    if tip_z < rim - config.drop_depth:
        return _INSERT
    touching = press > config.contact_force or tip_z <= rim + 0.0002
    if not touching:
        return _APPROACH
    return _INSERT if dist < config.align_tolerance else _ALIGN


def label(state: ExpertInput, config: ForceAwareConfig, max_step: float) -> tuple[np.ndarray, str]:
    """The expert's action (3,) float32 m (set-point change, clipped to ``max_step`` per axis) for
    ``state``, and the phase that chose it. A pure function of the state: no history."""
    c = config
    phase = phase_of(state, c)
    hole, ee, sp = (np.asarray(v, dtype=float) for v in (state.hole, state.ee, state.setpoint))
    press = float(state.tare[2] - state.ft[2])
    lateral_force = np.asarray(state.ft[:2], dtype=float) - np.asarray(state.tare[:2], dtype=float)
    error = hole[:2] - ee[:2]
    if phase == _APPROACH:
        delta = np.array([0.0, 0.0, _towards(hole[2] - c.press_depth, sp[2], c.approach_step)])
    elif phase == _ALIGN:
        dist = float(np.linalg.norm(error))
        lateral = error if dist <= c.align_step else error * (c.align_step / dist)
        delta = np.array([lateral[0], lateral[1], _towards(hole[2] - c.press_depth, sp[2], c.align_step)])
    else:
        lateral = np.clip(error, -c.align_tolerance, c.align_tolerance)
        if np.linalg.norm(lateral_force) > c.wall_force:
            lateral = lateral - c.yield_gain * lateral_force
        if sp[2] < ee[2] - c.block_depth:
            dz = (ee[2] - c.settle_depth) - sp[2]
        else:
            dz = -c.insert_step
        delta = np.array([lateral[0], lateral[1], dz])
    if press > c.backoff_force:
        delta[2] = max(delta[2], c.backoff_step)
    return np.clip(delta, -max_step, max_step).astype(np.float32), phase


def _towards(target: float, current: float, step: float) -> float:
    return float(np.clip(target - current, -step, step))


class ForceAwareExpert:
    """The force-aware expert with the scripted expert's episode interface (:meth:`reset`,
    :meth:`act`, :meth:`executed`): it tracks the set-point from the executed commands, tares
    the F/T reading at reset, and each action is :func:`label` of the state."""

    def __init__(self, config: ForceAwareConfig = ForceAwareConfig(), max_step: float = 0.002) -> None:
        self.config = config
        self.max_step = max_step
        self.phase = _APPROACH
        self._hole = np.zeros(3)
        self._setpoint = np.zeros(3)
        self._tare = np.zeros(3)
        self._last = np.zeros(3)

    def reset(self, obs: dict, hole_position: np.ndarray) -> None:
        """Start an episode at rest: ``hole_position`` (3,) m is the rim centre, base frame."""
        self.phase = _APPROACH
        self._hole = np.asarray(hole_position, dtype=float)
        self._setpoint = np.asarray(obs["ee"], dtype=float).copy()
        self._tare = np.asarray(obs["ft"][:3], dtype=float).copy()

    def state(self, obs: dict, setpoint: np.ndarray | None = None) -> ExpertInput:
        """The :class:`ExpertInput` of ``obs``, with the tracked set-point unless one is given."""
        sp = self._setpoint if setpoint is None else np.asarray(setpoint, dtype=float)
        return ExpertInput(ee=np.asarray(obs["ee"], dtype=float), setpoint=sp.copy(),
                           ft=np.asarray(obs["ft"], dtype=float), tare=self._tare.copy(), hole=self._hole.copy())

    def label(self, obs: dict, setpoint: np.ndarray) -> tuple[np.ndarray, str]:
        """The action for ``obs`` with the servo at ``setpoint`` (3,) m; changes nothing (DAgger's labels)."""
        return label(self.state(obs, setpoint), self.config, self.max_step)

    def act(self, obs: dict) -> tuple[np.ndarray, str]:
        """Action (3,) float32 m for ``obs`` and its phase; the tracked set-point follows it."""
        delta, self.phase = label(self.state(obs), self.config, self.max_step)
        self._setpoint += delta
        self._last = delta.astype(float)
        return delta, self.phase

    def executed(self, delta: np.ndarray) -> None:
        """The env executed ``delta`` (3,) m instead of the last action: follow the set-point."""
        self._setpoint += np.asarray(delta, dtype=float) - self._last
        self._last = np.asarray(delta, dtype=float)

    def follow(self, setpoint: np.ndarray) -> None:
        """Set the tracked set-point to the servo's ``setpoint`` (3,) m (another controller moved it)."""
        self._setpoint = np.asarray(setpoint, dtype=float).copy()
