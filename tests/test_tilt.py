"""Peg tilt, jamming and grip compliance (issue 12, section 2): what the contact model really does.

Every case is constructed: the peg starts 20 mm above the rim, its tip over the hole centre (or a
given lateral offset), and the servo lowers the set-point straight down at 0.7 mm per step
(14 mm/s, quasi-static) until full depth (``OutcomeThresholds.full_depth``, 12 mm), the protective
stop (50 N) or 64 steps. No policy, no expert. Default clearance (0.7 mm diametral on a 10 mm peg,
c = 0.7 / 10.7 = 0.065), 15 mm deep sharp-rimmed hole, friction 0.3; the tilt leans the peg's top
towards +x (azimuth 0, a face normal of the 24-gon), pivoting about the tip.

Measured (mujoco 4.0.1; see also :mod:`pih.sim.scene`):

- Jamming angle of a rigidly held peg: 3.44 degrees (bisection, bracket 3.4375 to 3.4453, the
  same at 1.5 mm per step). Beyond it the peg stops at two-point contact short of full depth and
  the servo presses until the stop. Classical estimate: a peg that cannot turn stops where it
  spans the hole, two-point contact at depth ``l2 = c D / theta`` (exactly ``(l + r sin t) tan t +
  2 r cos t = D``), so it reaches 12 mm below ``atan(0.7 / 12) = 3.34`` degrees. The 0.10 degree
  gap is contact penetration (about 0.01 mm at each of the two contacts at 50 N), multiplied into
  depth by ``1 / theta`` (about 17) at the wedge. Whitney's friction wedging limit for a peg free
  to turn, ``theta > c / mu = 0.065 / 0.3 = 0.218 rad = 12.5`` degrees (two-point contact at
  ``l / D < mu``), lies far beyond: here the limit is geometric, because the servo cannot turn the
  peg, and friction does not enter it (over the tested 0.1 to 1: at 4.5 degrees the peg stops
  0.04 mm / 0.007 mm of overlap past its two-point depth; frictionless, the walls give way).
- With a lateral grip compliance alone (2000 N/m) the jamming angle is 3.93 degrees. The peg still
  cannot turn; it gets deeper because MuJoCo's contact softness (``solref`` as a time constant)
  scales with the effective mass behind the contact, which drops from the hand's 1.05 kg to the
  peg's 50 g: at the wedge the wall is penetrated about 0.05 mm at 25 N instead of 0.013 mm at
  50 N. That part is a simulation artefact, not a benefit of compliance.
- With a rotational grip compliance (5 N*m/rad about the flange) the peg turns into the hole:
  jamming angle 7.03 degrees (6.64 at 1.5 mm per step); lateral 2000 N/m plus angular 5 N*m/rad
  enters at 8 degrees with a 30 N peak.
- Peak contact force |F| (N, window means less the weight) and peak tared |tau_xy| (N*mm) while
  inserting, rigid grip, offset towards the lean (the other way the peg touches nothing):

  ========  ===========  ===========  ===========  ============
  tilt      0 mm         0.1 mm       0.2 mm       0.3 mm
  ========  ===========  ===========  ===========  ============
  0 deg     0.09 / 0     0.09 / 0     0.09 / 0     0.09 / 0
  0.5 deg   0.09 / 0     0.09 / 0     0.09 / 0     0.71 / 11.7
  1 deg     0.09 / 0     0.09 / 0     0.88 / 11.7  1.30 / 29.3
  2 deg     0.71 / 15.9  1.28 / 32.1  1.82 / 50.6  2.62 / 90.6
  3 deg     2.21 / 76.0  2.45 / 84.4  3.52 / 87.5  3.46 / 107.5
  ========  ===========  ===========  ===========  ============

  (0.09 N is the servo's own acceleration of the peg.) Contact, and so force, appears exactly
  where the one-point contact depth ``(c D / 2 - offset) / theta`` falls above full depth; past
  it force and torque grow with tilt and with offset. With the grip at 2000 N/m and 5 N*m/rad the
  same cases peak at 0.09 to 0.75 N and 0 to 22 N*mm (2 deg, 0.3 mm: 0.41 N, 13.9 N*mm; 3 deg,
  0.3 mm: 0.75 N, 22.1 N*mm): compliance lowers the contact wrench 4 to 7 times.
"""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads)
import hashlib
import json
import math

import mujoco
import numpy as np
import pytest

from pih.envs.peg_in_hole import LATER_FIELDS, EnvConfig, PegInHoleEnv
from pih.errors import PihError
from pih.sim.robot import GRAVITY, CartesianServo
from pih.sim.scene import NAMES, SCENE_LATER_FIELDS, SceneConfig, build_mjcf, build_model, tilt_quat
from pih.sim.sensors import ForceTorqueSensor

DEFAULT_MJCF_SHA256 = "c2b258f344568d9690bd85f6a5528c0d58d333898f2e1172edf771473469c454"
"""SHA-256 of ``build_mjcf(SceneConfig())`` as main wrote it before tilt and compliance existed
(computed with the unmodified function). Regenerate only for a deliberate change of the default
scene: ``hashlib.sha256(build_mjcf(SceneConfig()).encode()).hexdigest()``."""
DEFAULT_SCENE_DICT_SHA256 = "aec712e1e55ad1834976188a5bd23a707f3e02018690164d709dd974cdc7e48a"
DEFAULT_ENV_DICT_SHA256 = "27fd098dc3fa6b8ec6788baa5c65831d44bfadf2a9cf0dd431f0b2d5687f2a13"
"""SHA-256 of ``json.dumps(SceneConfig().to_dict(), sort_keys=True)`` and of the same for
``EnvConfig()``, before the new fields (task caches and stored artefacts key on these dicts)."""

SPEED = 0.0007
"""Set-point descent per control step, m (14 mm/s, the clearance tests' slow speed)."""
RIGID_JAM_DEG = 3.44
LATERAL_JAM_DEG = 3.93
ANGULAR_JAM_DEG = 7.03
JAM_TOLERANCE_DEG = 0.04
"""How far a located jamming angle may drift (deg): a little over one bisection bracket (0.0156)."""


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _env(tilt: float = 0.0, **scene: float) -> PegInHoleEnv:
    return PegInHoleEnv(EnvConfig(scene=SceneConfig(peg_tilt_deg=tilt, **scene), observe_image=False))


def _push_down(env: PegInHoleEnv, offset: float = 0.0) -> tuple[str, float, float, float]:
    """Lower the peg straight down from ``offset`` m along +x off the hole's axis; returns the
    outcome, the deepest tip depth (m), the peak window-mean contact force (N) and the peak
    period-mean |tau_xy| (N*m) less the reading at rest (a tared sensor)."""
    env.reset(seed=0, options={"peg_offset": (offset, 0.0)})
    rest, peak_torque, info = env.ft_sensor.true_wrench(env.data), 0.0, {}
    for _ in range(int(0.045 / SPEED)):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, -SPEED], dtype=np.float32))
        w = env._wrench - rest  # the mean wrench of the control period just run
        peak_torque = max(peak_torque, math.hypot(w[3], w[4]))
        if terminated:
            break
    return info["outcome"], env.progress.max_depth, info["peak_force"], peak_torque


def _jamming_angle(steps: int = 9, hi: float = 8.0, **scene: float) -> float:
    """Bisect the tilt (deg) between one that reaches full depth (0) and one that does not (``hi``);
    ``steps`` halvings leave a bracket of ``hi / 2^steps``; returns its middle."""
    lo = 0.0
    for tilt, want in ((lo, "full"), (hi, "force_abort")):
        env = _env(tilt, **scene)
        assert _push_down(env)[0] == want, (tilt, scene)
        env.close()
    for _ in range(steps):
        mid = (lo + hi) / 2
        env = _env(mid, **scene)
        lo, hi = (mid, hi) if _push_down(env)[0] == "full" else (lo, mid)
        env.close()
    return (lo + hi) / 2


# ------------------------------------------------------------------ the default stays as it was
def test_default_scene_and_configs_are_unchanged() -> None:
    assert _sha(build_mjcf(SceneConfig())) == DEFAULT_MJCF_SHA256
    assert _sha(json.dumps(SceneConfig().to_dict(), sort_keys=True)) == DEFAULT_SCENE_DICT_SHA256
    assert _sha(json.dumps(EnvConfig().to_dict(), sort_keys=True)) == DEFAULT_ENV_DICT_SHA256
    model = build_model(SceneConfig())
    assert [model.joint(i).name for i in range(model.njnt)] == list(NAMES.joints)  # no grip joint
    assert int(model.body(NAMES.peg_body).parentid[0]) == model.body(NAMES.hand_body).id  # welded to the hand
    assert int(model.site(NAMES.ft_site).bodyid[0]) == model.body(NAMES.peg_body).id


def test_new_fields_are_written_only_when_set_and_old_files_read_as_default() -> None:
    cfg = EnvConfig(scene=SceneConfig(peg_tilt_deg=1.5, peg_tilt_azimuth_deg=30.0, grip_angular_stiffness=5.0),
                    observe_image=False)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["scene"]["peg_tilt_deg"] == 1.5 and d["scene"]["grip_angular_stiffness"] == 5.0
    assert "grip_lateral_stiffness" not in d["scene"] and "tilt_max_deg" not in d
    assert EnvConfig.from_dict(d) == cfg
    per_episode = EnvConfig(tilt_max_deg=2.0)
    assert EnvConfig.from_dict(json.loads(json.dumps(per_episode.to_dict()))) == per_episode
    old = EnvConfig().to_dict()
    assert not set(SCENE_LATER_FIELDS) & set(old["scene"]) and not set(LATER_FIELDS) & set(old)
    assert EnvConfig.from_dict(old) == EnvConfig()


# ------------------------------------------------------------------ tilt geometry
def test_tilt_pivots_about_the_tip_and_the_encoders_see_the_nominal_tip() -> None:
    cfg = SceneConfig(peg_tilt_deg=2.0, peg_tilt_azimuth_deg=30.0)
    model = build_model(cfg)
    data = mujoco.MjData(model)
    servo = CartesianServo(model, cfg)
    nominal = np.array([0.40, 0.0, 0.05])
    servo.reset(data, nominal)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.site_xpos[model.site(NAMES.tip_site).id], nominal, atol=1e-12)
    np.testing.assert_array_equal(servo.tip_position(data), nominal)
    axis = data.xmat[model.body(NAMES.peg_body).id].reshape(3, 3)[:, 2]
    t, a = math.radians(2.0), math.radians(30.0)
    np.testing.assert_allclose(axis, [math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)], atol=1e-12)
    # the F/T site sits on the gripper, welded to the hand, at the flange, axes parallel to the base
    site = model.site(NAMES.ft_site)
    assert int(site.bodyid[0]) == model.body(NAMES.gripper_body).id
    np.testing.assert_allclose(data.site_xpos[site.id], nominal + [0, 0, cfg.peg_length], atol=1e-12)
    np.testing.assert_allclose(data.site_xmat[site.id], np.eye(3).ravel(), atol=1e-12)


def test_per_episode_tilt_keeps_start_and_hole_and_draws_from_its_own_stream() -> None:
    straight, tilted = PegInHoleEnv(EnvConfig(observe_image=False)), PegInHoleEnv(EnvConfig(observe_image=False, tilt_max_deg=2.0))
    peg = tilted.model.body(NAMES.peg_body).id
    tilts = []
    for seed in range(200):
        a, info_a = straight.reset(seed=seed, options={"hole": "random"})
        b, info_b = tilted.reset(seed=seed, options={"hole": "random"})
        np.testing.assert_array_equal(a["ee"], b["ee"])  # the same start ...
        np.testing.assert_array_equal(info_a["hole_position"], info_b["hole_position"])  # ... and hole
        angle, azimuth = tilted.peg_tilt
        np.testing.assert_allclose(tilted.model.body_quat[peg], tilt_quat(angle, azimuth), atol=1e-15)
        tilts.append((angle, azimuth))
    assert straight.peg_tilt == (0.0, 0.0)
    tilted.reset(seed=7)
    assert tilted.peg_tilt == tilts[7]  # one seed, one tilt
    fixed = _env(1.5, peg_tilt_azimuth_deg=30.0)
    fixed.reset(seed=0)
    assert fixed.peg_tilt == (1.5, 30.0)  # without tilt_max_deg: the scene's fixed tilt
    fixed.close()
    angles, azimuths = np.array(tilts).T
    assert 0 <= angles.min() and angles.max() <= 2.0 and 0 <= azimuths.min() and azimuths.max() < 360
    assert abs(angles.mean() - 1.0) < 0.12 and abs(azimuths.mean() - 180) < 22  # uniform (3 std)
    straight.close(), tilted.close()


# ------------------------------------------------------------------ compliance
def test_compliant_grip_deflects_unseen_by_the_encoders_and_the_sensor_reads_the_spring() -> None:
    """In the hole, 8 mm deep, the set-point pushed 2 mm towards the +x wall: the peg stops at the
    wall, the hand goes on by the grip's deflection F / k, which the encoders report as tip."""
    k = 2000.0
    cfg = SceneConfig(grip_lateral_stiffness=k)
    model = build_model(cfg)
    model.body_pos[model.body(NAMES.platform_body).id] = [*cfg.train_hole_xy, 0.0]
    data = mujoco.MjData(model)
    servo, sensor = CartesianServo(model, cfg), ForceTorqueSensor(model)
    hole = np.array([*cfg.train_hole_xy, cfg.platform_height])
    servo.reset(data, hole - [0.0, 0.0, 0.008])
    mujoco.mj_step(model, data, nstep=200)
    np.testing.assert_allclose(sensor.true_wrench(data), [0, 0, cfg.peg_mass * GRAVITY, 0, 0, 0], atol=1e-6)
    servo.command(data, np.array([0.002, 0.0, 0.0]))
    mujoco.mj_step(model, data, nstep=1500)
    fx = sensor.true_wrench(data)[0]
    true_tip = data.site_xpos[model.site(NAMES.tip_site).id]
    deflection = servo.tip_position(data)[0] - true_tip[0]
    assert true_tip[0] - hole[0] == pytest.approx(cfg.clearance / 2, abs=5e-5)  # the peg at the wall
    assert deflection == pytest.approx(fx / k, rel=0.02) and deflection > 5e-4  # the hand went on
    # series springs: servo 5000 N/m and grip 2000 N/m over the 1.65 mm the set-point passed the wall
    assert fx == pytest.approx(0.00165 / (1 / cfg.servo_kp + 1 / k), rel=0.05)
    damping = model.dof_damping[model.joint(NAMES.grip_joints[0]).dofadr[0]]
    assert damping == pytest.approx(2 * math.sqrt(k * cfg.peg_mass))  # critical for the peg's mass


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"grip_lateral_stiffness": -100.0}, "grip_lateral_stiffness must be positive"),
    ({"grip_angular_stiffness": 0.0}, "grip_angular_stiffness must be positive"),
    ({"grip_angular_stiffness": 50.0}, "grip_angular_stiffness must be at most 10.49"),
    ({"grip_lateral_stiffness": float("nan")}, "grip_lateral_stiffness must be a finite number"),
    ({"peg_tilt_deg": 12.0}, "peg_tilt_deg must be in \\[0, 10\\] degrees"),
    ({"peg_tilt_deg": -1.0}, "peg_tilt_deg must be in"),
    ({"peg_tilt_deg": float("nan")}, "peg_tilt_deg must be a finite number"),
])
def test_invalid_tilt_and_grip_settings_raise_one_clear_line(kwargs: dict, message: str) -> None:
    with pytest.raises(PihError, match=f"invalid scene setting: {message}") as err:
        SceneConfig(**kwargs)
    assert "\n" not in str(err.value)


def test_invalid_per_episode_tilt_raises_pih_error() -> None:
    with pytest.raises(PihError, match="tilt_max_deg must be in"):
        EnvConfig(tilt_max_deg=11.0)
    with pytest.raises(PihError, match="tilt_max_deg must be a finite number"):
        EnvConfig(tilt_max_deg=float("nan"))
    with pytest.raises(PihError, match="set either scene.peg_tilt_deg"):
        EnvConfig(scene=SceneConfig(peg_tilt_deg=1.0), tilt_max_deg=2.0)


# ------------------------------------------------------------------ jamming
@pytest.fixture(scope="module")
def jamming() -> dict[str, float]:
    """Jamming angles (deg) by bisection: rigid grip, lateral 2000 N/m only, angular 5 N*m/rad only."""
    return {"rigid": _jamming_angle(), "lateral": _jamming_angle(grip_lateral_stiffness=2000.0),
            "angular": _jamming_angle(grip_angular_stiffness=5.0)}


def test_rigid_jamming_angle_is_the_measured_one_just_past_the_geometric_limit(jamming: dict) -> None:
    cfg, full = SceneConfig(), EnvConfig().outcomes.full_depth
    geometric = math.degrees(math.atan(cfg.clearance / full))  # two-point contact at full depth: 3.34 deg
    assert jamming["rigid"] == pytest.approx(RIGID_JAM_DEG, abs=JAM_TOLERANCE_DEG)
    assert geometric < jamming["rigid"] < geometric + 0.2  # contact penetration only
    whitney = math.degrees((cfg.clearance / (cfg.peg_diameter + cfg.clearance)) / cfg.friction)
    assert whitney > 3 * jamming["rigid"]  # friction wedging (12.5 deg) is not what stops it


def test_compliance_raises_the_jamming_angle(jamming: dict) -> None:
    assert jamming["lateral"] == pytest.approx(LATERAL_JAM_DEG, abs=JAM_TOLERANCE_DEG)  # softer contact only
    assert jamming["angular"] == pytest.approx(ANGULAR_JAM_DEG, abs=JAM_TOLERANCE_DEG)  # the peg turns in
    assert jamming["rigid"] < jamming["lateral"] < jamming["angular"]


def test_a_peg_tilted_past_the_jamming_angle_wedges_and_a_straight_one_enters() -> None:
    full = EnvConfig().outcomes.full_depth
    wedged = _env(RIGID_JAM_DEG + 0.1)
    outcome, depth, force, torque = _push_down(wedged)
    assert outcome == "force_abort" and 0.9 * full < depth < full  # two-point contact near full depth
    assert torque > 0.05  # the wedge's moment at the flange, N*m
    assert _push_down(_env(0.0))[0] == "full"
    assert _push_down(_env(RIGID_JAM_DEG + 0.1, grip_angular_stiffness=5.0))[0] == "full"  # a compliant grip enters



def _two_point_depth(cfg: SceneConfig, tilt_deg: float) -> float:
    """Tip depth (m) at which a rigid peg tilted ``tilt_deg`` spans the hole: bottom edge on one
    wall, side on the rim opposite, ``(l + r sin t) tan t + 2 r cos t = D`` solved for ``l``."""
    t, r = math.radians(tilt_deg), cfg.peg_radius
    return (2 * cfg.hole_radius - 2 * r * math.cos(t)) / math.tan(t) - r * math.sin(t)


@pytest.mark.parametrize("friction", [0.1, 1.0], ids=["mu-0.1", "mu-1"])
def test_a_wedged_rigid_peg_stops_at_its_two_point_depth_across_the_friction_range(friction: float) -> None:
    """Over the documented friction range (0.1 to 1) a rigid peg tilted past the jamming angle stops
    where geometry says it spans the hole (within the contacts' penetration), not deeper: the jam
    is the wedge's, whatever the friction (at 0 the contacts give way: see SceneConfig.friction)."""
    tilt = 4.5
    cfg = SceneConfig(peg_tilt_deg=tilt, friction=friction)
    env = _env(tilt, friction=friction)
    outcome, depth, force, _ = _push_down(env)
    env.close()
    spans = _two_point_depth(cfg, tilt)  # 8.9 mm
    overlap = (depth - spans) * math.tan(math.radians(tilt))  # how far the peg is squeezed into the walls
    assert outcome == "force_abort" and force > EnvConfig().outcomes.force_limit
    assert depth < EnvConfig().outcomes.full_depth
    assert overlap < 0.1e-3, (depth, spans)  # two contacts' penetration under the stop's 50 N

# ------------------------------------------------------------------ force and torque growth
TILTS = (0.0, 0.5, 1.0, 2.0, 3.0)
OFFSETS = (0.0, 0.0001, 0.0002, 0.0003)


@pytest.fixture(scope="module")
def growth() -> dict[str, np.ndarray]:
    """(tilt, offset) grids of (peak |F| N, peak |tau_xy| N*m), rigid and compliant grip."""
    grids = {}
    for name, scene in (("rigid", {}), ("compliant", {"grip_lateral_stiffness": 2000.0, "grip_angular_stiffness": 5.0})):
        grid = np.zeros((len(TILTS), len(OFFSETS), 2))
        for i, tilt in enumerate(TILTS):
            env = _env(tilt, **scene)
            for j, offset in enumerate(OFFSETS):
                outcome, _, force, torque = _push_down(env, offset)
                assert outcome == "full", (name, tilt, offset)  # all within reach of full depth
                grid[i, j] = force, torque
            env.close()
        grids[name] = grid
    return grids


def test_contact_appears_where_the_one_point_contact_depth_falls_above_full_depth(growth: dict) -> None:
    s, full = SceneConfig(), EnvConfig().outcomes.full_depth
    for i, tilt in enumerate(TILTS):
        for j, offset in enumerate(OFFSETS):
            onset = math.inf if tilt == 0 else (s.clearance / 2 - offset) / math.tan(math.radians(tilt))
            force, torque = growth["rigid"][i, j]
            if onset > 1.1 * full:
                assert force < 0.15 and torque < 1e-4, (tilt, offset)  # free fall into the hole
            elif onset < 0.9 * full:
                assert force > 0.5 and torque > 0.01, (tilt, offset)  # it slides along the wall


def test_force_and_torque_grow_with_tilt_and_offset_and_compliance_lowers_them(growth: dict) -> None:
    rigid, compliant = growth["rigid"], growth["compliant"]
    for q, tol in ((0, 0.1), (1, 0.005)):  # force N, torque N*m: monotone within a tolerance
        assert np.all(np.diff(rigid[:, :, q], axis=0) > -tol)  # with tilt
        assert np.all(np.diff(rigid[:, :, q], axis=1) > -tol)  # with offset
    assert rigid[4, 3, 0] > 3.0 and rigid[4, 3, 1] > 0.09  # 3 deg, 0.3 mm: 3.5 N, 0.108 N*m
    assert rigid[3, 0, 0] == pytest.approx(0.71, abs=0.15) and rigid[3, 3, 1] == pytest.approx(0.0906, rel=0.15)
    touching = rigid[:, :, 0] > 0.5
    assert touching.sum() >= 8
    assert np.all(compliant[:, :, 0][touching] < rigid[:, :, 0][touching] / 3)
    assert np.all(compliant[:, :, 1][touching] < rigid[:, :, 1][touching] / 3)


def test_angular_grip_stiffness_is_the_set_torque_per_radian() -> None:
    """In free air, a torque tau about x on the peg turns the grip hinge by tau / (k + m g L / 2)
    (the spring plus the hanging peg's gravity, by hand), and the sensor reads the spring's torque
    -k theta: the compliance is the configured N*m/rad."""
    k = 5.0
    cfg = SceneConfig(grip_angular_stiffness=k)
    model = build_model(cfg)
    data = mujoco.MjData(model)
    servo, sensor = CartesianServo(model, cfg), ForceTorqueSensor(model)
    servo.reset(data, np.array([0.40, 0.0, 0.08]))
    hinge = model.jnt_qposadr[model.joint(NAMES.grip_joints[2]).id]
    for tau in (0.02, 0.1):
        data.xfrc_applied[model.body(NAMES.peg_body).id] = [0.0, 0.0, 0.0, tau, 0.0, 0.0]
        mujoco.mj_step(model, data, nstep=2000)
        theta = data.qpos[hinge]
        assert theta == pytest.approx(tau / (k + cfg.peg_mass * GRAVITY * cfg.peg_length / 2), rel=1e-4)
        assert sensor.true_wrench(data)[3] == pytest.approx(-k * theta, rel=1e-4)
