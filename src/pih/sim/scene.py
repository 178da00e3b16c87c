"""The peg-in-hole scene, generated as MJCF from a parameter dataclass.

Frames and units: the base (world) frame has z up and its origin on the table top; all lengths
are metres, masses kilograms. The platform (the paper's blue hole base) is a static body whose
origin is the hole centre on the table; the hole's rim is at ``z = platform_height``.

Collision model of the hole (why it is built this way): a round hole is a ring of ``ring_segments``
convex prisms (8-vertex meshes) tiling an N-gon annulus, whose inner faces sit exactly at the hole
radius (the apothem of the polygon), so the narrowest gap between peg and wall is the nominal
radial clearance; the polygon's corners widen it by at most ``1/cos(pi/N) - 1`` (0.9 % for
N = 24). The prisms meet along the corner rays without overlapping: overlapping boxes let the
convex collider push a peg that rests on the rim near a corner sideways off a neighbour's hidden
face into the hole. A square frame of four slabs closes the platform around the ring and a base
box under both forms the hole's floor. An optional chamfer adds a ring of convex mesh wedges at
the rim.

Contacts are as stiff as MuJoCo allows at the 1 ms step (``solref`` time constant 2 ms, ``solimp``
0.95-0.99 over 0.5 mm, no margin), so the clearance holds in the contact model (measured with the
default scene, tests/test_scene.py): a peg lowered onto the rim is stopped when its axis is more
than 0.355 mm off the hole's (nominal: half the 0.7 mm clearance, 0.35 mm) at set-point speeds up
to 14 mm/s, and more than 0.405 mm off at the fastest speed the environment allows (40 mm/s),
where it penetrates the rim by about 0.04 mm before the contact stops it. The same excess holds
for other clearances.

Visual and collision geoms are separate default classes (``visual`` renders, ``collision`` does
not), so the look of the scene can change without touching its contacts.

Tilt and grip compliance (off by default; the default scene's MJCF text is then exactly what it
was before they existed). ``peg_tilt_deg`` leans the peg's axis from the hole's by a fixed angle
towards ``peg_tilt_azimuth_deg``, pivoting about the tip: the TCP is calibrated at the tip, as an
insertion cell calibrates it, so the tip stays where the robot thinks it is and only the axis
leans (``EnvConfig.tilt_max_deg`` draws the tilt per episode instead). ``grip_lateral_stiffness``
(N/m) and ``grip_angular_stiffness`` (N*m/rad, hinges through the flange centre) put spring-loaded
joints between a massless gripper body, welded to the hand and carrying the F/T site, and the
peg; each is damped at critical for the peg alone on it (``2 sqrt(k m)``, ``2 sqrt(k I)``) and
must satisfy ``sqrt(k / m) * timestep <= 0.5`` (MuJoCo integrates joint springs explicitly), so
at 1 ms and 50 g the grip is at most 12500 N/m and 10.5 N*m/rad. The robot's encoders
(:meth:`pih.sim.robot.CartesianServo.tip_position`) see the nominal tip, never the deflection.

Measured with these (tests/test_tilt.py, servo lowering a peg straight down over the hole centre,
default clearance, sharp rim, friction 0.3): a rigidly held peg tilted beyond 3.44 degrees jams at
two-point contact short of full depth (12 mm). The classical estimate: a peg that cannot turn
spans the hole at depth ``l2 = c D / theta`` (c = 0.7 / 10.7, D the hole diameter), reaching
12 mm below ``atan(0.7 mm / 12 mm) = 3.34`` degrees; the 0.1 degree excess is contact penetration
(~0.01 mm per contact at 50 N) times ``1 / theta``. Whitney's friction wedging angle for a peg free
to turn, ``c / mu = 12.5`` degrees, is not what stops it: without angular freedom the limit is
geometric. One-point contact (and the first contact force) starts at depth
``(c D / 2 - offset) / theta``; past it the peak force and the F/T torque grow with tilt and with
the offset towards the lean (3 degrees, 0.3 mm: 3.5 N and 0.11 N*m). An angular grip compliance
lets the peg turn in: 5 N*m/rad jams only beyond 7.03 degrees and lowers the insertion wrench 4 to
7 times. A lateral grip compliance alone (2000 N/m) moves the jamming angle to 3.93 degrees, but
through softer contacts only: MuJoCo's ``solref`` time constant scales contact stiffness with the
effective mass behind the contact, the peg's 50 g instead of the hand's 1.05 kg, so the wall is
penetrated ~0.05 mm instead of ~0.01 mm (an artefact, not a benefit of compliance). The clearance
facts above change with a compliant grip too: straight down at 14 mm/s, a peg 0.36 mm off axis
enters with lateral compliance alone (0.40 mm is blocked), and one 0.45 mm off (0.1 mm over the
rim) enters with 2000 N/m and 5 N*m/rad, the peg turning on the rim's edge (0.6 mm is blocked).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import mujoco
import numpy as np

from pih.errors import PihError


ROBOTS: tuple[str, ...] = ("cartesian", "arm6")
"""Robots the scene can carry the hand on: three slide joints (:class:`pih.sim.robot.CartesianServo`)
or the 6-DoF arm (:mod:`pih.sim.arm6`, :class:`pih.sim.arm_servo.ArmServo`)."""


MIN_CHAMFER = 5e-5
"""Smallest non-zero chamfer, m: a thinner one is below the contact's penetration (and its wedge
meshes degenerate)."""
MAX_TILT_DEG = 10.0
"""Largest peg tilt a scene accepts, degrees (beyond it the small-angle picture of a grasp error,
and the wrist camera's view of the tip, no longer hold)."""
GRIP_DAMPING_RATIO = 1.0
"""Damping of each compliant grip joint as a fraction of critical for the peg alone on that joint
(lateral: ``2 sqrt(k m)``; angular: ``2 sqrt(k I)``, ``I`` the peg's inertia about the grip point)."""
STABLE_OMEGA_DT = 0.5
"""Largest ``sqrt(stiffness / inertia) * timestep`` a spring may have (the servo's bound too)."""

SCENE_LATER_FIELDS: dict[str, object] = {
    "peg_tilt_deg": 0.0, "peg_tilt_azimuth_deg": 0.0, "grip_lateral_stiffness": None, "grip_angular_stiffness": None,
    "robot": "cartesian",
}
"""Scene fields added after the first scene format, with their defaults: :meth:`SceneConfig.to_dict`
writes them only when they differ, so a default scene's dict (and every stored artefact's key and
task cache built from it) is what it always was, and a file without them reads as today's scene."""


def _is_finite(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)) and math.isfinite(value)


@dataclass(frozen=True)
class SceneConfig:
    """Geometry, contact and servo parameters of the testbed (SI units)."""

    peg_diameter: float = 0.010
    """Peg diameter, m (a 10 mm cylinder)."""
    clearance: float = 0.0007
    """Diametral clearance between hole and peg, m (the paper's 0.7 mm; tested 0.3 to 2 mm)."""
    peg_length: float = 0.050
    """Peg length from the flange (F/T sensor) to the tip, m."""
    peg_mass: float = 0.05
    """Mass of peg and holder below the F/T sensor, kg (the sensor reads its weight)."""
    hole_depth: float = 0.015
    """Depth of the hole below the rim, m."""
    chamfer: float = 0.0
    """Size of a 45 degree chamfer on the hole's rim, m (0: sharp rim, as the paper's part; else
    at least :data:`MIN_CHAMFER`; tested up to 1 mm)."""
    platform_half_size: float = 0.050
    """Half side of the square platform top, m (the 40 mm start square fits with 30 mm margin)."""
    platform_height: float = 0.030
    """Height of the rim above the table, m."""
    ring_segments: int = 24
    """Number of wall segments (sides of the N-gon) approximating the round hole, >= 12."""
    friction: float = 0.3
    """Sliding friction coefficient between peg and platform (PLA on PLA; tested 0.1 to 1). Below
    that range the two-point wedge of a tilted rigid peg leaks: the walls' contact normals are
    horizontal, so friction carries most of the push, and without it the contacts give way (a peg
    tilted 5 degrees, which fits only 8 mm deep, reaches full depth at 0 through ~0.2 mm of penetration
    per wall; tests/test_tilt.py)."""
    solref_timeconst: float = 0.002
    """Contact stiffness time constant, s (>= 2 x timestep). The stiffest MuJoCo allows at 1 ms:
    a peg landing on the rim at the fastest set-point speed (40 mm/s) penetrates about 0.04 mm,
    so it is blocked when more than 0.05 mm over the rim (0.1 mm with 0.004 s)."""
    timestep: float = 0.001
    """Physics timestep, s."""
    servo_kp: float = 5000.0
    """Cartesian servo stiffness per axis, N/m (pressing 1 mm past contact gives 5 N; tested
    2000 to 20000; the protective stop needs ``servo_kp * SETPOINT_DEPTH`` above its limit)."""
    servo_damping_ratio: float = 1.0
    """Servo damping as a fraction of critical damping."""
    hand_mass: float = 1.0
    """Moving mass of the end effector above the sensor, kg (gravity compensated)."""
    camera_pos: tuple[float, float, float] = (-0.050, 0.0, 0.065)
    """Wrist camera position relative to the peg tip, m, in the end-effector frame."""
    camera_target: tuple[float, float, float] = (0.012, 0.0, -0.020)
    """Point the wrist camera looks at, relative to the peg tip, m."""
    camera_fovy: float = 62.0
    """Wrist camera vertical field of view, degrees."""
    image_size: int = 60
    """Wrist image height and width, pixels (the paper's 60x60)."""
    render_buffer: int = 60
    """Offscreen buffer side, pixels; larger only when an outside view is rendered."""
    train_hole_xy: tuple[float, float] = (0.40, 0.0)
    """Hole centre during data collection (the "fixed" location), base frame, m."""
    workspace_half_size: float = 0.16
    """Half side of the square the end effector may reach around the training hole, m."""
    peg_tilt_deg: float = 0.0
    """Fixed misalignment of the peg's axis from the hole's (vertical) axis, degrees, in
    [0, :data:`MAX_TILT_DEG`]. The tilt pivots about the peg tip: the TCP is calibrated at the tip,
    so the tip stays where the robot thinks it is and only the axis leans (see :func:`tilt_quat`)."""
    peg_tilt_azimuth_deg: float = 0.0
    """Direction of the tilt, degrees about +z from +x, base frame: the peg's upper end leans
    towards it (so the lowest point of the tip's edge is on that side too)."""
    grip_lateral_stiffness: float | None = None
    """Lateral stiffness of the grip, N/m per horizontal axis (x, y of the hand: two spring-loaded
    slide joints between the gripper and the peg); None: rigid, the peg welded to the hand (no joint)."""
    grip_angular_stiffness: float | None = None
    """Rotational stiffness of the grip about the hand's x and y axes, N*m/rad (two spring-loaded
    hinges through the grip point, the flange centre ``peg_length`` above the nominal tip); None: rigid."""
    robot: str = "cartesian"
    """What carries the hand: ``cartesian`` (three slide joints) or ``arm6`` (the 6-DoF arm,
    :mod:`pih.sim.arm6`); one of :data:`ROBOTS`."""

    def __post_init__(self) -> None:
        self._check_types()
        omega = math.sqrt(self.servo_kp / (self.hand_mass + self.peg_mass)) if self.servo_kp > 0 else 0.0
        checks = [
            (self.peg_diameter > 0, "peg_diameter must be positive"),
            (self.clearance > 0, "clearance must be positive (a 0 or negative gap cannot be inserted)"),
            (self.clearance < self.peg_diameter, "clearance must be smaller than the peg diameter"),
            (self.peg_length > self.hole_depth, "peg_length must exceed hole_depth"),
            (self.hole_depth > 0, "hole_depth must be positive"),
            (self.hole_depth < self.platform_height, "hole_depth must be below platform_height"),
            (self.chamfer == 0 or self.chamfer >= MIN_CHAMFER, f"chamfer must be 0 or at least {MIN_CHAMFER} m"),
            (self.chamfer < min(self.hole_depth, self.ring_thickness) / 2,
             f"chamfer must be under half the hole depth and under {self.ring_thickness / 2} m"),
            (self.ring_segments >= 12, "ring_segments must be >= 12"),
            (self.friction >= 0, "friction must be >= 0"),
            (self.timestep > 0, "timestep must be positive"),
            (self.solref_timeconst >= 2 * self.timestep - 1e-12, "solref_timeconst must be >= 2 x timestep"),
            (self.servo_kp > 0, "servo_kp must be positive"),
            (omega * self.timestep <= 0.5, "servo_kp is too stiff for the timestep (need sqrt(kp / mass) * timestep <= 0.5)"),
            (self.servo_damping_ratio > 0, "servo_damping_ratio must be positive"),
            (self.peg_mass > 0 and self.hand_mass > 0, "masses must be positive"),
            (self.image_size >= 16, "image_size must be >= 16"),
            (self.render_buffer >= self.image_size, "render_buffer must be >= image_size"),
            (0 < self.camera_fovy < 180, "camera_fovy must be between 0 and 180 degrees"),
            (self.workspace_half_size > 0, "workspace_half_size must be positive"),
            (self.platform_half_size > self.ring_outer_radius + 0.025, "platform too small"),
            (0 <= self.peg_tilt_deg <= MAX_TILT_DEG, f"peg_tilt_deg must be in [0, {MAX_TILT_DEG:g}] degrees"),
            *self._grip_checks(),
            (self.robot in ROBOTS, f"robot must be one of {', '.join(map(repr, ROBOTS))}, got {self.robot!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise PihError(f"invalid scene setting: {message}")

    def _grip_checks(self) -> list[tuple[bool, str]]:
        """Each compliant grip joint positive and stable at the timestep (explicit spring)."""
        checks = []
        for name, stiffness, inertia in (("grip_lateral_stiffness", self.grip_lateral_stiffness, self.peg_mass),
                                         ("grip_angular_stiffness", self.grip_angular_stiffness, self.peg_pivot_inertia)):
            if stiffness is None:
                continue
            checks.append((stiffness > 0, f"{name} must be positive (None: rigid)"))
            limit = (STABLE_OMEGA_DT / self.timestep) ** 2 * inertia
            checks.append((stiffness <= limit, f"{name} must be at most {limit:.4g} at this timestep and peg "
                                               f"(need sqrt(stiffness / inertia) * timestep <= {STABLE_OMEGA_DT})"))
        return checks

    def _check_types(self) -> None:
        """Every number finite and of the right kind, every tuple of the right length."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("float | None",) and value is None:
                continue
            if f.type in ("int", int):
                if not isinstance(value, numbers.Integral) or isinstance(value, bool):
                    raise PihError(f"invalid scene setting: {f.name} must be an integer, got {value!r}")
            elif f.type in ("float", float, "float | None"):
                if not _is_finite(value):
                    raise PihError(f"invalid scene setting: {f.name} must be a finite number, got {value!r}")
            elif f.type in ("str", str):
                if not isinstance(value, str):
                    raise PihError(f"invalid scene setting: {f.name} must be a name, got {value!r}")
            else:
                n = len(f.default) if isinstance(f.default, tuple) else None
                if not isinstance(value, (tuple, list)) or len(value) != n or not all(_is_finite(v) for v in value):
                    raise PihError(f"invalid scene setting: {f.name} must be {n} finite numbers, got {value!r}")

    @property
    def peg_radius(self) -> float:
        """Peg radius, m."""
        return self.peg_diameter / 2

    @property
    def hole_radius(self) -> float:
        """Radius of the hole's inscribed circle (the ring's apothem), m."""
        return (self.peg_diameter + self.clearance) / 2

    @property
    def ring_thickness(self) -> float:
        """Radial thickness of the hole's ring, m."""
        return 0.008

    @property
    def ring_outer_radius(self) -> float:
        """Outer radius of the hole's ring, m."""
        return self.hole_radius + self.ring_thickness

    @property
    def peg_pivot_inertia(self) -> float:
        """The peg's moment of inertia about a horizontal axis through the grip point (its top), kg*m^2."""
        L, r = self.peg_length, self.peg_radius
        return self.peg_mass * ((3 * r**2 + L**2) / 12 + (L / 2) ** 2)

    @property
    def compliant(self) -> bool:
        """Whether the grip has any compliant joint."""
        return self.grip_lateral_stiffness is not None or self.grip_angular_stiffness is not None

    def replace(self, **changes: object) -> "SceneConfig":
        """A copy with ``changes`` applied (validated like a new config)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-ready dict; the :data:`SCENE_LATER_FIELDS` only where they differ from their defaults."""
        d = dataclasses.asdict(self)
        for name, default in SCENE_LATER_FIELDS.items():
            if d[name] == default:
                del d[name]
        return d

    def reach(self) -> np.ndarray:
        """(3, 2) box the peg tip may reach, base frame, m: the workspace square around the
        training hole, heights from 5 mm under the hole's floor to 150 mm over the rim."""
        w, (x, y) = self.workspace_half_size, self.train_hole_xy
        z_floor = self.platform_height - self.hole_depth
        return np.array([[x - w, x + w], [y - w, y + w], [z_floor - 0.005, self.platform_height + 0.15]])

    def setpoint_box(self) -> np.ndarray:
        """(3, 2) box of the servo's Cartesian set-point, base frame, m: :meth:`reach`, with the
        lower z bound :data:`SETPOINT_DEPTH` under the rim (so pressing can trip the stop)."""
        box = self.reach()
        box[2, 0] = self.platform_height - SETPOINT_DEPTH
        return box


@dataclass(frozen=True)
class SceneNames:
    """Names of the elements other modules look up (the scene's public contract)."""

    hand_body: str = "ee"
    peg_body: str = "peg"
    peg_geom: str = "peg_collision"
    platform_body: str = "platform"
    ft_site: str = "ft_site"
    tip_site: str = "peg_tip"
    camera: str = "wrist_camera"
    outside_camera: str = "outside_camera"
    joints: tuple[str, str, str] = ("slide_x", "slide_y", "slide_z")
    actuators: tuple[str, str, str] = ("servo_x", "servo_y", "servo_z")
    force_sensor: str = "ft_force"
    torque_sensor: str = "ft_torque"
    gripper_body: str = "gripper"
    """Body welded to the hand that carries the F/T site when the peg may tilt or comply."""
    grip_body: str = "grip"
    """Massless body between gripper and peg that carries the grip joints (only when compliant)."""
    grip_joints: tuple[str, str, str, str] = ("grip_slide_x", "grip_slide_y", "grip_hinge_x", "grip_hinge_y")
    """The compliant grip joints (lateral slides, then hinges), present only where configured."""


NAMES = SceneNames()

SETPOINT_DEPTH = 0.05
"""How far below the rim the servo's z set-point may go, m. The tip itself cannot go below the
hole's floor; a set-point this deep into the platform lets pressing raise the contact force to
``servo_kp * SETPOINT_DEPTH`` (250 N at the default stiffness), past the protective stop for any
``servo_kp`` above 1000 N/m, as commanding a position-controlled arm into a table would."""


def _fmt(values: object) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(np.asarray(values, dtype=float)))


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo camera ``xyaxes`` so that the camera at ``pos`` looks at ``target`` (z up)."""
    forward = target - pos
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    x_axis = np.cross(forward, up)
    if np.linalg.norm(x_axis) < 1e-9:
        x_axis = np.array([0.0, -1.0, 0.0])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(x_axis, forward)
    return np.concatenate([x_axis, y_axis])


HOLE_WALL_SKIN = 0.0003
"""Radial thickness of the dark visual lining of the hole's wall, m (under a pixel at the start height)."""


def _corner_rays(i: int, n: int) -> list[np.ndarray]:
    """The two corner directions bounding side ``i`` of a regular N-gon (side ``i`` faces angle
    ``2 pi i / n``), scaled so that ``r * ray`` is the corner of the N-gon with apothem ``r``."""
    s = 1 / math.cos(math.pi / n)
    return [np.array([math.cos(a), math.sin(a)]) * s for a in (2 * math.pi * (i - 0.5) / n, 2 * math.pi * (i + 0.5) / n)]


def _sector_prism(i: int, n: int, r0: float, r1: float, z0: float, z1: float) -> np.ndarray:
    """(8, 3) vertices of segment ``i`` of an N-gon annulus: apothems ``r0`` to ``r1``, heights ``z0`` to ``z1``."""
    return np.array([[*(d * r), z] for d in _corner_rays(i, n) for r in (r0, r1) for z in (z0, z1)])


def _ring_geoms(cfg: SceneConfig, z_bottom: float, z_top: float) -> tuple[list[str], list[str]]:
    """Mesh assets and geoms of the hole's wall: N convex prisms tiling an N-gon annulus whose inner
    faces (apothem r_hole) are the sides of the hole.

    Prisms, not boxes: boxes wide enough to close the ring overlap behind the corners, and the
    convex collider then pushes a peg resting near a corner sideways off a neighbour's hidden
    face, into the hole (measured: 0.45 mm off-axis pegs entered at corners). Each segment is
    also drawn as two visual boxes: a thin dark lining at the wall (the hole's shadowed inside,
    since the renderer casts no shadows) and the blue rest.
    """
    n = cfg.ring_segments
    r_in, r_out, t, skin = cfg.hole_radius, cfg.ring_outer_radius, cfg.ring_thickness, HOLE_WALL_SKIN
    half_width = (r_in + t) * math.tan(math.pi / n)
    half_height = (z_top - z_bottom) / 2
    z_centre = z_bottom + half_height
    assets, geoms = [], []
    for i in range(n):
        prism = _sector_prism(i, n, r_in, r_out, z_bottom, z_top)
        assets.append(f'<mesh name="ring_{i:02d}" vertex="{_fmt(prism.ravel())}"/>')
        geoms.append(f'<geom name="ring_{i:02d}" class="collision" type="mesh" mesh="ring_{i:02d}"/>')
        theta = 2 * math.pi * i / n
        radial = np.array([math.cos(theta), math.sin(theta)])
        quat = _fmt([math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)])
        lining = _fmt([*((r_in + skin / 2) * radial), z_centre])
        rest = _fmt([*((r_in + skin + (t - skin) / 2) * radial), z_centre])
        geoms.append(
            f'<geom name="ring_{i:02d}_wall_visual" class="visual" material="hole_wall" type="box" '
            f'size="{_fmt([skin / 2, (r_in + skin) * math.tan(math.pi / n), half_height])}" pos="{lining}" quat="{quat}"/>'
        )
        geoms.append(
            f'<geom name="ring_{i:02d}_visual" class="visual" material="platform" type="box" '
            f'size="{_fmt([(t - skin) / 2, half_width, half_height])}" pos="{rest}" quat="{quat}"/>'
        )
    return assets, geoms


def _chamfer_meshes(cfg: SceneConfig) -> tuple[list[str], list[str]]:
    """Convex wedge meshes forming a 45-degree chamfer of size ``cfg.chamfer`` at the rim."""
    if cfg.chamfer <= 0:
        return [], []
    n, c = cfg.ring_segments, cfg.chamfer
    r_in, r_out = cfg.hole_radius, cfg.ring_outer_radius
    z_top = cfg.platform_height
    assets, geoms = [], []
    for i in range(n):
        profile = [(r_in, z_top - c), (r_in + c, z_top), (r_out, z_top), (r_out, z_top - c)]  # 45 degree cut
        verts = np.array([[*(d * r), z] for d in _corner_rays(i, n) for r, z in profile])
        assets.append(f'<mesh name="chamfer_{i:02d}" vertex="{_fmt(verts.ravel())}"/>')
        geoms.append(f'<geom name="chamfer_{i:02d}" class="collision" type="mesh" mesh="chamfer_{i:02d}"/>')
        geoms.append(
            f'<geom name="chamfer_{i:02d}_visual" class="visual" type="mesh" mesh="chamfer_{i:02d}" material="platform"/>'
        )
    return assets, geoms


def _frame_geoms(cfg: SceneConfig, z_bottom: float, z_top: float) -> list[str]:
    """Four slabs around the ring's square opening, plus the base box under everything."""
    p = cfg.platform_half_size
    a = cfg.ring_outer_radius / math.sqrt(2) * 0.999  # square opening fully covered by the ring
    hz = (z_top - z_bottom) / 2
    zc = z_bottom + hz
    slabs = {
        "frame_py": ([0, (a + p) / 2, zc], [p, (p - a) / 2, hz]),
        "frame_ny": ([0, -(a + p) / 2, zc], [p, (p - a) / 2, hz]),
        "frame_px": ([(a + p) / 2, 0, zc], [(p - a) / 2, a, hz]),
        "frame_nx": ([-(a + p) / 2, 0, zc], [(p - a) / 2, a, hz]),
    }
    geoms = []
    for name, (pos, size) in slabs.items():
        for cls, suffix in (("collision", ""), ("visual", "_visual")):
            geoms.append(
                f'<geom name="{name}{suffix}" class="{cls}" type="box" material="platform" '
                f'size="{_fmt(size)}" pos="{_fmt(pos)}"/>'
            )
    base_hz = z_bottom / 2
    for cls, suffix in (("collision", ""), ("visual", "_visual")):
        geoms.append(
            f'<geom name="base_box{suffix}" class="{cls}" type="box" material="platform" '
            f'size="{_fmt([p, p, base_hz])}" pos="{_fmt([0, 0, base_hz])}"/>'
        )
    return geoms


def tilt_quat(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) turning +z onto the tilted peg axis
    ``(sin t cos a, sin t sin a, cos t)``: a turn by ``t`` about the horizontal axis ``(-sin a, cos a, 0)``.
    Applied as the peg body's orientation, whose origin is the tip, it pivots the peg about its tip."""
    t, a = math.radians(tilt_deg) / 2, math.radians(azimuth_deg)
    return np.array([math.cos(t), -math.sin(a) * math.sin(t), math.cos(a) * math.sin(t), 0.0])


def _peg_geoms(cfg: SceneConfig, indent: str) -> str:
    """The peg's inertial, geoms and tip site, in the peg body's frame (origin at the tip, +z up its axis)."""
    n, L, r = NAMES, cfg.peg_length, cfg.peg_radius
    peg_inertia = cfg.peg_mass * np.array([(3 * r**2 + L**2) / 12, (3 * r**2 + L**2) / 12, r**2 / 2])
    lines = [
        f'<inertial pos="0 0 {L / 2}" mass="{cfg.peg_mass}" diaginertia="{_fmt(peg_inertia)}"/>',
        f'<geom name="{n.peg_geom}" class="collision" type="cylinder" size="{_fmt([r, L / 2])}" pos="0 0 {L / 2}"/>',
        f'<geom name="peg_visual" class="visual" type="cylinder" size="{_fmt([r, L / 2])}" pos="0 0 {L / 2}" material="peg"/>',
        f'<geom name="peg_tip_visual" class="visual" type="cylinder" size="{_fmt([r * 1.001, 0.0008])}" pos="0 0 0.0008" rgba="0.9 0.3 0.1 1"/>',
    ]
    return "".join(f"{indent}{line}\n" for line in lines)


def _grip_joints(cfg: SceneConfig, indent: str) -> str:
    """Spring-loaded grip joints (empty when rigid): lateral slides along the hand's x and y, then
    hinges about them through the grip point (the flange centre, ``peg_length`` above the nominal
    tip), each damped at :data:`GRIP_DAMPING_RATIO` of critical for the peg alone on that joint
    (``2 sqrt(k m)`` with the peg's mass, ``2 sqrt(k I)`` with its inertia about the grip point);
    rest position 0 (the nominal pose)."""
    n, lines = NAMES, []
    k = cfg.grip_lateral_stiffness
    if k is not None:
        c = 2 * GRIP_DAMPING_RATIO * math.sqrt(k * cfg.peg_mass)
        for name, axis in zip(n.grip_joints[:2], ("1 0 0", "0 1 0")):
            lines.append(f'<joint name="{name}" type="slide" axis="{axis}" stiffness="{k:.9g}" damping="{c:.6g}"/>')
    k = cfg.grip_angular_stiffness
    if k is not None:
        c = 2 * GRIP_DAMPING_RATIO * math.sqrt(k * cfg.peg_pivot_inertia)
        for name, axis in zip(n.grip_joints[2:], ("1 0 0", "0 1 0")):
            lines.append(f'<joint name="{name}" type="hinge" axis="{axis}" pos="0 0 {cfg.peg_length}" '
                         f'stiffness="{k:.9g}" damping="{c:.6g}"/>')
    return "".join(f"{indent}{line}\n" for line in lines)


def split_grip(cfg: SceneConfig, tiltable: bool = False) -> bool:
    """Whether the scene has a gripper body between hand and peg: when the peg tilts (fixed, or per
    episode: ``tiltable``) or its grip complies. Otherwise the peg is welded to the hand as always."""
    return tiltable or cfg.peg_tilt_deg != 0 or cfg.compliant


def _peg_mjcf(cfg: SceneConfig, tiltable: bool) -> str:
    """The peg's part of the hand body.

    Rigid and straight (the default): the peg body, welded to the hand, carries the F/T site, as
    it always did (the text is unchanged). Tilted or compliant: a massless ``gripper`` body welded
    to the hand carries the F/T site (its axes parallel to the hand's, at the flange), so the
    sensor measures the wrench the hand transmits to the subtree below it whatever the peg does
    there. With a compliant grip a massless ``grip`` body under it carries the grip joints
    (:func:`_grip_joints`, in the hand's axes), which the robot's encoders do not see. The peg body
    at the bottom is turned by :func:`tilt_quat` about its origin, the tip.
    """
    n, L = NAMES, cfg.peg_length
    tip = f'<site name="{n.tip_site}" pos="0 0 0" size="0.001"/>'
    ft = f'<site name="{n.ft_site}" pos="0 0 {L}" size="0.002"/>'
    if not split_grip(cfg, tiltable):
        return (f'      <body name="{n.peg_body}" pos="0 0 0">\n{_peg_geoms(cfg, "        ")}'
                f'        {ft}\n        {tip}\n      </body>\n')
    quat = _fmt(tilt_quat(cfg.peg_tilt_deg, cfg.peg_tilt_azimuth_deg))
    pad = "          " if cfg.compliant else "        "
    peg = (f'{pad}<body name="{n.peg_body}" pos="0 0 0" quat="{quat}">\n'
           f'{_peg_geoms(cfg, pad + "  ")}{pad}  {tip}\n{pad}</body>\n')
    if cfg.compliant:
        peg = (f'        <body name="{n.grip_body}" pos="0 0 0">\n{_grip_joints(cfg, "          ")}'
               f'{peg}        </body>\n')
    return f'      <body name="{n.gripper_body}" pos="0 0 0">\n        {ft}\n{peg}      </body>\n'


def hand_body(cfg: SceneConfig, joints: str = "", pos: str = "0 0 0", quat: str = "", tiltable: bool = False) -> str:
    """MJCF of the hand (the ``ee`` body, gravity compensated, origin at the peg tip, z along the
    peg towards the flange) with the wrist camera and the peg's part (:func:`_peg_mjcf`: the
    ``peg`` body welded to it with the F/T and tip sites, or the gripper, the grip joints and the
    tilted peg). Shared by every robot: ``joints`` are the Cartesian robot's slide joints (none on
    the arm), ``pos``/``quat`` place the hand in its parent's frame; ``tiltable``: see
    :func:`build_mjcf`."""
    n = NAMES
    L = cfg.peg_length
    cam_pos = np.array(cfg.camera_pos, dtype=float)
    cam_axes = _look_at_xyaxes(cam_pos, np.array(cfg.camera_target, dtype=float))
    orientation = f' quat="{quat}"' if quat else ""
    return f"""<body name="{n.hand_body}" pos="{pos}"{orientation} gravcomp="1">
      <inertial pos="0 0 {L + 0.02}" mass="{cfg.hand_mass}" diaginertia="0.002 0.002 0.002"/>{joints}
      <geom name="flange_visual" class="visual" type="cylinder" size="0.012 0.006" pos="0 0 {L + 0.006}" material="holder"/>
      <geom name="camera_mount_visual" class="visual" type="box" size="0.008 0.008 0.008"
            pos="{_fmt(cam_pos + np.array([0, 0, 0.009]))}" material="holder"/>
      <camera name="{n.camera}" pos="{_fmt(cam_pos)}" xyaxes="{_fmt(cam_axes)}" fovy="{cfg.camera_fovy}"/>
{_peg_mjcf(cfg, tiltable)}    </body>"""


@dataclass(frozen=True)
class RobotMjcf:
    """The robot's part of the scene's MJCF: ``body`` goes in the world body (it carries
    :func:`hand_body`), ``actuators`` in ``<actuator>``, ``size`` (e.g. ``<size .../>``, may be
    empty) at the top level."""

    body: str
    actuators: str
    size: str = ""


def _cartesian_mjcf(cfg: SceneConfig, tiltable: bool = False) -> RobotMjcf:
    """Three slide joints under stiff, critically damped position servos (the default robot)."""
    n = NAMES
    omega = math.sqrt(cfg.servo_kp / (cfg.hand_mass + cfg.peg_mass))
    kv = 2 * cfg.servo_damping_ratio * omega * (cfg.hand_mass + cfg.peg_mass)
    reach, setpoints = cfg.reach(), cfg.setpoint_box()
    joints = "".join(f'\n      <joint name="{j}" type="slide" axis="{axis}" range="{_fmt(reach[i])}"/>'
                     for i, (j, axis) in enumerate(zip(n.joints, ("1 0 0", "0 1 0", "0 0 1"))))
    actuators = "\n".join(
        f'    <position name="{a}" joint="{j}" kp="{cfg.servo_kp}" kv="{kv:.6g}" ctrlrange="{_fmt(setpoints[i])}"/>'
        for i, (a, j) in enumerate(zip(n.actuators, n.joints)))
    return RobotMjcf(hand_body(cfg, joints, tiltable=tiltable), actuators)


def _robot_mjcf(cfg: SceneConfig, tiltable: bool = False) -> RobotMjcf:
    if cfg.robot == "arm6":
        from pih.sim import arm6  # arm6 builds on this module's hand; imported when used

        return arm6.arm_mjcf(cfg, lambda robot: _scene_mjcf(cfg, robot), tiltable=tiltable)
    return _cartesian_mjcf(cfg, tiltable)


def build_mjcf(cfg: SceneConfig, *, tiltable: bool = False) -> str:
    """Return the MJCF text of the scene described by ``cfg``; ``tiltable`` adds the gripper body
    (:func:`split_grip`) even at zero tilt, so the environment can tilt the peg per episode by
    writing ``model.body_quat`` (no recompile)."""
    return _scene_mjcf(cfg, _robot_mjcf(cfg, tiltable))


def _scene_mjcf(cfg: SceneConfig, robot: RobotMjcf) -> str:
    """The scene's MJCF around ``robot``'s part of it."""
    n = NAMES
    z_top = cfg.platform_height
    z_floor = z_top - cfg.hole_depth
    ring_top = z_top - cfg.chamfer
    ring_assets, ring_geoms = _ring_geoms(cfg, z_floor, ring_top)
    chamfer_assets, chamfer_geoms = _chamfer_meshes(cfg)
    platform_geoms = ring_geoms + chamfer_geoms + _frame_geoms(cfg, z_floor, z_top)
    size = f"\n  {robot.size}" if robot.size else ""
    return f"""
<mujoco model="pih_peg_in_hole">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" integrator="implicitfast" cone="elliptic" impratio="10"/>{size}
  <visual>
    <global offwidth="{cfg.render_buffer}" offheight="{cfg.render_buffer}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <asset>
    <material name="platform" rgba="0.15 0.35 0.85 1" specular="0.1" reflectance="0"/>
    <material name="hole_floor" rgba="0.03 0.03 0.05 1" specular="0" reflectance="0"/>
    <material name="hole_wall" rgba="0.03 0.06 0.16 1" specular="0" reflectance="0"/>
    <material name="peg" rgba="0.85 0.85 0.8 1" specular="0.2" reflectance="0"/>
    <material name="holder" rgba="0.2 0.7 0.3 1" reflectance="0"/>
    <material name="table" rgba="0.55 0.5 0.45 1" reflectance="0"/>
    {"".join(ring_assets + chamfer_assets)}
  </asset>
  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" density="0"/>
    </default>
    <default class="collision">
      <geom group="3" rgba="1 0 0 0.3" friction="{cfg.friction} 0.005 0.0001"
            solref="{cfg.solref_timeconst} 1" solimp="0.95 0.99 0.0005" margin="0" density="0"/>
    </default>
  </default>
  <worldbody>
    <light name="key" directional="true" castshadow="false" pos="0 0 1" dir="0.3 0.2 -1" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
    <geom name="table_visual" class="visual" type="box" size="0.6 0.6 0.01" pos="0 0 -0.01" material="table"/>
    <camera name="{n.outside_camera}" mode="targetbody" target="{n.platform_body}" pos="{_fmt([cfg.train_hole_xy[0] + 0.17, cfg.train_hole_xy[1] - 0.17, 0.17])}" fovy="45"/>
    <body name="{n.platform_body}" pos="0 0 0">
      {"".join(platform_geoms)}
      <geom name="hole_floor_visual" class="visual" type="cylinder" material="hole_floor"
            size="{_fmt([cfg.hole_radius, 0.0002])}" pos="{_fmt([0, 0, z_floor + 0.0002])}"/>
    </body>
    {robot.body}
  </worldbody>
  <actuator>
{robot.actuators}
  </actuator>
  <sensor>
    <force name="{n.force_sensor}" site="{n.ft_site}"/>
    <torque name="{n.torque_sensor}" site="{n.ft_site}"/>
  </sensor>
</mujoco>
"""


def build_model(cfg: SceneConfig, *, tiltable: bool = False, history: int = 0) -> mujoco.MjModel:
    """Compile the scene (``tiltable``: see :func:`build_mjcf`; ``history`` > 0: the F/T sensors
    keep that many substeps' readings, see :func:`pih.sim.windows.add_window_history`). Raises
    :class:`PihError` when MuJoCo rejects the generated model."""
    try:
        if not history:
            return mujoco.MjModel.from_xml_string(build_mjcf(cfg, tiltable=tiltable))
        from pih.sim.windows import add_window_history

        spec = mujoco.MjSpec.from_string(build_mjcf(cfg, tiltable=tiltable))
        add_window_history(spec, history)
        return spec.compile()
    except ValueError as exc:  # mujoco reports compile errors as ValueError
        raise PihError(f"scene does not compile: {exc}") from exc
