"""``pih/PegInHole-v0``: the gymnasium contract, determinism, resets, info, episode ends, bad input."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads; registers the env)
import copy
import json
import math
import pickle
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from pih.envs import ENV_ID, MAX_EPISODE_STEPS
from pih.envs.outcomes import OUTCOMES, OutcomeThresholds
from pih.envs.peg_in_hole import PHASES, EnvConfig, PegInHoleEnv
from pih.errors import PihError
from pih.sim.scene import SceneConfig
from pih.sim.sensors import FTNoise

DOWN = np.array([0.0, 0.0, -0.002], dtype=np.float32)


@pytest.fixture(scope="module")
def env() -> PegInHoleEnv:
    """A bare environment without images (fast); tests reset it as they need."""
    e = PegInHoleEnv(EnvConfig(observe_image=False))
    yield e
    e.close()


def _rollout(env: gym.Env, seed: int, steps: int, options: dict | None = None) -> list:
    """(obs, reward, terminated, truncated, info) of a reset and ``steps`` random actions, the actions
    drawn from the action space seeded with ``seed``; biased downwards so the peg meets the platform."""
    obs, info = env.reset(seed=seed, options=options)
    env.action_space.seed(seed)
    record = [(obs, 0.0, False, False, info)]
    for _ in range(steps):
        action = env.action_space.sample() * 0.5 + np.array([0.0, 0.0, -0.001], dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        record.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return record


def _assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for (oa, ra, ta, ua, ia), (ob, rb, tb, ub, ib) in zip(a, b):
        assert oa.keys() == ob.keys()
        for k in oa:
            assert oa[k].dtype == ob[k].dtype
            np.testing.assert_array_equal(oa[k], ob[k])
        assert (ra, ta, ua) == (rb, tb, ub)
        assert ia.keys() == ib.keys()
        for k in ia:
            np.testing.assert_array_equal(ia[k], ib[k])


# ------------------------------------------------------------------ the gymnasium contract
@pytest.mark.parametrize(
    "kwargs", [{}, {"render_mode": "rgb_array"}, {"config": EnvConfig(ft_noise=FTNoise(force_std=0.2, torque_std=0.01))}],
    ids=["default", "rgb_array", "ft-noise"],
)
def test_check_env_passes_with_warnings_as_errors(kwargs: dict) -> None:
    env = gym.make(ENV_ID, **kwargs)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env.unwrapped)
    finally:
        env.close()


def test_make_wraps_in_the_registered_time_limit() -> None:
    env = gym.make(ENV_ID, observe_image=False)
    try:
        assert env.spec.max_episode_steps == MAX_EPISODE_STEPS == 150
        assert isinstance(env.unwrapped, PegInHoleEnv)
        assert env.unwrapped.config.control_period == 0.05 and env.metadata["render_fps"] == 20
    finally:
        env.close()


def test_spaces_are_the_documented_ones() -> None:
    env = gym.make(ENV_ID)
    try:
        space = env.observation_space
        assert set(space.spaces) == {"image", "ft", "ee"}
        assert space["image"].shape == (60, 60, 3) and space["image"].dtype == np.uint8
        assert space["ft"].shape == (6,) and space["ft"].dtype == np.float32
        assert np.all(np.isfinite(space["ft"].low)) and np.all(np.isfinite(space["ft"].high))
        assert space["ee"].shape == (3,) and space["ee"].dtype == np.float32
        act = env.action_space
        assert act.shape == (3,) and act.dtype == np.float32
        np.testing.assert_array_equal(act.high, np.float32(0.002))
        np.testing.assert_array_equal(act.low, np.float32(-0.002))
    finally:
        env.close()


def test_same_seed_replays_bit_for_bit_and_another_seed_differs() -> None:
    cfg = EnvConfig(ft_noise=FTNoise(force_std=0.3, torque_std=0.01, force_bias=(0.1, 0.0, -0.2)))
    env, other = gym.make(ENV_ID, config=cfg), gym.make(ENV_ID, config=cfg)
    try:
        options = {"hole": "random"}
        first = _rollout(env, 11, 30, options)
        _rollout(env, 5, 10, options)  # whatever ran in between
        _assert_same(first, _rollout(env, 11, 30, options))
        _assert_same(first, _rollout(other, 11, 30, options))  # a fresh instance too
        assert any(r[4]["outcome"] != "no_contact" for r in first)  # the replay covered contact
        different = _rollout(env, 12, 30, options)
        assert not np.array_equal(first[0][0]["ee"], different[0][0]["ee"])
        assert not np.array_equal(first[0][4]["hole_position"], different[0][4]["hole_position"])
        assert not np.array_equal(first[0][0]["image"], different[0][0]["image"])
    finally:
        env.close()
        other.close()


def test_observations_stay_in_their_spaces_over_random_rollouts() -> None:
    env = gym.make(ENV_ID, config=EnvConfig(ft_noise=FTNoise(force_std=0.5)))
    try:
        for seed in range(3):
            obs, _ = env.reset(seed=seed, options={"hole": "random"})
            assert env.observation_space.contains(obs)
            env.action_space.seed(seed)
            for _ in range(40):
                obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                assert env.observation_space.contains(obs), {k: v for k, v in obs.items() if k != "image"}
                assert reward in (0.0, 1.0)
                if terminated or truncated:
                    break
    finally:
        env.close()


@pytest.mark.parametrize("rendered", [False, True], ids=["no-image", "rendered"])
def test_a_copied_or_unpickled_env_continues_the_episode_bit_for_bit(rendered: bool) -> None:
    """``copy.deepcopy`` and ``pickle`` of an env mid-episode (with or without its renderers made)
    give envs that go on as the original does: the same observations, F/T readings and protective stop."""
    cfg = EnvConfig(ft_noise=FTNoise(force_std=0.1), observe_image=rendered)
    env = PegInHoleEnv(cfg, render_mode="rgb_array" if rendered else None)
    env.reset(seed=0, options={"peg_offset": (0.015, 0.01)})  # lands on the surface beside the hole
    for _ in range(3):
        env.step(DOWN)
    env.render()  # both renderers made before the copies (rendered)
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    envs = [env, *copies]
    try:
        for _ in range(40):
            steps = [e.step(DOWN) for e in envs]
            _assert_same([steps[0]], [steps[1]])
            _assert_same([steps[0]], [steps[2]])
            if steps[0][2]:
                break
        assert all(s[4]["outcome"] == "force_abort" for s in steps)  # the copies' stop tripped too
        for c in copies:  # the outside view too (None without a render mode)
            np.testing.assert_array_equal(c.render(), env.render())
    finally:
        for e in envs:
            e.close()


def test_a_vector_env_runs_the_single_env_episodes_of_consecutive_seeds() -> None:
    """``gym.make_vec``: sub-env i of ``reset(seed=s)`` starts the episode a single env starts with seed s + i."""
    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync", observe_image=False)
    single = gym.make(ENV_ID, observe_image=False)
    try:
        obs, info = vec.reset(seed=5, options={"hole": "random"})
        for i in range(2):
            o, inf = single.reset(seed=5 + i, options={"hole": "random"})
            for k in o:
                np.testing.assert_array_equal(obs[k][i], o[k])
            np.testing.assert_array_equal(info["hole_position"][i], inf["hole_position"])
        assert not np.array_equal(obs["ee"][0], obs["ee"][1])
    finally:
        vec.close()
        single.close()


# ------------------------------------------------------------------ reset
def test_fixed_hole_is_the_training_location(env: PegInHoleEnv) -> None:
    for seed in range(3):
        _, info = env.reset(seed=seed)
        s = env.config.scene
        np.testing.assert_array_equal(info["hole_position"], [*s.train_hole_xy, s.platform_height])
        _, info2 = env.reset(seed=seed, options={"hole": "fixed"})
        np.testing.assert_array_equal(info["hole_position"], info2["hole_position"])


def test_random_holes_cover_the_200mm_square(env: PegInHoleEnv) -> None:
    train = np.array(env.config.scene.train_hole_xy)
    holes = np.array([env.reset(seed=s, options={"hole": "random"})[1]["hole_position"] for s in range(300)])
    rel = holes[:, :2] - train
    assert np.abs(rel).max() <= 0.100
    assert np.all(rel.min(axis=0) < -0.09) and np.all(rel.max(axis=0) > 0.09)  # uniform over all of it
    assert np.all(holes[:, 2] == env.config.scene.platform_height)
    assert len(np.unique(holes[:, 0])) == 300


def test_the_platform_moves_with_the_hole(env: PegInHoleEnv) -> None:
    """The physical hole is where info says: the peg goes in at the reported position."""
    _, info = env.reset(seed=3, options={"hole": (0.45, -0.07), "peg_offset": (0.0, 0.0)})
    np.testing.assert_array_equal(info["hole_position"], [0.45, -0.07, env.config.scene.platform_height])
    for _ in range(25):
        _, _, terminated, _, info = env.step(DOWN)
        if terminated:
            break
    assert info["outcome"] == "full"


def test_peg_starts_in_the_40mm_square_20mm_above_the_rim(env: PegInHoleEnv) -> None:
    offsets = []
    for seed in range(200):
        obs, info = env.reset(seed=seed, options={"hole": "random"})
        rel = obs["ee"].astype(float) - info["hole_position"]
        assert rel[2] == pytest.approx(0.020, abs=1e-6)
        offsets.append(rel[:2])
    offsets = np.array(offsets)
    assert np.abs(offsets).max() <= 0.020 + 1e-6
    assert np.all(offsets.min(axis=0) < -0.017) and np.all(offsets.max(axis=0) > 0.017)


def test_explicit_peg_offset_and_hole(env: PegInHoleEnv) -> None:
    obs, info = env.reset(seed=0, options={"hole": [0.35, 0.05], "peg_offset": (0.012, -0.004)})
    np.testing.assert_allclose(obs["ee"], [0.362, 0.046, 0.050], atol=1e-6)
    np.testing.assert_array_equal(info["hole_position"], [0.35, 0.05, 0.03])


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"hole": "anywhere"}, "unknown hole option"),
        ({"hole": (0.9, 0.0)}, "outside the workspace"),
        ({"hole": (float("nan"), 0.0)}, "two finite numbers"),
        ({"hole": (0.4,)}, "two finite numbers"),
        ({"peg_offset": (0.0, 0.0, 0.0)}, "two finite numbers"),
        ({"peg_offset": (float("inf"), 0.0)}, "two finite numbers"),
        ({"peg_offset": (0.5, 0.0)}, "out of the robot's reach"),
        ({"peg_offset": (0.0, -0.5)}, "out of the robot's reach"),
        ({"pegoffset": (0.0, 0.0)}, "unknown reset options"),
    ],
)
def test_bad_reset_options_raise_pih_error(env: PegInHoleEnv, options: dict, message: str) -> None:
    with pytest.raises(PihError, match=message):
        env.reset(seed=0, options=options)


# ------------------------------------------------------------------ info
def test_info_carries_the_documented_keys_and_meanings(env: PegInHoleEnv) -> None:
    _, info = env.reset(seed=0, options={"peg_offset": (0.0, 0.0)})
    assert set(info) == {"outcome", "paper_outcome", "protective_stop", "depth", "peak_force", "hole_position", "phase"}
    assert (info["outcome"], info["depth"], info["peak_force"], info["phase"]) == ("no_contact", 0.0, 0.0, "approach")
    assert (info["paper_outcome"], info["protective_stop"]) == ("no_contact", False)
    hole = info["hole_position"]
    assert hole.shape == (3,)
    platform = env.data.xpos[env.model.body("platform").id]
    np.testing.assert_allclose(hole, platform + [0, 0, env.config.scene.platform_height])
    rim, seen = hole[2], []
    for _ in range(30):
        obs, _, terminated, _, info = env.step(DOWN)
        assert info["outcome"] in OUTCOMES and info["phase"] in PHASES
        tip = obs["ee"].astype(float)
        if math.hypot(*(tip[:2] - hole[:2])) < env.config.scene.hole_radius:
            assert info["depth"] == pytest.approx(max(0.0, rim - tip[2]), abs=1e-6)  # m below the rim
        seen.append((info["phase"], info["outcome"]))
        if terminated:
            break
    assert seen[0] == ("approach", "no_contact") and seen[-1] == ("insert", "full")
    assert (info["paper_outcome"], info["protective_stop"]) == ("full", False)
    phases = [PHASES.index(p) for p, _ in seen]
    assert phases == sorted(phases)


def test_depth_is_zero_off_the_hole_and_peak_force_is_the_largest_so_far(env: PegInHoleEnv) -> None:
    env.reset(seed=0, options={"peg_offset": (0.02, 0.0)})
    peaks = []
    for _ in range(14):
        _, _, terminated, _, info = env.step(DOWN)
        assert info["depth"] == 0.0
        peaks.append(info["peak_force"])
        if terminated:
            break
    assert info["outcome"] == "touch"  # 14 steps: the set-point 8 mm below the surface, under the stop
    assert peaks == sorted(peaks) and peaks[-1] == pytest.approx(5000.0 * 0.008, abs=0.5)  # kp * depth


def test_a_peg_resting_on_the_rim_is_aligning_not_inserting(env: PegInHoleEnv) -> None:
    """0.45 mm off the axis (over half the clearance) the peg lands on the rim: its tip is within
    the hole's radius of the axis and, by the contact's penetration, a few um below the rim, yet it
    has not entered: phase ``align`` and outcome ``touch`` (``insert`` starts past ``entry_depth``;
    catches a phase read from any depth > 0)."""
    env.reset(seed=0, options={"peg_offset": (0.00045, 0.0)})
    for _ in range(12):  # 2 mm under the rim after 11 steps: pressed, under the stop
        _, _, terminated, _, info = env.step(DOWN)
    assert not terminated and (info["outcome"], info["phase"]) == ("touch", "align")
    assert 0.0 < env.progress.max_depth < env.config.outcomes.entry_depth  # the case the phase must read


def test_trace_state_measures_from_the_hole_axis_and_less_the_weight(env: PegInHoleEnv) -> None:
    """``lateral_error`` is the tip's horizontal distance from the hole's axis (a hole away from
    y = 0, so each coordinate is compared with its own); ``contact_force`` is the period-mean wrench
    less the peg's weight: 0 in free air, kp x 1 mm pressed 1 mm past contact on the flat top."""
    dx, dy = 0.012, -0.005
    env.reset(seed=0, options={"hole": (0.45, -0.07), "peg_offset": (dx, dy)})
    env.step(np.zeros(3))
    state = env.trace_state()
    assert state["lateral_error"] == pytest.approx(math.hypot(dx, dy), abs=1e-6) == env.lateral_error()
    assert state["contact_force"] < 0.01 and not state["contact"]
    for _ in range(10):
        env.step(DOWN)  # set-point at the rim
    env.step(np.array([0.0, 0.0, -0.001]))
    for _ in range(5):
        env.step(np.zeros(3))
    state = env.trace_state()
    assert state["contact"] and state["contact_force"] == pytest.approx(env.config.scene.servo_kp * 0.001, abs=0.4)


@pytest.mark.parametrize("friction", [0.3, 1.0])
def test_sliding_reads_the_press_force_and_coulomb_friction(friction: float) -> None:
    """Pressed 1 mm past contact (5 N) and dragged at 30 mm/s, the ``ft`` observation reads the
    normal force and mu * N steadily: it is the period mean, so the stiff contact's chatter
    (instantaneous samples from 0 to over 15 N) is not aliased into it, nor does it trip the stop."""
    env = PegInHoleEnv(EnvConfig(scene=SceneConfig(friction=friction), observe_image=False))
    try:
        env.reset(seed=0, options={"peg_offset": (0.02, -0.02)})
        for _ in range(10):
            env.step(DOWN)  # set-point at the rim
        env.step(np.array([0.0, 0.0, -0.001]))
        for _ in range(5):
            env.step(np.zeros(3))
        weight, press = env.config.scene.peg_mass * 9.81, env.config.scene.servo_kp * 0.001
        for _ in range(20):
            obs, _, terminated, _, info = env.step(np.array([0.0, 0.0015, 0.0]))
            fx, fy, fz = obs["ft"][:3].astype(float)
            assert weight - fz == pytest.approx(press, abs=0.4)  # pressing lowers fz by N
            assert fy == pytest.approx(friction * press, rel=0.1)  # the flange drags the peg along +y
            assert abs(fx) < 0.05
            assert not terminated and info["outcome"] == "touch"
    finally:
        env.close()


# ------------------------------------------------------------------ episode ends
def test_full_insertion_terminates_with_reward_one(env: PegInHoleEnv) -> None:
    env.reset(seed=0, options={"peg_offset": (0.0001, -0.0001)})
    rewards, steps = [], 0
    while True:
        _, reward, terminated, truncated, info = env.step(DOWN)
        rewards.append(reward)
        steps += 1
        assert not truncated
        if terminated:
            break
    assert info["outcome"] == "full" and info["depth"] >= env.config.outcomes.full_depth
    assert rewards[-1] == 1.0 and sum(rewards) == 1.0
    assert steps < 20
    _, reward, terminated, _, info = env.step(DOWN)  # stepped on past the end: no second reward
    assert (reward, terminated, info["outcome"]) == (0.0, True, "full")


def test_pressing_on_the_surface_terminates_with_force_abort(env: PegInHoleEnv) -> None:
    env.reset(seed=0, options={"peg_offset": (0.015, 0.01)})
    for _ in range(40):
        _, reward, terminated, _, info = env.step(DOWN)
        if terminated:
            break
    limit = env.config.outcomes.force_limit
    assert terminated and info["outcome"] == "force_abort" and reward == 0.0
    assert limit < info["peak_force"] < limit + 30.0
    assert env.progress.aborted


def test_truncation_at_the_registered_step_limit() -> None:
    env = gym.make(ENV_ID, observe_image=False)
    try:
        env.reset(seed=0)
        for step in range(1, MAX_EPISODE_STEPS + 1):
            _, _, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
            assert not terminated
            assert truncated == (step == MAX_EPISODE_STEPS)
        assert info["outcome"] == "no_contact"
    finally:
        env.close()


def test_actions_are_clipped_to_the_maximum_step(env: PegInHoleEnv) -> None:
    env.reset(seed=0)
    before = env.robot.setpoint(env.data)
    env.step(np.array([0.01, -0.01, 0.0005]))
    np.testing.assert_allclose(env.robot.setpoint(env.data) - before, [0.002, -0.002, 0.0005], atol=1e-12)


def test_step_before_reset_raises() -> None:
    env = PegInHoleEnv(EnvConfig(observe_image=False))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(3))


def test_rgb_array_render_is_the_outside_view() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array", observe_image=False)
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (240, 240, 3) and frame.dtype == np.uint8 and frame.std() > 5
    finally:
        env.close()
    plain = gym.make(ENV_ID, observe_image=False)
    plain.reset(seed=0)
    assert plain.render() is None
    plain.close()


# ------------------------------------------------------------------ bad input
def _state(env: PegInHoleEnv) -> tuple:
    d = env.data
    return (d.time, d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), d.act.copy(), env.progress,
            env.np_random.bit_generator.state)


@pytest.mark.parametrize(
    "action",
    [
        [float("nan"), 0.0, 0.0],
        [0.0, 0.0, float("inf")],
        [0.0, -float("inf"), 0.0],
        [0.001, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        [[0.0, 0.0, 0.0]],
        0.001,
        "down",
        [None, 0.0, 0.0],
    ],
    ids=["nan", "inf", "-inf", "short", "long", "2d", "scalar", "string", "none"],
)
def test_bad_actions_raise_and_integrate_nothing(action: object) -> None:
    env = PegInHoleEnv(EnvConfig(ft_noise=FTNoise(force_std=0.1), observe_image=False))
    env.reset(seed=0)
    env.step(DOWN)
    before = _state(env)
    with pytest.raises(ValueError, match="action"):
        env.step(action)
    after = _state(env)
    assert before[0] == after[0] and before[5] == after[5] and before[6] == after[6]
    for x, y in zip(before[1:5], after[1:5]):
        np.testing.assert_array_equal(x, y)
    env.step(DOWN)  # still usable
    assert env.data.time > before[0]


def test_mujoco_warning_stops_the_episode_with_a_simulation_error(
    env: PegInHoleEnv, tmp_path: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pih.envs.peg_in_hole import SimulationError

    monkeypatch.chdir(tmp_path)  # MuJoCo logs warnings to MUJOCO_LOG.TXT in the working directory
    env.reset(seed=0)
    env.data.qvel[0] = float("nan")  # what an instability looks like to MuJoCo
    with pytest.raises(SimulationError, match="BADQ"):
        env.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(3))
    env.reset(seed=0)
    env.step(np.zeros(3))
    assert not env.data.warning.number.any()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: EnvConfig(scene=SceneConfig(clearance=-0.0007)), "clearance must be positive"),
        (lambda: EnvConfig(control_period=0.0), "control_period must be a positive multiple"),
        (lambda: EnvConfig(control_period=-0.05), "control_period must be a positive multiple"),
        (lambda: EnvConfig(control_period=0.0505), "control_period must be a positive multiple"),
        (lambda: EnvConfig(control_period=float("nan")), "control_period must be a finite number"),
        (lambda: EnvConfig(max_step=0.0), "max_step must be positive"),
        (lambda: EnvConfig(max_step=float("nan")), "max_step must be a finite number"),
        (lambda: EnvConfig(monitor_substeps=0), "monitor_substeps must be an integer >= 1"),
        (lambda: EnvConfig(start_height=-0.01), "start_height must be positive"),
        (lambda: EnvConfig(hole_workspace_half=0.5), "exceeds the robot's reach"),
        (lambda: EnvConfig(start_half_size=0.045, hole_workspace_half=0.05), "start square must lie on the platform"),
        (lambda: EnvConfig(outcomes=OutcomeThresholds(full_depth=0.02)), "full_depth must be below"),
        (lambda: EnvConfig(scene=SceneConfig(chamfer=0.002)), "chamfer must not exceed outcomes.entry_depth"),
        (lambda: EnvConfig(scene={"clearance": 0.001}), "scene must be a SceneConfig"),
        (lambda: PegInHoleEnv(max_steps=3), "unknown env settings"),
        (lambda: PegInHoleEnv(render_mode="human"), "unknown render_mode"),
        (lambda: EnvConfig.from_dict({"scene": {"clearence": 0.001}}), "unknown scene keys"),
        (lambda: EnvConfig.from_dict({"max_stp": 0.001}), "unknown env keys"),
        (lambda: EnvConfig.from_dict({"scene": {"clearance": -1.0}}), "clearance must be positive"),
    ],
)
def test_invalid_settings_raise_a_clear_pih_error(make: object, message: str) -> None:
    with pytest.raises(PihError, match=message) as caught:
        make()
    assert "\n" not in str(caught.value)


def test_env_config_round_trips_through_json() -> None:
    cfg = EnvConfig(
        scene=SceneConfig(clearance=0.001, chamfer=0.0005, camera_pos=(-0.04, 0.0, 0.06)),
        ft_noise=FTNoise(force_std=0.1, force_bias=(0.0, 0.1, 0.2)),
        outcomes=OutcomeThresholds(force_limit=40.0),
        max_step=0.0015,
    )
    assert EnvConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_env_does_not_leak_mujoco_state_between_episodes(env: PegInHoleEnv) -> None:
    """A reset restores everything the physics depends on, whatever the previous episode did."""
    env.reset(seed=4, options={"peg_offset": (0.015, 0.0)})
    for _ in range(20):
        env.step(DOWN)  # pressed hard, possibly aborted
    obs, _ = env.reset(seed=4, options={"peg_offset": (0.0, 0.0)})
    assert env.data.time == 0.0 and not env.data.qvel.any()
    assert obs["ft"][2] == pytest.approx(env.config.scene.peg_mass * 9.81, abs=1e-6)
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, "platform") == env._platform


# ------------------------------------------------------------------ same start under every protocol
@pytest.mark.parametrize("seed", [0, 123, 2**31 + 7])
def test_one_seed_gives_the_same_relative_start_under_every_hole_option(env: PegInHoleEnv, seed: int) -> None:
    starts, holes = [], []
    for hole in ("fixed", "random", (0.45, -0.07), "random"):
        obs, info = env.reset(seed=seed, options={"hole": hole})
        starts.append(env.tip() - info["hole_position"])
        holes.append(info["hole_position"])
    for start in starts[1:]:
        np.testing.assert_allclose(start, starts[0], atol=1e-12)  # offset and height above the rim
    assert np.abs(starts[0][:2]).max() <= env.config.start_half_size
    assert starts[0][2] == pytest.approx(env.config.start_height, abs=1e-3)
    np.testing.assert_array_equal(holes[1], holes[3])  # the random hole is a function of the seed
    assert not np.allclose(holes[1], holes[0])


def test_a_given_peg_offset_leaves_the_random_hole_unchanged(env: PegInHoleEnv) -> None:
    _, drawn = env.reset(seed=5, options={"hole": "random"})
    _, given = env.reset(seed=5, options={"hole": "random", "peg_offset": (0.01, 0.0)})
    np.testing.assert_array_equal(drawn["hole_position"], given["hole_position"])
