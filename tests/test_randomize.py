"""Domain randomisation (issue 12, section 3): it changes the images and not the physics, the
look changes between episodes and replays with the seed, and the distractors stay out of reach."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads)
import dataclasses

import mujoco
import numpy as np
import pytest

from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
from pih.sim.ft_realism import FTRealism
from pih.sim.randomize import DISTRACTORS, PARKED_Z, build_randomizable_model
from pih.sim.scene import SceneConfig, build_model

STEPS = 45
"""Long enough for the peg to land on the platform and press (contact forces in the F/T)."""


def _rollout(env: PegInHoleEnv, seed: int) -> dict[str, np.ndarray]:
    """Observations, tips and contact counts of a reset and ``STEPS`` seeded random downward actions."""
    obs, info = env.reset(seed=seed, options={"hole": "random"})
    rng = np.random.default_rng(seed)
    out: dict[str, list] = {"image": [obs["image"]], "ft": [obs["ft"]], "ee": [obs["ee"]], "tip": [env.tip()],
                            "ncon": [env.data.ncon], "hole": [info["hole_position"]]}
    for _ in range(STEPS):
        obs, _, terminated, _, info = env.step((rng.uniform(-1, 1, 3) * 0.0008 + [0, 0, -0.001]).astype(np.float32))
        for k in ("image", "ft", "ee"):
            out[k].append(obs[k])
        out["tip"].append(env.tip())
        out["ncon"].append(env.data.ncon)
        if terminated:
            break
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def envs() -> dict[str, PegInHoleEnv]:
    made = {"off": PegInHoleEnv(EnvConfig()), "on": PegInHoleEnv(EnvConfig(domain_randomization=True))}
    yield made
    for e in made.values():
        e.close()


@pytest.mark.parametrize("seed", [3, 8])
def test_randomisation_changes_images_and_not_physics(envs: dict[str, PegInHoleEnv], seed: int) -> None:
    off, on = _rollout(envs["off"], seed), _rollout(envs["on"], seed)
    assert off["ncon"].max() > 0  # the comparison covers contact
    for key in ("tip", "ee", "ft", "hole", "ncon"):
        np.testing.assert_array_equal(off[key], on[key])
    differs = np.abs(off["image"].astype(int) - on["image"].astype(int)).mean(axis=(1, 2, 3))
    assert np.all(differs > 2.0)  # every frame, not just some


def test_look_changes_between_episodes_and_replays_with_the_seed(envs: dict[str, PegInHoleEnv]) -> None:
    env = envs["on"]
    first = [env.reset(seed=s, options={"peg_offset": (0.0, 0.0)})[0]["image"] for s in (1, 2, 3)]
    for a in range(3):
        for b in range(a + 1, 3):
            assert np.abs(first[a].astype(int) - first[b].astype(int)).mean() > 2.0
    again = env.reset(seed=2, options={"peg_offset": (0.0, 0.0)})[0]["image"]
    np.testing.assert_array_equal(again, first[1])
    plain = [envs["off"].reset(seed=s, options={"peg_offset": (0.0, 0.0)})[0]["image"] for s in (1, 2)]
    np.testing.assert_array_equal(plain[0], plain[1])  # without it the same start looks the same


def test_pixel_noise_is_drawn_per_frame(envs: dict[str, PegInHoleEnv]) -> None:
    env = envs["on"]
    env.reset(seed=5)
    a, b = env._observation()["image"], env._observation()["image"]  # same state, two exposures
    diff = a.astype(int) - b.astype(int)
    assert np.any(diff != 0) and np.abs(diff).mean() < 6


def test_randomisation_and_sensor_realism_use_separate_streams() -> None:
    realism = EnvConfig(observe_image=False, ft_realism=FTRealism())
    one, both = PegInHoleEnv(realism), PegInHoleEnv(dataclasses.replace(realism, domain_randomization=True))
    try:
        for seed in (0, 4):
            np.testing.assert_array_equal(one.reset(seed=seed)[0]["ft"], both.reset(seed=seed)[0]["ft"])
            action = np.array([0.0, 0.0, -0.002], dtype=np.float32)
            for _ in range(12):
                np.testing.assert_array_equal(one.step(action)[0]["ft"], both.step(action)[0]["ft"])
    finally:
        one.close()
        both.close()


def test_distractors_are_visual_only_and_off_the_platform() -> None:
    scene = SceneConfig()
    model = build_randomizable_model(scene)
    plain = build_model(scene)
    assert model.nbody == plain.nbody and model.ngeom == plain.ngeom + len(DISTRACTORS)
    assert np.array_equal(model.body_mass, plain.body_mass)
    env = PegInHoleEnv(EnvConfig(domain_randomization=True, observe_image=False))
    try:
        ids = [env.model.geom(n).id for n in DISTRACTORS]
        assert all(env.model.geom_contype[i] == 0 and env.model.geom_conaffinity[i] == 0 for i in ids)
        shown = 0
        for seed in range(40):
            env.reset(seed=seed, options={"hole": "random"})
            hole = env.hole_position[:2]
            for i in ids:
                pos, size = env.model.geom_pos[i], env.model.geom_size[i]
                if pos[2] == PARKED_Z:
                    continue
                shown += 1
                edge_gap = np.abs(pos[:2] - hole).max() - scene.platform_half_size - np.sqrt(2) * size[0]
                assert edge_gap > 0.003  # clear of the platform, whatever the angle
                top = pos[2] + (size[2] if i == ids[0] else size[1])
                assert top < scene.platform_height  # below the rim the peg works at
        assert 40 <= shown <= 80  # one or two per episode
    finally:
        env.close()


def test_check_env_passes_under_the_real_conditions() -> None:
    import warnings

    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from pih.envs import ENV_ID

    env = gym.make(ENV_ID, config=EnvConfig(domain_randomization=True, ft_realism=FTRealism()))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env.unwrapped)  # includes: the same reset seed gives the same observation
    finally:
        env.close()
