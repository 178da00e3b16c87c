"""The 6-DoF arm (``SceneConfig(robot="arm6")``): inverse kinematics, reach, stiffness, the
protective stop, the gymnasium contract, the expert's floor, and the default scene untouched.

Measured with mujoco 4.0.1 (the bounds below leave margin): the tip settles on its set-point to
about 1e-8 m with the tool within 1e-6 deg of vertical; over the set-point box the Jacobian's
smallest singular value stays above 0.09, every joint at least 15 deg inside its range, the
wrist pitch (J5) at least 24 deg from its singularity; pressing 1 mm past contact on the flat top
gives 6.2 N at the workspace centre (2.7 N at the far corners, 12.8 N at the near ones: the
stiffness's anisotropy); the expert inserts 100 of 100 episodes with the hole random.
"""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads; registers the env)
import hashlib
import itertools
import json
import math
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from pih.envs import ENV_ID
from pih.envs.conditions import env_config_for, get_conditions
from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
from pih.errors import PihError
from pih.expert import ScriptedExpert
from pih.sim import arm6
from pih.sim.arm_servo import ArmServo
from pih.sim.robot import CartesianServo, make_robot
from pih.sim.scene import NAMES, SceneConfig, build_mjcf, build_model
from pih.sim.sensors import ForceTorqueSensor

ARM = SceneConfig(robot="arm6")
DEFAULT_MJCF_SHA256 = "c2b258f344568d9690bd85f6a5528c0d58d333898f2e1172edf771473469c454"
"""sha256 of ``build_mjcf(SceneConfig())`` before the arm existed (mujoco-independent text)."""
DEFAULT_SCENE_DICT_SHA256 = "aec712e1e55ad1834976188a5bd23a707f3e02018690164d709dd974cdc7e48a"
"""sha256 of ``json.dumps(SceneConfig().to_dict(), sort_keys=True)`` before the arm existed."""

TRACK_BOUND = 1e-6
"""Settled tip error, m (measured about 1e-8)."""
TILT_BOUND_DEG = 1e-3
"""Settled tool axis angle from vertical, degrees (measured about 1e-6)."""


def _arm(cfg: SceneConfig = ARM) -> tuple[mujoco.MjModel, mujoco.MjData, ArmServo]:
    model = build_model(cfg)
    robot = make_robot(model, cfg)
    assert isinstance(robot, ArmServo)
    return model, mujoco.MjData(model), robot


def _box_points(box: np.ndarray, n: int) -> list[np.ndarray]:
    return [np.array(p) for p in itertools.product(*[np.linspace(lo, hi, n) for lo, hi in box])]


def _tilt_deg(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Angle of the peg's axis from vertical, degrees."""
    z = data.site_xmat[model.site(NAMES.tip_site).id].reshape(3, 3)[:, 2]
    return math.degrees(math.acos(min(1.0, float(z[2]))))


# ------------------------------------------------------------------ default scene and settings
def test_default_scene_and_its_dict_are_unchanged() -> None:
    assert hashlib.sha256(build_mjcf(SceneConfig()).encode()).hexdigest() == DEFAULT_MJCF_SHA256
    d = SceneConfig().to_dict()
    assert "robot" not in d and "robot" not in EnvConfig().to_dict()["scene"]
    assert hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest() == DEFAULT_SCENE_DICT_SHA256
    assert SceneConfig(**d) == SceneConfig()  # an old file reads as the Cartesian robot
    arm_dict = json.loads(json.dumps(EnvConfig(scene=ARM).to_dict()))
    assert arm_dict["scene"]["robot"] == "arm6" and EnvConfig.from_dict(arm_dict).scene == ARM


@pytest.mark.parametrize("robot", ["ur5", "", 6])
def test_invalid_robot_raises_one_clear_line(robot: object) -> None:
    with pytest.raises(PihError, match="invalid scene setting: robot ") as err:
        SceneConfig(robot=robot)
    assert "\n" not in str(err.value)


def test_the_factory_picks_the_robot_and_both_honour_one_reach() -> None:
    cartesian = make_robot(build_model(SceneConfig()), SceneConfig())
    model, _, arm = _arm()
    assert isinstance(cartesian, CartesianServo)
    np.testing.assert_allclose(arm.reach(), cartesian.reach(), atol=1e-12)  # the slides' range, as MJCF text
    np.testing.assert_array_equal(arm.reach(), SceneConfig().reach())
    assert model.njnt == 6 and all(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in range(6))
    # the peg hangs in its own body welded to the hand, which is welded to the flange
    peg, hand = model.body(NAMES.peg_body), model.body(NAMES.hand_body)
    assert peg.parentid == hand.id and hand.parentid == model.body(arm6.LINKS[-1]).id
    assert model.body_jntnum[peg.id] == 0 and model.body_jntnum[hand.id] == 0
    assert all(model.body_gravcomp[model.body(b).id] == 1 for b in (*arm6.LINKS, NAMES.hand_body))


def test_the_arm_has_the_rv4fl_reach() -> None:
    straight = arm6.UPPER_ARM + math.hypot(*arm6.FOREARM)
    assert straight == pytest.approx(0.649, abs=5e-4)  # the RV-4FL's published 649 mm
    with pytest.raises(PihError, match="out of the arm's reach"):
        arm6.analytic_ik(ARM, arm6.base_position(ARM) + [0.0, 0.0, 0.35 + straight + 0.01 - arm6.tool_length(ARM)])


# ------------------------------------------------------------------ kinematics
def test_workspace_lies_inside_the_reach_away_from_singularities() -> None:
    """Over the whole set-point box: IK converges, the Jacobian is well conditioned, every joint
    stays inside its range and the wrist away from its singularity (J5 = 0), with margin."""
    _, _, robot = _arm()
    ranges = np.degrees(arm6.joint_ranges())
    error = np.zeros(6)
    for p in _box_points(ARM.setpoint_box(), 5):
        q = robot.solve(p, arm6.analytic_ik(ARM, p), 50)
        robot._pose_error(p, error)
        assert np.abs(error).max() < 1e-10, p
        sv = np.linalg.svd(robot.jacobian(), compute_uv=False)
        assert sv[-1] > 0.05, (p, sv)
        deg = np.degrees(q)
        assert np.all(deg > ranges[:, 0] + 10) and np.all(deg < ranges[:, 1] - 10), (p, deg)
        assert abs(deg[4]) > 20, (p, deg)


def test_the_closed_form_ik_alone_is_exact_over_the_setpoint_box() -> None:
    """:func:`arm6.analytic_ik` by itself (no DLS refinement after it) puts the compiled model's tip
    site on the target with the hand frame the base frame (tool straight down, no yaw): MuJoCo's
    forward kinematics checks the closed form."""
    model = build_model(ARM)
    data = mujoco.MjData(model)
    qadr = [model.jnt_qposadr[model.joint(j).id] for j in arm6.JOINTS]
    site = model.site(NAMES.tip_site).id
    for p in _box_points(ARM.setpoint_box(), 3):
        data.qpos[qadr] = arm6.analytic_ik(ARM, p)
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.site_xpos[site], p, atol=1e-12)
        np.testing.assert_allclose(data.site_xmat[site], np.eye(3).ravel(), atol=1e-12)


_R = ARM.reach()
_HEIGHTS = (ARM.platform_height - ARM.hole_depth, ARM.platform_height + 0.02, _R[2, 1])
TRACK_POINTS = [np.array([x, y, z]) for x, y in itertools.product(_R[0], _R[1]) for z in _HEIGHTS[1:]] + [
    np.array([*ARM.train_hole_xy, z]) for z in _HEIGHTS]
"""The reach box's four corners at the start height and the top, and its centre at the hole's
floor, the start height and the top."""


def test_ik_tracks_the_setpoint_in_free_air_across_the_workspace() -> None:
    model, data, robot = _arm()
    platform = model.body(NAMES.platform_body).id
    centre = ARM.reach().mean(axis=1)
    for p in TRACK_POINTS:
        mujoco.mj_resetData(model, data)
        model.body_pos[platform] = [p[0] + 0.3, p[1], -1.0]  # out of the way
        start = p + np.sign(centre - p) * [0.006, 0.004, 0.004]  # inside the box
        robot.reset(data, start)
        for _ in range(4):  # four 2 mm-or-less commands onto p, then settle
            robot.command(data, (p - start) / 4)
            mujoco.mj_step(model, data, nstep=50)
        np.testing.assert_allclose(robot.setpoint(data), p, atol=1e-12)
        mujoco.mj_step(model, data, nstep=600)
        assert not data.warning.number.any()
        assert np.abs(robot.tip_position(data) - p).max() < TRACK_BOUND, p
        assert _tilt_deg(model, data) < TILT_BOUND_DEG, p
        np.testing.assert_allclose(ForceTorqueSensor(model).true_wrench(data),
                                   [0, 0, ARM.peg_mass * 9.81, 0, 0, 0], atol=1e-6)  # the weight only


def test_each_command_adds_delta_to_the_setpoint_and_is_clipped_to_the_box() -> None:
    model, data, robot = _arm()
    start = np.array([*ARM.train_hole_xy, 0.05])
    robot.reset(data, start)
    out = robot.command(data, np.array([0.001, -0.002, 0.0005]))
    np.testing.assert_allclose(out, start + [0.001, -0.002, 0.0005], atol=1e-15)
    np.testing.assert_array_equal(robot.setpoint(data), out)
    for _ in range(60):  # 120 mm down: the set-point stops SETPOINT_DEPTH below the rim
        out = robot.command(data, np.array([0.0, 0.0, -0.002]))
    assert out[2] == pytest.approx(ARM.setpoint_box()[2, 0])


# ------------------------------------------------------------------ stiffness and the stop
def _press(depth: float, xy: tuple[float, float], cfg: SceneConfig = ARM) -> float:
    """Contact force (N) with the set-point ``depth`` m below the platform's flat top at ``xy``."""
    model, data, robot = _arm(cfg)
    hole = np.array([xy[0] - 0.025, xy[1], 0.0])  # the tip rests 25 mm from the hole, on the flat top
    model.body_pos[model.body(NAMES.platform_body).id] = hole
    surface = np.array([xy[0], xy[1], cfg.platform_height])
    robot.reset(data, surface + [0.0, 0.0, 0.001])
    robot.command(data, np.array([0.0, 0.0, -0.001 - depth]))
    mujoco.mj_step(model, data, nstep=1500)
    assert not data.warning.number.any()
    wrench = ForceTorqueSensor(model).true_wrench(data)
    return float(np.linalg.norm(wrench[:3] - [0.0, 0.0, cfg.peg_mass * 9.81]))


@pytest.mark.parametrize(("xy", "low", "high"), [
    ((0.40, 0.0), 5.0, 7.5),  # the workspace centre: 6.2 N, about the Cartesian servo's 5 N
    ((0.24, -0.16), 10.0, 15.0),  # near the base: stiffer (12.8 N)
    ((0.56, 0.16), 2.0, 3.5),  # stretched out: softer (2.7 N)
], ids=["centre", "near-corner", "far-corner"])
def test_pressing_1mm_past_contact_gives_a_force_comparable_to_the_cartesian_servo(
        xy: tuple[float, float], low: float, high: float) -> None:
    force = _press(0.001, xy)
    assert low < force < high, force
    assert _press(0.002, xy) == pytest.approx(2 * force, rel=0.1)  # a spring: linear in the depth


def _press_slowly(cfg: SceneConfig, depth: float) -> tuple[float, float, float]:
    """Lower the set-point quasi-statically (0.05 mm per 0.1 s) from 0.2 mm above the flat top at the
    workspace centre to ``depth`` m below it; returns the normal force (N), the lateral force (N)
    and how far the tip has moved radially away from the arm's base (m)."""
    model, data, robot = _arm(cfg)
    xy = np.array(cfg.train_hole_xy)
    model.body_pos[model.body(NAMES.platform_body).id] = [xy[0] - 0.025, xy[1], 0.0]  # flat top under the tip
    robot.reset(data, np.array([*xy, cfg.platform_height + 0.0002]))
    for _ in range(round((0.0002 + depth) / 0.00005)):
        robot.command(data, np.array([0.0, 0.0, -0.00005]))
        mujoco.mj_step(model, data, nstep=100)
    assert not data.warning.number.any()
    wrench = ForceTorqueSensor(model).true_wrench(data)
    outward = (xy - arm6.base_position(cfg)[:2]) / np.linalg.norm(xy - arm6.base_position(cfg)[:2])
    slid = float((robot.tip_position(data)[:2] - xy) @ outward)
    return cfg.peg_mass * 9.81 - float(wrench[2]), float(np.hypot(wrench[0], wrench[1])), slid


def test_a_press_slides_the_tip_outward_because_the_arm_pushes_it_harder_than_friction_holds() -> None:
    """The joint springs couple vertical and radial: held by friction 1, the pressed tip pushes
    outward with a lateral force above 0.3 of the normal force, so at the default friction (0.3)
    friction cannot hold it and it slides outward, at Coulomb's limit, by more than half the
    clearance under a 25 N press (a press carries a peg off a hole it was centred on)."""
    normal, lateral, slid = _press_slowly(ARM.replace(friction=1.0), 0.004)
    assert normal > 20.0 and lateral / normal > ARM.friction  # the arm's own push, friction holding
    assert abs(slid) < 0.25 * ARM.clearance  # held: only the contact's creep
    normal, lateral, slid = _press_slowly(ARM, 0.004)
    assert 0.85 * ARM.friction < lateral / normal <= ARM.friction + 0.005  # sliding at mu N
    assert slid > ARM.clearance / 2

def test_the_arm_s_stiffness_follows_servo_kp() -> None:
    """The joint stiffness is scaled by ``servo_kp / 5000``: half the servo_kp, half the force
    pressing 1 mm past contact at the workspace centre."""
    assert _press(0.001, (0.40, 0.0), ARM.replace(servo_kp=2500.0)) == pytest.approx(
        _press(0.001, (0.40, 0.0)) / 2, rel=0.1)


def test_a_setpoint_pushed_into_the_platform_trips_the_protective_stop() -> None:
    env = PegInHoleEnv(EnvConfig(scene=ARM, observe_image=False))
    try:
        for hole in ("fixed", (0.50, 0.10)):  # the centre and the softest corner of the hole's square
            env.reset(seed=0, options={"hole": hole, "peg_offset": (0.025, 0.0)})  # over the flat top
            for _ in range(80):
                _, _, terminated, _, info = env.step(np.array([0.0, 0.0, -0.002], dtype=np.float32))
                if terminated:
                    break
            assert info["outcome"] == "force_abort" and info["protective_stop"], hole
            assert 50.0 < info["peak_force"] < 80.0, info["peak_force"]
            assert env.tip()[2] > ARM.platform_height - 1e-4  # held on the top, not through it
    finally:
        env.close()


# ------------------------------------------------------------------ the environment
def test_check_env_is_clean_and_the_spaces_are_the_cartesian_ones() -> None:
    made = gym.make(ENV_ID, config=EnvConfig(scene=ARM))
    arm, cartesian = made.unwrapped, PegInHoleEnv(EnvConfig())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(arm)
        assert arm.observation_space == cartesian.observation_space
        assert arm.action_space == cartesian.action_space
        obs, _ = arm.reset(seed=3, options={"hole": "random"})
        assert arm.observation_space.contains(obs)
        same, _ = cartesian.reset(seed=3, options={"hole": "random"})
        np.testing.assert_array_equal(obs["ee"], same["ee"])
        np.testing.assert_array_equal(obs["image"], same["image"])  # the arm stays out of the wrist view
        with pytest.raises(PihError, match="out of the robot's reach"):
            arm.reset(seed=0, options={"hole": (0.5, 0.1), "peg_offset": (0.08, 0.0)})
    finally:
        made.close()
        cartesian.close()


EXPERT_EPISODES = 100


def test_the_expert_inserts_on_the_arm_with_the_hole_random() -> None:
    """>= 99 % full over 100 episodes (measured 100/100, about 4 s)."""
    env = PegInHoleEnv(env_config_for("arm6", EnvConfig(observe_image=False)))
    expert = ScriptedExpert()
    full = 0
    try:
        for seed in range(EXPERT_EPISODES):
            obs, info = env.reset(seed=seed, options={"hole": "random"})
            expert.reset(obs, info["hole_position"])
            for _ in range(150):
                obs, _, terminated, _, info = env.step(expert.act(obs)[0])
                if terminated:
                    break
            full += info["outcome"] == "full"
    finally:
        env.close()
    assert full >= 0.99 * EXPERT_EPISODES, full


def test_the_arm6_condition_set_only_changes_the_robot() -> None:
    conditions = get_conditions("arm6")
    assert conditions.to_dict()["robot"] == get_conditions("real").to_dict()["robot"] == "arm6"
    assert "robot" not in get_conditions("tilt").to_dict()  # the Cartesian default is not written
    cfg = env_config_for("arm6")
    assert cfg.scene == ARM and cfg.ft_realism is None and not cfg.domain_randomization
    assert env_config_for("ideal", cfg) == EnvConfig()


def test_a_tilt_drawn_on_the_arm_leans_the_peg_and_keeps_the_hand_level() -> None:
    """Under ``real`` (the arm with a tilt drawn per episode) the peg's axis leans by the drawn
    angle towards the drawn azimuth while the hand and its F/T site stay parallel to the base frame:
    at reset and, within 1e-4 rad, once the arm has moved 3 mm and come to rest (the IK holds the hand
    straight down, not the tilted peg: holding the peg turned the hand by the tilt instead)."""
    env = PegInHoleEnv(EnvConfig(observe_image=False, scene=ARM, tilt_max_deg=2.0))
    peg, hand = env.model.body(NAMES.peg_body).id, env.model.body(NAMES.hand_body).id
    site = env.model.site(NAMES.ft_site).id
    try:
        for seed in range(3):
            env.reset(seed=seed, options={"hole": "random"})
            angle, azimuth = (math.radians(v) for v in env.peg_tilt)
            assert math.degrees(angle) > 0.25  # far beyond the tolerance
            want = [math.sin(angle) * math.cos(azimuth), math.sin(angle) * math.sin(azimuth), math.cos(angle)]
            for atol, moves in ((1e-8, 0), (1e-4, 3)):
                for t in range(moves + 10 * bool(moves)):
                    env.step(np.array([0.001, -0.001, -0.001]) if t < moves else np.zeros(3))
                np.testing.assert_allclose(env.data.xmat[peg].reshape(3, 3)[:, 2], want, atol=atol)
                np.testing.assert_allclose(env.data.xmat[hand], np.eye(3).ravel(), atol=atol)
                np.testing.assert_allclose(env.data.site_xmat[site], np.eye(3).ravel(), atol=atol)
    finally:
        env.close()
