"""The 6-DoF arm (``SceneConfig(robot="arm6")``): a Mitsubishi MELFA RV-4FL generated in code.

Kinematics (metres, degrees), the RV-4FL's published geometry as the YOODS/TORK description
carries it (``tork-a/melfa_robot``, ``melfa_description/urdf/rv4fl.urdf.xacro``, link
offsets and joint ranges; Mitsubishi's spec sheet itself was not at hand: its J1 +-240 and
J2 +-120 deg agree, the rest is the description's). Every link frame is parallel to the base frame
at zero angles (the arm points straight up); offsets are from the previous joint:

=====  ========  ======================  ==============  =========================================
joint  axis      offset (x, y, z)        range           what it is
=====  ========  ======================  ==============  =========================================
J1     z         (0, 0, 0.193)           -240 .. 240     waist, above the base plate
J2     y         (0, 0.091, 0.157)       -120 .. 120     shoulder, 350 mm over the base
J3     y         (0, -0.047, 0.310)         0 .. 164     elbow: upper arm 310 mm
J4     z         (-0.050, -0.044, 0.065) -200 .. 200     forearm roll; elbow offset 50 mm
J5     y         (0, -0.021, 0.270)      -120 .. 120     wrist pitch: forearm 335 mm from J3
J6     z         (0, 0.021, 0.125)       -200 .. 200     flange roll: flange 125 mm past J5
=====  ========  ======================  ==============  =========================================

The lateral (y) offsets add up to zero on the J4 axis, so the arm is planar with a spherical
wrist; its reach (J2 to the wrist centre, stretched) is 0.310 + hypot(0.050, 0.335) = 0.649 m,
the RV-4FL's published maximum reach (649 mm; the 515 mm figure is the shorter RV-4F's, upper
arm 235 and forearm 275 mm). J6's published range is +-360 deg; the description's +-200 deg is
used (the tool's yaw needs far less). Link masses and inertias are not the real arm's (which
weighs about 40 kg): light links (1.55 kg in all, :data:`LINK_MASS`) and a small geared-motor
armature (:data:`ARMATURE`), so the tip responds about as fast as the Cartesian servo's 1.05 kg
(about 2 kg effective at the tip); they are gravity compensated (``gravcomp``).

The hand (:func:`pih.sim.scene.hand_body`: gripper, wrist camera, and the peg welded to it
through the F/T site) hangs from the flange, :data:`HAND_STACK` below it, its z axis pointing
from the tip up to the flange; the F/T sensor thus sits between flange and gripper, and the tool
points straight down when the hand frame is the base frame. The tip is ``tool_length(cfg)``
(0.275 m) below the wrist centre. The arm stays out of the wrist camera's view (its frames equal
the Cartesian robot's).

Servos: a position actuator per joint, stiffness :data:`JOINT_KP` (N*m/rad) scaled by
``cfg.servo_kp / 5000`` and damping ``2 * servo_damping_ratio * sqrt(kp * M_jj)`` with M_jj the
joint-space inertia (armature included) at :func:`home_pose` (critically damped per joint).
Cartesian stiffness at the tip that results (tests/test_arm6.py), at the workspace centre on the
rim: 5.0 kN/m vertically with the tip free to slide (1 / C_zz, C = J K^-1 J^T), 6.2 N per mm
pressed onto the platform's flat top, and 6.4 to 8.3 kN/m on the diagonal of K. Friction does not
hold the pressed tip: held (friction 1) the arm pushes it radially outward with about 0.6 of the
normal force, twice the default friction (0.3), so at the default a press slides the tip outward,
at the Coulomb limit, about 0.4 mm per mm pressed at the centre (3.3 mm by the 50 N stop;
tests/test_arm6.py); over the workspace's corners pressing gives 2.7 (stretched out) to 12.8 (near the
base) N per mm. The ratios are chosen to decouple: the elbow (J3) is stiff and the shoulder (J2)
and wrist pitch (J5) give the vertical and radial compliance, because a joint-space spring is a
coupled Cartesian one (lateral lag while sliding adds normal force; with J3 soft the expert's
peak contact force in sliding doubled). The compliance also tilts the tool: 0.03 deg per newton
of vertical force at the centre (0.2 deg at the expert's 3 to 6 N press, 1.5 deg at the stop).

The base stands :data:`BASE_OFFSET` from the training hole (0.38 m behind it on -x) and
:data:`BASE_HEIGHT` below the table top, so the whole set-point box (the hole's square
+-``workspace_half_size``, heights from 50 mm into the platform to 150 mm over the rim) keeps the
elbow between 42 and 140 deg from straight, every joint at least 15 deg inside its range and the
wrist pitch (J5) at least 24 deg from its singularity; the Jacobian's smallest singular value
stays above 0.09 (tests/test_arm6.py).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

import mujoco
import numpy as np

from pih.errors import PihError

if TYPE_CHECKING:
    from pih.sim.scene import RobotMjcf, SceneConfig

JOINTS: tuple[str, ...] = ("arm_j1", "arm_j2", "arm_j3", "arm_j4", "arm_j5", "arm_j6")
ACTUATORS: tuple[str, ...] = ("arm_servo_j1", "arm_servo_j2", "arm_servo_j3", "arm_servo_j4", "arm_servo_j5",
                              "arm_servo_j6")
LINKS: tuple[str, ...] = ("arm_link1", "arm_link2", "arm_link3", "arm_link4", "arm_link5", "arm_link6")
BASE_BODY = "arm_base"

AXES: tuple[str, ...] = ("z", "y", "y", "z", "y", "z")
OFFSETS = np.array([
    [0.0, 0.0, 0.193], [0.0, 0.091, 0.157], [0.0, -0.047, 0.310],
    [-0.050, -0.044, 0.065], [0.0, -0.021, 0.270], [0.0, 0.021, 0.125],
])
"""(6, 3) position of each joint's frame in the previous link's frame, m (the table above)."""
RANGES_DEG = np.array([[-240, 240], [-120, 120], [0, 164], [-200, 200], [-120, 120], [-200, 200]], dtype=float)
"""(6, 2) joint ranges, degrees."""
SHOULDER_HEIGHT = 0.350
UPPER_ARM = 0.310
FOREARM = (-0.050, 0.335)
"""J3 to the wrist centre in the upper arm's frame (x, z), m."""
FLANGE = 0.125
"""Wrist centre (J5) to the tool flange, m."""
HAND_STACK = 0.100
"""Flange to the top of the peg (the F/T sensor's adapter and the gripper's body), m. Its length
lifts the wrist centre, which keeps the forearm off vertical (the wrist's singularity)."""

JOINT_KP = np.array([1450.0, 800.0, 4000.0, 700.0, 800.0, 700.0])
"""Joint stiffness at ``servo_kp = 5000``, N*m/rad (J1 .. J6), scaled with ``servo_kp``: J1 and J4
set the tangential stiffness, J2 and J5 the vertical and radial; J3 stiff (see the module
docstring); J6 only turns the tool about its own axis."""
ARMATURE = np.array([0.02, 0.02, 0.01, 0.002, 0.002, 0.002])
"""Reflected rotor inertia per joint, kg*m^2."""
LINK_MASS = np.array([0.5, 0.4, 0.3, 0.2, 0.1, 0.05])
"""Link masses, kg (light: see the module docstring)."""

BASE_OFFSET = (-0.38, 0.0)
"""Base position relative to the training hole, (x, y) m."""
BASE_HEIGHT = -0.12
"""Height of the base plate, m: the arm stands on a pedestal beside the table, 120 mm below its
top (as the wrist singularity and the elbow's range ask; see the module docstring)."""


def tool_length(cfg: "SceneConfig") -> float:
    """Distance from the peg tip up to the wrist centre with the tool pointing down, m."""
    return FLANGE + HAND_STACK + cfg.peg_length


def base_position(cfg: "SceneConfig") -> np.ndarray:
    """(3,) position of the arm's base, base (world) frame, m."""
    return np.array([cfg.train_hole_xy[0] + BASE_OFFSET[0], cfg.train_hole_xy[1] + BASE_OFFSET[1], BASE_HEIGHT])


def joint_ranges() -> np.ndarray:
    """(6, 2) joint ranges, rad."""
    return np.radians(RANGES_DEG)


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "y":
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


HAND_IN_FLANGE = np.diag([-1.0, 1.0, -1.0])
"""Rotation of the hand frame in the flange (link 6) frame: half a turn about y, so the peg
points away from the flange."""


def analytic_ik(cfg: "SceneConfig", tip: np.ndarray) -> np.ndarray:
    """Joint angles (6,) rad putting the peg tip at ``tip`` (3,) m, base frame, with the hand frame
    parallel to the base frame (tool straight down): elbow up, wrist pitch away from zero.
    Closed form for this arm's geometry (planar, spherical wrist); the servo refines it with
    :class:`pih.sim.arm_servo.ArmServo`'s differential IK. Raises :class:`PihError` out of reach."""
    wrist = np.asarray(tip, dtype=float) + [0.0, 0.0, tool_length(cfg)] - base_position(cfg)
    q1 = math.atan2(wrist[1], wrist[0])
    px, pz = math.hypot(wrist[0], wrist[1]), wrist[2] - SHOULDER_HEIGHT
    cx, cz = FOREARM
    c = math.hypot(cx, cz)
    cos_bend = (px**2 + pz**2 - UPPER_ARM**2 - c**2) / (2 * UPPER_ARM * c)
    if abs(cos_bend) > 1.0:
        raise PihError(f"arm6: tip {np.round(tip, 4).tolist()} is out of the arm's reach")
    q3 = math.acos(cos_bend) - math.atan2(cx, cz)
    vx = cx * math.cos(q3) + cz * math.sin(q3)
    vz = UPPER_ARM - cx * math.sin(q3) + cz * math.cos(q3)
    q2 = math.atan2(px, pz) - math.atan2(vx, vz)
    r36 = (_rot("z", q1) @ _rot("y", q2 + q3)).T @ HAND_IN_FLANGE.T  # wrist: Rz(q4) Ry(q5) Rz(q6)
    q5 = math.atan2(math.hypot(r36[0, 2], r36[1, 2]), r36[2, 2])
    q4 = math.atan2(r36[1, 2], r36[0, 2])
    q6 = math.atan2(r36[2, 1], -r36[2, 0])
    if abs(q4) > math.pi / 2:  # the other wrist branch keeps J4 near zero
        q4, q5, q6 = q4 - math.copysign(math.pi, q4), -q5, q6 - math.copysign(math.pi, q6)
    return np.array([q1, q2, q3, q4, q5, q6])


def home_pose(cfg: "SceneConfig") -> np.ndarray:
    """(6,) rad: the tip over the training hole, 20 mm above the rim, tool down."""
    return analytic_ik(cfg, np.array([*cfg.train_hole_xy, cfg.platform_height + 0.02]))


def _fmt(values: object) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(np.asarray(values, dtype=float)))


def _link_geom(i: int) -> str:
    """A visual capsule from link ``i``'s origin to the next joint (the last link: the sensor and
    gripper stack from the flange to the hand)."""
    if i + 1 == len(OFFSETS):
        return (f'<geom name="{LINKS[i]}_visual" class="visual" type="cylinder" size="0.012" '
                f'fromto="0 0 0 0 0 {HAND_STACK - 0.002:.6g}" rgba="0.3 0.3 0.32 1"/>')
    to = OFFSETS[i + 1]
    radius = 0.045 if i < 3 else 0.032
    return (f'<geom name="{LINKS[i]}_visual" class="visual" type="capsule" size="{radius}" '
            f'fromto="0 0 0 {_fmt(to)}" rgba="0.92 0.92 0.9 1"/>')


def _chain(cfg: "SceneConfig", hand: str) -> str:
    """The base and six links, nested, the hand in the last."""
    ranges = joint_ranges()
    inner = hand
    for i in reversed(range(6)):
        axis = {"y": "0 1 0", "z": "0 0 1"}[AXES[i]]
        m = LINK_MASS[i]
        inner = (
            f'<body name="{LINKS[i]}" pos="{_fmt(OFFSETS[i])}" gravcomp="1">\n'
            f'      <inertial pos="0 0 0" mass="{m:g}" diaginertia="{_fmt([0.01 * m] * 3)}"/>\n'
            f'      <joint name="{JOINTS[i]}" type="hinge" axis="{axis}" range="{_fmt(ranges[i])}" '
            f'armature="{ARMATURE[i]:g}"/>\n'
            f'      {_link_geom(i)}\n'
            f'      {inner}\n'
            f'    </body>'
        )
    return (f'<body name="{BASE_BODY}" pos="{_fmt(base_position(cfg))}">\n'
            f'      <geom name="arm_base_visual" class="visual" type="cylinder" size="0.08 0.09" pos="0 0 0.09" '
            f'rgba="0.92 0.92 0.9 1"/>\n'
            f'      {inner}\n'
            f'    </body>')


def _actuators(cfg: "SceneConfig", kp: np.ndarray, kv: np.ndarray) -> str:
    ranges = joint_ranges()
    return "\n".join(
        f'    <position name="{a}" joint="{j}" kp="{kp[i]:.6g}" kv="{kv[i]:.6g}" ctrlrange="{_fmt(ranges[i])}"/>'
        for i, (a, j) in enumerate(zip(ACTUATORS, JOINTS)))


def joint_stiffness(cfg: "SceneConfig") -> np.ndarray:
    """(6,) joint stiffness, N*m/rad: :data:`JOINT_KP` scaled by ``servo_kp / 5000``."""
    return JOINT_KP * (cfg.servo_kp / 5000.0)


def arm_mjcf(cfg: "SceneConfig", compose: Callable[["RobotMjcf"], str], tiltable: bool = False) -> "RobotMjcf":
    """The arm's part of the scene's MJCF. ``compose`` makes the whole scene's MJCF around a robot
    part; the scene is compiled once without damping to read the joint-space inertia at
    :func:`home_pose`, from which each joint's critical damping follows. ``tiltable``: the hand
    gets the gripper body so the peg can be tilted per episode (:func:`pih.sim.scene.build_mjcf`)."""
    from pih.sim.scene import RobotMjcf, hand_body

    hand = hand_body(cfg, pos=_fmt([0.0, 0.0, HAND_STACK + cfg.peg_length]), quat="0 0 1 0", tiltable=tiltable)
    body = _chain(cfg, hand)
    kp = joint_stiffness(cfg)
    size = '<size nuserdata="3"/>'
    model = mujoco.MjModel.from_xml_string(compose(RobotMjcf(body, _actuators(cfg, kp, np.zeros(6)), size)))
    inertia = _joint_inertia(model, home_pose(cfg))
    if np.any(np.sqrt(kp / inertia) * cfg.timestep > 0.5):
        raise PihError("invalid scene setting: servo_kp is too stiff for the arm at this timestep")
    kv = 2 * cfg.servo_damping_ratio * np.sqrt(kp * inertia)
    return RobotMjcf(body, _actuators(cfg, kp, kv), size)


def _joint_inertia(model: mujoco.MjModel, q: np.ndarray) -> np.ndarray:
    """(6,) diagonal of the joint-space inertia (armature included) at joint angles ``q``, kg*m^2."""
    data = mujoco.MjData(model)
    dofs = [model.jnt_dofadr[model.joint(j).id] for j in JOINTS]
    data.qpos[[model.jnt_qposadr[model.joint(j).id] for j in JOINTS]] = q
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    return full[dofs, dofs]
