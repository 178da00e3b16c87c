"""The 6-DoF arm behind :class:`pih.sim.robot.Robot`: a Cartesian set-point realised by
differential inverse kinematics on joint position servos.

Each :meth:`ArmServo.command` adds ``delta`` to the Cartesian set-point of the peg tip (base
frame, clipped to the scene's set-point box, kept in ``data.userdata[:3]``), then solves once
for the joint set-points that put the tip there with the tool pointing straight down (the hand
frame parallel to the base frame): a few damped-least-squares steps on a scratch ``MjData``
(``mj_kinematics``, ``mj_comPos``, ``mj_jacSite`` on the tip site), warm-started from the previous
joint set-points, until the tip is within :data:`TOLERANCE` m and the tool within
:data:`TOLERANCE` rad. Nothing runs per physics substep: the joint servos (stiff PD position
actuators, :mod:`pih.sim.arm6`) track the joint set-points. A set-point pushed into the platform
keeps winding the joint springs, so the contact force keeps rising until the protective stop
trips, as on the Cartesian servo.

The links and the hand are gravity compensated; the peg's weight is fed forward as joint
torques (``qfrc_applied = J_com^T m g`` at the new set-point), so the servos hold the set-point
exactly in free air and the F/T sensor reads the weight, as with the Cartesian servo.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pih.errors import PihError
from pih.sim.arm6 import ACTUATORS, JOINTS, analytic_ik
from pih.sim.robot import GRAVITY
from pih.sim.scene import NAMES, SceneConfig

TOLERANCE = 1e-10
"""IK stops once the tip error (m) and the tool's orientation error (rad) are below this."""
DAMPING = 1e-3
"""Damped least squares: lambda (m or rad) in ``dq = J^T (J J^T + lambda^2 I)^-1 e``."""
COMMAND_ITERATIONS = 6
"""Most DLS steps per command (a 2 mm step converges in 2 or 3)."""
RESET_ITERATIONS = 50
"""Most DLS steps at reset (from the closed-form pose, already exact to rounding)."""


class ArmServo:
    """The arm's joint servos under a Cartesian set-point; see the module docstring."""

    def __init__(self, model: mujoco.MjModel, cfg: SceneConfig) -> None:
        self._model = model
        self._cfg = cfg
        self._qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in JOINTS])
        self._dadr = np.array([model.jnt_dofadr[model.joint(j).id] for j in JOINTS])
        self._act = np.array([model.actuator(a).id for a in ACTUATORS])
        self._site = model.site(NAMES.tip_site).id
        self._hand = model.body(NAMES.hand_body).id
        self._peg = model.body(NAMES.peg_body).id
        self._box = cfg.setpoint_box()
        self._reach = cfg.reach()
        self._weight = np.array([0.0, 0.0, cfg.peg_mass * GRAVITY])
        self._scratch = mujoco.MjData(model)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._quat = np.zeros(4)
        self._rot = np.zeros(3)
        if model.nuserdata < 3:
            raise PihError("arm6: the model has no user data for the Cartesian set-point (build it with robot='arm6')")

    # ------------------------------------------------------------------ Robot
    def reach(self) -> np.ndarray:
        """(3, 2) box the tip may reach, base frame, m (:meth:`SceneConfig.reach`)."""
        return self._reach.copy()

    def reset(self, data: mujoco.MjData, tip: np.ndarray) -> None:
        """Place the peg tip at ``tip`` (3,) m, base frame, tool down, at rest, with the set-point there."""
        tip = np.asarray(tip, dtype=float)
        q = self.solve(tip, analytic_ik(self._cfg, tip), RESET_ITERATIONS)
        data.qpos[self._qadr] = q
        data.qvel[self._dadr] = 0.0
        data.userdata[:3] = np.clip(tip, self._box[:, 0], self._box[:, 1])
        data.ctrl[self._act] = q if np.array_equal(data.userdata[:3], tip) else self.solve(
            data.userdata[:3], q, RESET_ITERATIONS)
        data.qfrc_applied[self._dadr] = self._peg_feedforward()

    def command(self, data: mujoco.MjData, delta: np.ndarray) -> np.ndarray:
        """Move the set-point by ``delta`` (3,) m, base frame, within the set-point box; solve the
        joint set-points for it; return the new set-point (3,)."""
        target = np.clip(data.userdata[:3] + delta, self._box[:, 0], self._box[:, 1])
        data.userdata[:3] = target
        data.ctrl[self._act] = self.solve(target, data.ctrl[self._act], COMMAND_ITERATIONS)
        data.qfrc_applied[self._dadr] = self._peg_feedforward()
        return target.copy()

    def tip_position(self, data: mujoco.MjData) -> np.ndarray:
        """Measured peg-tip position (3,) m, base frame: forward kinematics of the joint encoders."""
        s = self._scratch
        s.qpos[self._qadr] = data.qpos[self._qadr]
        mujoco.mj_kinematics(self._model, s)
        return s.site_xpos[self._site].copy()

    def setpoint(self, data: mujoco.MjData) -> np.ndarray:
        """Current commanded tip position (3,) m, base frame."""
        return data.userdata[:3].copy()

    # ------------------------------------------------------------------ IK
    def solve(self, target: np.ndarray, seed: np.ndarray, iterations: int) -> np.ndarray:
        """Joint angles (6,) rad that put the tip at ``target`` (3,) m, base frame, tool down, by
        damped least squares from ``seed`` (6,) rad; at most ``iterations`` steps. After it the
        scratch data holds the solution's kinematics (and the Jacobian of the last step)."""
        m, s = self._model, self._scratch
        s.qpos[self._qadr] = seed
        error = np.zeros(6)
        for _ in range(iterations):
            self._pose_error(target, error)
            if np.abs(error).max() < TOLERANCE:
                break
            jac = self.jacobian()
            step = jac.T @ np.linalg.solve(jac @ jac.T + DAMPING**2 * np.eye(6), error)
            s.qpos[self._qadr] += step
        return s.qpos[self._qadr].copy()

    def jacobian(self) -> np.ndarray:
        """(6, 6) Jacobian of the tip (rows: linear m/rad, then angular rad/rad; base frame) over
        the arm's joints at the scratch data's configuration (kinematics already computed)."""
        mujoco.mj_comPos(self._model, self._scratch)
        mujoco.mj_jacSite(self._model, self._scratch, self._jacp, self._jacr, self._site)
        return np.vstack([self._jacp[:, self._dadr], self._jacr[:, self._dadr]])

    def _pose_error(self, target: np.ndarray, out: np.ndarray) -> None:
        """Forward kinematics on the scratch data; ``out`` (6,) = (target - tip, rotation vector
        from the hand's orientation to the base frame's, base frame)."""
        s = self._scratch
        mujoco.mj_kinematics(self._model, s)
        out[:3] = target - s.site_xpos[self._site]
        hand = s.xmat[self._hand]  # the hand's, not the tip site's: a tilted peg must not turn the hand back
        mujoco.mju_mat2Quat(self._quat, hand)
        mujoco.mju_subQuat(self._rot, np.array([1.0, 0.0, 0.0, 0.0]), self._quat)  # in the hand frame
        out[3:] = hand.reshape(3, 3) @ self._rot

    def _peg_feedforward(self) -> np.ndarray:
        """(6,) joint torques, N*m, that carry the peg's weight at the scratch configuration."""
        mujoco.mj_kinematics(self._model, self._scratch)
        mujoco.mj_comPos(self._model, self._scratch)
        mujoco.mj_jacBodyCom(self._model, self._scratch, self._jacp, None, self._peg)
        return self._jacp[:, self._dadr].T @ self._weight
