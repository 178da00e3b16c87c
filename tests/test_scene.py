"""The MJCF scene, the Cartesian servo and the F/T sensor: what the contact model really does.

The clearance tests push the peg down through the environment, as a policy would, at the fastest
and at a slow set-point speed: a peg whose axis is within half the clearance of the hole's goes in
to full depth, one further off stays on the rim with a finite force; a bisection locates the
offset where it stops entering (the README's measured thresholds) to a micrometre.
"""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads; registers the env)
import math

import mujoco
import numpy as np
import pytest

from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
from pih.errors import PihError
from pih.sim.robot import GRAVITY, CartesianServo
from pih.sim.scene import NAMES, SETPOINT_DEPTH, SceneConfig, build_mjcf, build_model
from pih.sim.sensors import RANGE, FTNoise, ForceTorqueSensor

VARIANTS = [
    SceneConfig(),
    SceneConfig(chamfer=0.001),
    SceneConfig(clearance=0.0003),
    SceneConfig(clearance=0.002, chamfer=0.0005),
    SceneConfig(ring_segments=12),
    SceneConfig(ring_segments=48),
    SceneConfig(peg_diameter=0.016, hole_depth=0.02),
]
COLLISION = np.array([0, 0, 0, 1, 0, 0], dtype=np.uint8)
"""mj_ray geom-group mask of the collision geoms (group 3)."""


def _sim(cfg: SceneConfig) -> tuple[mujoco.MjModel, mujoco.MjData, CartesianServo, ForceTorqueSensor]:
    """Model, data, servo and sensor with the platform at the training hole (inside the reach)."""
    model = build_model(cfg)
    model.body_pos[model.body(NAMES.platform_body).id] = [*cfg.train_hole_xy, 0.0]
    data = mujoco.MjData(model)
    return model, data, CartesianServo(model, cfg), ForceTorqueSensor(model)


def _hole(cfg: SceneConfig) -> np.ndarray:
    return np.array([*cfg.train_hole_xy, cfg.platform_height])


def _ray(model: mujoco.MjModel, data: mujoco.MjData, start: np.ndarray, direction: np.ndarray) -> float:
    """Distance from ``start`` along ``direction`` to the first collision geom (inf if none)."""
    geom = np.array([-1], dtype=np.int32)
    dist = mujoco.mj_ray(model, data, start, direction / np.linalg.norm(direction), COLLISION, 1, -1, geom)
    return math.inf if dist < 0 else dist


# ------------------------------------------------------------------ structure
def _id(c: SceneConfig) -> str:
    return f"d{c.peg_diameter * 1e3:g}-clr{c.clearance * 1e3:g}-ch{c.chamfer * 1e3:g}-n{c.ring_segments}"


@pytest.mark.parametrize("cfg", VARIANTS, ids=_id)
def test_scene_compiles_and_every_element_is_named(cfg: SceneConfig) -> None:
    model = build_model(cfg)
    kinds = {
        "body": (model.nbody, model.body), "geom": (model.ngeom, model.geom), "site": (model.nsite, model.site),
        "sensor": (model.nsensor, model.sensor), "joint": (model.njnt, model.joint),
        "actuator": (model.nu, model.actuator), "camera": (model.ncam, model.camera),
        "light": (model.nlight, model.light), "mesh": (model.nmesh, model.mesh),
    }
    for kind, (count, get) in kinds.items():
        names = [get(i).name for i in range(count)]
        start = 1 if kind == "body" else 0  # the world body is MuJoCo's own
        assert all(names[start:]), f"unnamed {kind}"
        assert len(set(names)) == len(names), f"duplicate {kind} names"
    for name in (NAMES.hand_body, NAMES.peg_body, NAMES.platform_body):
        model.body(name)
    model.geom(NAMES.peg_geom), model.site(NAMES.ft_site), model.site(NAMES.tip_site)
    model.camera(NAMES.camera), model.camera(NAMES.outside_camera)
    model.sensor(NAMES.force_sensor), model.sensor(NAMES.torque_sensor)
    assert model.nmesh == cfg.ring_segments * (2 if cfg.chamfer > 0 else 1)  # wall prisms (+ chamfer wedges)


@pytest.mark.parametrize("cfg", [VARIANTS[0], VARIANTS[1]], ids=["sharp", "chamfer"])
def test_visual_geoms_never_collide_and_collision_geoms_are_never_rendered(cfg: SceneConfig) -> None:
    model = build_model(cfg)
    shown = mujoco.MjvOption().geomgroup  # what mujoco.Renderer draws by default
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    names = [model.geom(i).name for i in range(model.ngeom)]
    assert colliding.sum() >= cfg.ring_segments + 6
    for i, name in enumerate(names):
        rendered = bool(shown[model.geom_group[i]])
        assert rendered != colliding[i], f"geom {name}: rendered={rendered}, collides={colliding[i]}"
        assert name.endswith("_visual") == rendered, f"geom {name} is in the wrong class"
    assert not any(colliding[i] for i in range(model.ngeom) if model.geom_bodyid[i] == model.body(NAMES.hand_body).id)
    assert model.geom_margin[colliding].max() == 0.0  # a margin would inflate the rim into the gap


def _geom_vertices(model: mujoco.MjModel, geom: int) -> np.ndarray:
    """(V, 3) vertices of a mesh geom in its body's frame."""
    mesh = model.geom_dataid[geom]
    start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[geom])
    return model.mesh_vert[start:start + count] @ rot.reshape(3, 3).T + model.geom_pos[geom]


@pytest.mark.parametrize("cfg", VARIANTS, ids=_id)
def test_hole_inscribed_radius_is_peg_radius_plus_half_the_clearance(cfg: SceneConfig) -> None:
    """From the compiled wall segments: each one's innermost face is a side of the N-gon whose
    apothem is r_peg + clearance / 2, facing the hole's axis; together they close the ring."""
    model = build_model(cfg)
    n, expected = cfg.ring_segments, cfg.peg_radius + cfg.clearance / 2
    assert cfg.hole_radius == pytest.approx(expected, abs=1e-12)
    ring = [i for i in range(model.ngeom) if model.geom(i).name.startswith("ring_") and model.geom_contype[i]]
    assert len(ring) == n
    corners = []
    for k, geom in enumerate(ring):
        verts = _geom_vertices(model, geom)
        assert len(verts) == 8
        normal = np.array([math.cos(2 * math.pi * k / n), math.sin(2 * math.pi * k / n)])
        apothems = verts[:, :2] @ normal  # distance of each vertex's plane from the axis
        inner = verts[np.isclose(apothems, apothems.min(), atol=1e-9)]
        assert len(inner) == 4  # a flat inner face, normal to ``normal``
        assert apothems.min() == pytest.approx(expected, abs=1e-9)
        assert np.linalg.norm(inner[:, :2], axis=1) == pytest.approx(expected / math.cos(math.pi / n), abs=1e-9)
        corners.append(inner[:, :2])
    for k in range(n):  # each face ends where the next begins: no gap, no overlap
        gaps = np.linalg.norm(corners[k][:, None] - corners[(k + 1) % n][None], axis=2)
        assert (gaps < 1e-9).sum() == 4  # one shared corner (top and bottom vertex of each face)


@pytest.mark.parametrize("cfg", [VARIANTS[0], VARIANTS[1], VARIANTS[4]], ids=["sharp", "chamfer", "n12"])
def test_collision_surfaces_by_ray_casting(cfg: SceneConfig) -> None:
    """The hole is open to the floor, its wall is at the inscribed radius in every direction, the top
    is closed everywhere else on the platform, and a chamfer is a 45 degree cone."""
    model, data, _, _ = _sim(cfg)
    mujoco.mj_forward(model, data)
    hole, r_in = _hole(cfg), cfg.hole_radius
    corner = r_in / math.cos(math.pi / cfg.ring_segments)
    down = np.array([0.0, 0.0, -1.0])
    above = hole + [0.0, 0.0, 0.01]
    assert _ray(model, data, above, down) == pytest.approx(0.01 + cfg.hole_depth, abs=1e-9)
    for k in range(72):
        a = 2 * math.pi * k / 72
        u = np.array([math.cos(a), math.sin(a), 0.0])
        wall = _ray(model, data, hole - [0, 0, cfg.hole_depth / 2], u)
        assert r_in - 1e-9 <= wall <= corner + 1e-9
        for rho in (corner + cfg.chamfer + 1e-4, 8e-3 + cfg.chamfer, 0.0135, 0.02, 0.03, 0.045):
            top = _ray(model, data, above + rho * u, down)
            assert top == pytest.approx(0.01, abs=1e-9), f"gap in the top surface at r={rho}, angle {a:.2f}"
        if cfg.chamfer > 0:
            rho = r_in + cfg.chamfer / 2  # halfway up the chamfer, along a face's normal
            normal = np.array([math.cos(2 * math.pi * (k % cfg.ring_segments) / cfg.ring_segments),
                               math.sin(2 * math.pi * (k % cfg.ring_segments) / cfg.ring_segments), 0.0])
            assert _ray(model, data, above + rho * normal, down) == pytest.approx(0.01 + cfg.chamfer / 2, abs=1e-6)


def test_random_controls_raise_no_mujoco_warnings() -> None:
    for cfg in (SceneConfig(), SceneConfig(chamfer=0.001, friction=1.0, servo_kp=20000.0)):
        model, data, servo, _ = _sim(cfg)
        rng = np.random.default_rng(0)
        hole = _hole(cfg)
        servo.reset(data, hole + [0.002, 0.0, 0.005])
        lo, hi = hole + [-0.015, -0.015, -0.03], hole + [0.015, 0.015, 0.01]
        for _ in range(40):  # a new random set-point every 20 ms, many of them inside the platform
            data.ctrl[:] = rng.uniform(lo, hi)
            mujoco.mj_step(model, data, nstep=20)
        assert not data.warning.number.any(), data.warning.number  # counts per mjtWarning
        assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))


def test_setpoint_may_go_deep_into_the_platform_but_not_the_joints() -> None:
    cfg = SceneConfig()
    model = build_model(cfg)
    z = model.joint(NAMES.joints[2]).id
    assert model.actuator_ctrlrange[model.actuator(NAMES.actuators[2]).id, 0] == pytest.approx(
        cfg.platform_height - SETPOINT_DEPTH)
    assert model.jnt_range[z, 0] < cfg.platform_height - cfg.hole_depth  # the tip can reach the floor


def test_cartesian_setpoint_stops_at_the_edge_of_its_box() -> None:
    """Commands past the set-point box leave the set-point on its edge (no wind-up): one step back
    moves it back by that step."""
    cfg = SceneConfig()
    model, data, servo, _ = _sim(cfg)
    servo.reset(data, _hole(cfg) + [0.0, 0.0, 0.02])
    edge = cfg.setpoint_box()[0, 1]
    for _ in range(100):  # 200 mm along +x: the box ends 160 mm from the hole
        servo.command(data, np.array([0.002, 0.0, 0.0]))
    assert servo.setpoint(data)[0] == pytest.approx(edge, abs=1e-12)
    assert servo.command(data, np.array([-0.002, 0.0, 0.0]))[0] == pytest.approx(edge - 0.002, abs=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"clearance": -0.0007}, "clearance must be positive"),
        ({"clearance": 0.0}, "clearance must be positive"),
        ({"clearance": float("nan")}, "clearance must be a finite number"),
        ({"friction": float("inf")}, "friction must be a finite number"),
        ({"ring_segments": 8}, "ring_segments must be >= 12"),
        ({"ring_segments": 24.5}, "ring_segments must be an integer"),
        ({"chamfer": 0.005}, "chamfer must be under"),
        ({"chamfer": -0.001}, "chamfer must be 0 or at least"),
        ({"chamfer": 1e-9}, "chamfer must be 0 or at least"),
        ({"timestep": 0.0}, "timestep must be positive"),
        ({"solref_timeconst": 0.001}, "solref_timeconst must be >= 2 x timestep"),
        ({"servo_kp": -1.0}, "servo_kp must be positive"),
        ({"servo_kp": 1e7}, "servo_kp is too stiff for the timestep"),
        ({"camera_pos": (0.0, 0.0)}, "camera_pos must be 3 finite numbers"),
        ({"peg_length": 0.01}, "peg_length must exceed hole_depth"),
        ({"clearance": 0.01}, "clearance must be smaller than the peg diameter"),
        ({"hole_depth": 0.03}, "hole_depth must be below platform_height"),
        ({"render_buffer": 30}, "render_buffer must be >= image_size"),
    ],
)
def test_invalid_scene_settings_raise_a_clear_pih_error(kwargs: dict, message: str) -> None:
    with pytest.raises(PihError, match=f"invalid scene setting: {message}"):
        SceneConfig(**kwargs)


def test_build_mjcf_is_deterministic() -> None:
    assert build_mjcf(SceneConfig(chamfer=0.001)) == build_mjcf(SceneConfig(chamfer=0.001))


# ------------------------------------------------------------------ clearance
DIRECTIONS = [0.0, math.pi / 24, math.pi / 4, 7 * math.pi / 24, 0.6 * math.pi, math.pi, 35 * math.pi / 24, 1.7 * math.pi]
"""Lateral offset directions (rad): face normals (0, pi), the polygon's corner directions (k pi/24,
k odd, for 24 segments) and directions in between."""


def _push_down(env: PegInHoleEnv, offset: float, angle: float, speed: float) -> tuple[str, float, float, float]:
    """Lower the peg, axis ``offset`` m off the hole's, at ``speed`` m per step; returns the
    outcome, the final depth (m), the lowest tip height relative to the rim (m) and the peak force (N)."""
    _, info = env.reset(seed=0, options={"peg_offset": (offset * math.cos(angle), offset * math.sin(angle))})
    rim, lowest = info["hole_position"][2], math.inf
    for _ in range(int(0.045 / speed)):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, -speed], dtype=np.float32))
        lowest = min(lowest, env.tip()[2] - rim)
        if terminated:
            break
    return info["outcome"], env.depth(), lowest, info["peak_force"]


@pytest.fixture(scope="module")
def env() -> PegInHoleEnv:
    e = PegInHoleEnv(EnvConfig(observe_image=False))
    yield e
    e.close()


@pytest.mark.parametrize("speed", [0.002, 0.0007], ids=["fastest", "slow"])
@pytest.mark.parametrize("offset", [0.0, 0.00025, 0.0003])
def test_peg_within_half_the_clearance_enters_to_full_depth(env: PegInHoleEnv, offset: float, speed: float) -> None:
    for angle in DIRECTIONS if offset else [0.0]:
        outcome, depth, _, force = _push_down(env, offset, angle, speed)
        assert outcome == "full", (offset, angle, outcome)
        assert depth >= env.config.outcomes.full_depth
        assert force < 20.0  # it slid in; nothing jammed


@pytest.mark.parametrize("speed", [0.002, 0.0007], ids=["fastest", "slow"])
@pytest.mark.parametrize("offset", [0.00045, 0.001, 0.003])
def test_peg_beyond_half_the_clearance_stays_on_the_rim(env: PegInHoleEnv, offset: float, speed: float) -> None:
    limit = env.config.outcomes.force_limit
    for angle in DIRECTIONS:
        outcome, depth, lowest, force = _push_down(env, offset, angle, speed)
        assert outcome == "force_abort", (offset, angle, outcome)  # pressed until the protective stop
        assert depth < 1e-4 and lowest > -1e-4, (offset, angle, depth, lowest)
        assert limit < force < limit + 30.0  # finite: the servo's stiffness, not an explosion


THRESHOLDS = [  # (clearance, speed m per step, offset where the peg stops entering, m), mujoco 4.0.1
    (0.0007, 0.0007, 0.35385e-3),  # slow approach, 14 mm/s (nominal: half the clearance, 0.35 mm)
    (0.0007, 0.002, 0.40324e-3),  # the fastest allowed approach, 40 mm/s: it enters 50 um further off axis
    (0.0014, 0.0007, 0.70376e-3),
    (0.0014, 0.002, 0.75066e-3),
]
"""Measured by bisection to 0.01 um along a face normal (angle 0); the README quotes them."""
THRESHOLD_TOLERANCE = 2e-6
"""How far (m) the located threshold may drift before the test fails: two bisection widths."""


def _entry_threshold(env: PegInHoleEnv, speed: float, steps: int = 7) -> float:
    """Bisect the lateral offset (m, along a face normal) between one that enters to full depth and
    one that is blocked, starting from [half the clearance - 50 um, + 100 um]; ``steps`` halvings
    leave a bracket of 150 / 2^steps um (1.2 um at 7); returns its middle."""
    half = env.config.scene.clearance / 2
    lo, hi = half - 5e-5, half + 1e-4
    assert _push_down(env, lo, 0.0, speed)[0] == "full" and _push_down(env, hi, 0.0, speed)[0] == "force_abort"
    for _ in range(steps):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _push_down(env, mid, 0.0, speed)[0] == "full" else (lo, mid)
    return (lo + hi) / 2


@pytest.mark.parametrize(("clearance", "speed", "threshold"), THRESHOLDS,
                         ids=["0.7mm-slow", "0.7mm-fastest", "1.4mm-slow", "1.4mm-fastest"])
def test_entry_threshold_is_the_measured_one(env: PegInHoleEnv, clearance: float, speed: float,
                                             threshold: float) -> None:
    """The offset where a peg stops going in, located to about a micrometre: drift in the contact
    model (solref, the wall's prisms, MuJoCo's solver) moves it."""
    if clearance != env.config.scene.clearance:
        env = PegInHoleEnv(EnvConfig(scene=SceneConfig(clearance=clearance), observe_image=False))
    try:
        assert _entry_threshold(env, speed) == pytest.approx(threshold, abs=THRESHOLD_TOLERANCE)
    finally:
        if clearance != SceneConfig().clearance:
            env.close()


def test_threshold_moves_with_the_clearance() -> None:
    wide = PegInHoleEnv(EnvConfig(scene=SceneConfig(clearance=0.0014), observe_image=False))
    try:
        for angle in (0.0, math.pi / 24, 1.1 * math.pi):
            assert _push_down(wide, 0.0006, angle, 0.002)[0] == "full"  # would be blocked at 0.7 mm
            outcome, _, lowest, _ = _push_down(wide, 0.00085, angle, 0.002)
            assert outcome == "force_abort" and lowest > -1e-4
    finally:
        wide.close()


def test_chamfer_guides_a_peg_that_a_sharp_rim_blocks() -> None:
    chamfered = PegInHoleEnv(EnvConfig(scene=SceneConfig(chamfer=0.001), observe_image=False))
    try:
        assert _push_down(chamfered, 0.001, 0.3, 0.002)[0] == "full"
        assert _push_down(chamfered, 0.0016, 0.3, 0.002)[0] == "force_abort"
    finally:
        chamfered.close()


# ------------------------------------------------------------------ servo and F/T sensor
def _press(cfg: SceneConfig, depth: float, settle: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Rest the peg on the flat top 25 mm from the hole, set-point ``depth`` m below the rim;
    returns the wrench (6,) and the tip position (3,) after ``settle`` ms."""
    model, data, servo, sensor = _sim(cfg)
    surface = _hole(cfg) + [0.025, 0.0, 0.0]
    servo.reset(data, surface + [0.0, 0.0, 0.001])
    servo.command(data, np.array([0.0, 0.0, -0.001 - depth]))
    mujoco.mj_step(model, data, nstep=settle)
    assert not data.warning.number.any()
    return sensor.true_wrench(data), servo.tip_position(data)


def test_ft_reads_the_peg_weight_at_rest_in_free_air() -> None:
    for mass in (0.05, 0.2):
        cfg = SceneConfig(peg_mass=mass)
        model, data, servo, sensor = _sim(cfg)
        servo.reset(data, _hole(cfg) + [0.01, 0.0, 0.02])
        mujoco.mj_step(model, data, nstep=200)
        np.testing.assert_allclose(sensor.true_wrench(data), [0, 0, mass * GRAVITY, 0, 0, 0], atol=1e-6)
        np.testing.assert_allclose(servo.tip_position(data), _hole(cfg) + [0.01, 0.0, 0.02], atol=1e-7)


@pytest.mark.parametrize("kp", [5000.0, 12000.0])
def test_pressing_gives_a_finite_force_of_kp_times_depth(kp: float) -> None:
    cfg = SceneConfig(servo_kp=kp)
    weight = cfg.peg_mass * GRAVITY
    for depth in (0.0005, 0.002, 0.004):
        wrench, tip = _press(cfg, depth)
        contact = weight - wrench[2]  # pressing down with N lowers fz by N
        assert contact == pytest.approx(kp * depth, rel=0.02), depth
        assert np.abs(wrench[:2]).max() < 1e-3  # straight down: no shear
        # and no moment beyond a centre of pressure within a tenth of the peg's radius of its axis
        assert np.abs(wrench[3:]).max() < 0.1 * cfg.peg_radius * contact
        assert -1e-4 < tip[2] - cfg.platform_height < 0  # a stiff contact: under 0.1 mm penetration


def test_pressing_is_repeatable() -> None:
    a = _press(SceneConfig(), 0.003, settle=300)
    b = _press(SceneConfig(), 0.003, settle=300)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_lateral_push_in_the_hole_reads_the_flange_force_and_its_moment() -> None:
    """Sign convention: the flange's wrench on the peg, torque about the flange point."""
    cfg = SceneConfig()
    model, data, servo, sensor = _sim(cfg)
    hole = _hole(cfg)
    servo.reset(data, hole - [0.0, 0.0, 0.008])  # 8 mm deep, centred
    servo.command(data, np.array([0.002, 0.0, 0.0]))  # push towards +x into the wall
    mujoco.mj_step(model, data, nstep=500)
    fx, fy, _, tx, ty, tz = sensor.true_wrench(data)
    assert fx == pytest.approx(cfg.servo_kp * (0.002 - cfg.clearance / 2), rel=0.05)  # the flange pushes +x
    lever = -ty / fx  # contact point's distance below the flange
    assert cfg.peg_length - 0.008 <= lever <= cfg.peg_length + 1e-6
    assert abs(fy) < 1e-3 and abs(tx) < 1e-4 and abs(tz) < 1e-4


def test_noise_and_bias_are_seeded_and_have_the_configured_statistics() -> None:
    model = build_model(SceneConfig())
    noise = FTNoise(force_std=0.5, torque_std=0.02, force_bias=(1.0, -2.0, 3.0), torque_bias=(0.1, 0.0, -0.1))
    sensor = ForceTorqueSensor(model, noise)
    wrench = np.array([0.0, 0.0, 0.4905, 0.0, 0.0, 0.0])
    draws = np.array([sensor.measure(wrench, np.random.default_rng(7)) for _ in range(2)])
    np.testing.assert_array_equal(draws[0], draws[1])  # same seed, same noise
    assert not np.array_equal(sensor.measure(wrench, np.random.default_rng(8)), draws[0])
    rng = np.random.default_rng(0)
    many = np.array([sensor.measure(wrench, rng) for _ in range(4000)])
    bias = np.array([*noise.force_bias, *noise.torque_bias])
    np.testing.assert_allclose(many.mean(axis=0), wrench + bias, atol=0.05)
    np.testing.assert_allclose(many.std(axis=0), [0.5] * 3 + [0.02] * 3, rtol=0.06)


def test_noiseless_reading_draws_nothing_and_saturates_at_the_range() -> None:
    sensor = ForceTorqueSensor(build_model(SceneConfig()), FTNoise(force_bias=(0.0, 0.0, 1.0)))
    rng = np.random.default_rng(3)
    state = rng.bit_generator.state
    reading = sensor.measure(np.array([0.0, 500.0, -1.0, 0.0, -50.0, 0.0]), rng)
    assert rng.bit_generator.state == state  # the env's other draws do not depend on the sensor
    np.testing.assert_array_equal(reading, [0.0, RANGE[1], 0.0, 0.0, -RANGE[4], 0.0])


def test_readings_saturate_at_the_rated_200_n_and_10_n_m() -> None:
    """The documented range, by value: 150 N and 9.5 N*m pass, 250 N and 12 N*m read as 200 N and 10 N*m."""
    sensor = ForceTorqueSensor(build_model(SceneConfig()))
    reading = sensor.measure(np.array([150.0, -199.0, -250.0, 9.5, -9.9, -12.0]), np.random.default_rng(0))
    np.testing.assert_array_equal(reading, [150.0, -199.0, -200.0, 9.5, -9.9, -10.0])


@pytest.mark.parametrize(
    "kwargs", [{"force_std": -1.0}, {"torque_std": float("nan")}, {"force_bias": (0.0, 1.0)}, {"torque_bias": (0, 0, float("inf"))}]
)
def test_invalid_noise_settings_raise_pih_error(kwargs: dict) -> None:
    with pytest.raises(PihError, match="invalid sensor setting"):
        FTNoise(**kwargs)
