"""The README's physical constants, one test each, through the public API.

Each value is read from the defaults a user gets (``gymnasium.make("pih/PegInHole-v0")``,
``EnvConfig()``, ``OutcomeThresholds()``) and, where it is cheap, shown in behaviour: a silent
change of a default, or of the code that applies it, fails here with the README's number in the
message. The numbers are written out, not imported, on purpose.
"""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads; registers the env)

import gymnasium as gym
import numpy as np
import pytest

from pih.envs import ENV_ID
from pih.envs.outcomes import EpisodeProgress, OutcomeThresholds, classify
from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
from pih.sim.scene import SceneConfig
from pih.sim.sensors import FTNoise

KP = 5000.0
"""The servo's stiffness, N/m: pressing d metres past contact gives KP * d newtons."""


@pytest.fixture(scope="module")
def env() -> PegInHoleEnv:
    e = PegInHoleEnv(EnvConfig(observe_image=False))
    yield e
    e.close()


def _down(env: PegInHoleEnv, dz: float) -> tuple[bool, dict]:
    _, _, terminated, _, info = env.step(np.array([0.0, 0.0, -dz], dtype=np.float32))
    return terminated, info


def test_protective_stop_is_50_n_over_a_10_ms_window(env: PegInHoleEnv) -> None:
    """Pressed onto the flat top 9.8 mm past contact (49 N) the episode goes on; 10.2 mm (51 N)
    trips the stop, and the physics stops at the end of the first 10 ms window after the push."""
    assert OutcomeThresholds().force_limit == 50.0 and EnvConfig().monitor_substeps == 10
    assert SceneConfig().timestep == 0.001 and SceneConfig().servo_kp == KP
    env.reset(seed=0, options={"peg_offset": (0.015, 0.01)})
    for _ in range(10):  # 20 mm down: the set-point at the surface
        assert not _down(env, 0.002)[0]
    for _ in range(49):  # then 0.2 mm (1 N) a step, to 9.8 mm past contact
        terminated, info = _down(env, 0.0002)
        assert not terminated, info
    for _ in range(5):  # held at 49 N
        terminated, info = _down(env, 0.0)
        assert not terminated and info["outcome"] == "touch", info
    assert info["peak_force"] == pytest.approx(49.0, abs=0.3)
    before = env.data.time
    terminated, info = _down(env, 0.0004)  # 51 N
    assert terminated and info["outcome"] == "force_abort" and info["protective_stop"]
    assert info["peak_force"] == pytest.approx(51.0, abs=0.3)
    assert env.data.time - before == pytest.approx(0.010, abs=1e-9), "stopped after one 10 ms window"


def test_full_and_partial_grades_are_12_mm_and_1_mm(env: PegInHoleEnv) -> None:
    """Lowered centred into the hole 0.25 mm a step: the outcome turns ``partial`` on the first
    step deeper than 1 mm and ``full`` (terminating) on the first at 12 mm; the constructed
    progress around each grade classifies the same."""
    thresholds = OutcomeThresholds()
    assert (thresholds.full_depth, thresholds.entry_depth) == (0.012, 0.001)
    grade = lambda depth: classify(EpisodeProgress(touched=True, max_depth=depth), thresholds).value  # noqa: E731
    assert [grade(d) for d in (0.0009999, 0.0010001, 0.0119999, 0.012)] == ["touch", "partial", "partial", "full"]
    env.reset(seed=0, options={"peg_offset": (0.0, 0.0)})
    for _ in range(9):  # 18 mm down: 2 mm above the rim
        _down(env, 0.002)
    seen = []
    for _ in range(60):
        terminated, info = _down(env, 0.00025)
        seen.append((info["depth"], info["outcome"]))
        if terminated:
            break
    assert terminated and info["outcome"] == "full"
    for depth, outcome in seen:
        want = "full" if depth >= 0.012 else "partial" if depth > 0.001 else "no_contact"
        assert outcome == want, (depth, outcome)
    assert 0.012 <= seen[-1][0] < 0.0123 and seen[-2][0] < 0.012  # it stopped as it reached 12 mm
    assert sum(o == "partial" for _, o in seen) >= 40


def test_ft_saturates_at_200_n_and_10_n_m() -> None:
    """A bias far beyond the range reads exactly the range; the observation space is the range."""
    bias = FTNoise(force_bias=(500.0, -500.0, 0.0), torque_bias=(20.0, 0.0, -20.0))
    env = PegInHoleEnv(EnvConfig(ft_noise=bias, observe_image=False))
    try:
        obs, _ = env.reset(seed=0)
        np.testing.assert_allclose(obs["ft"], [200.0, -200.0, 0.05 * 9.81, 10.0, 0.0, -10.0], atol=1e-4)
        space = env.observation_space["ft"]
        np.testing.assert_array_equal(space.high, np.float32([200.0] * 3 + [10.0] * 3))
        np.testing.assert_array_equal(space.low, -space.high)
    finally:
        env.close()


def test_control_period_is_50_ms_at_20_hz(env: PegInHoleEnv) -> None:
    """One step integrates 0.05 s: 50 physics steps of 1 ms."""
    assert EnvConfig().control_period == 0.05 and EnvConfig().substeps == 50
    assert env.metadata["render_fps"] == 20
    env.reset(seed=0)
    for k in range(1, 4):
        env.step(np.zeros(3, dtype=np.float32))
        assert env.data.time == pytest.approx(0.05 * k, abs=1e-12)


def test_actions_are_clipped_to_2_mm_per_axis(env: PegInHoleEnv) -> None:
    """An action of 5 mm moves the set-point 2 mm; 1.5 mm moves it 1.5 mm; per axis."""
    assert EnvConfig().max_step == 0.002
    env.reset(seed=0)
    before = env.trace_state()["setpoint"]
    env.step(np.array([0.005, -0.005, 0.0015], dtype=np.float32))
    np.testing.assert_allclose(env.trace_state()["setpoint"] - before, [0.002, -0.002, 0.0015], atol=1e-9)
    space = env.action_space
    np.testing.assert_array_equal(space.high, np.float32([0.002] * 3))
    np.testing.assert_array_equal(space.low, np.float32([-0.002] * 3))


def test_registered_env_truncates_at_150_steps() -> None:
    env = gym.make(ENV_ID, observe_image=False)
    try:
        env.reset(seed=0)
        for step in range(1, 151):
            _, _, terminated, truncated, _ = env.step(np.zeros(3, dtype=np.float32))
            assert not terminated and truncated == (step == 150), step
    finally:
        env.close()


def test_testbed_geometry_and_start_are_the_documented_ones(env: PegInHoleEnv) -> None:
    """The testbed table: 10 mm peg, 0.7 mm clearance, 15 mm deep, 50 g (+0.49 N in fz at rest),
    60x60 camera, hole at (0.40, 0.00) m, tip in a 40 mm square 20 mm above the rim, 200 mm workspace."""
    s = SceneConfig()
    assert (s.peg_diameter, s.clearance, s.hole_depth, s.peg_mass, s.image_size) == (0.010, 0.0007, 0.015, 0.05, 60)
    assert s.train_hole_xy == (0.40, 0.0)
    c = EnvConfig()
    assert (c.start_height, c.start_half_size, c.hole_workspace_half) == (0.020, 0.020, 0.100)
    obs, info = env.reset(seed=0)
    assert obs["ft"][2] == pytest.approx(0.4905, abs=1e-4)
    np.testing.assert_allclose(info["hole_position"], [0.40, 0.0, s.platform_height])
    assert env.tip()[2] - info["hole_position"][2] == pytest.approx(0.020, abs=1e-3)


def test_the_wrist_camera_has_a_62_degree_field_of_view_behind_and_above_the_peg(env: PegInHoleEnv) -> None:
    """The testbed table's camera: 62 deg vertical field of view, on the end effector behind (-x)
    and above the peg tip, in the compiled model the renderer uses."""
    import mujoco

    from pih.sim.scene import NAMES

    env.reset(seed=0)
    cam = env.model.camera(NAMES.camera).id
    assert env.model.cam_fovy[cam] == pytest.approx(62.0)
    mujoco.mj_forward(env.model, env.data)
    offset = env.data.cam_xpos[cam] - env.tip()
    assert offset[0] < 0 and offset[2] > 0
