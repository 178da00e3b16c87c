"""Domain randomisation (issue 12, section 3): it changes the images and not the physics, the
look changes between episodes and replays with the seed, and the distractors stay out of reach."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads)
import dataclasses
import math

import mujoco
import numpy as np
import pytest

from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
from pih.sim.ft_realism import FTRealism
from pih.sim.randomize import DISTRACTORS, PARKED_Z, RANGES, SceneRandomizer, build_randomizable_model
from pih.sim.scene import NAMES, SceneConfig, build_model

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


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))))))


def test_every_drawn_quantity_stays_in_its_documented_range() -> None:
    """Over 200 draws, against the nominal values of a fresh model: table colour and checker size,
    the platform's jitter, the key light's tilt and the light gains, the camera mount's shift and
    turn, the distractors (one or two, at most ``distractor_reach`` beyond the platform's edge),
    the exposure times white balance (per channel) and the pixel noise each stay inside
    :data:`RANGES`, and the wide ones reach most of it."""
    scene, r = SceneConfig(), RANGES
    nominal, model = build_randomizable_model(scene), build_randomizable_model(scene)
    randomizer = SceneRandomizer(model)
    table, platform = model.material("table").id, model.material("platform").id
    light, cam = model.light("key").id, model.camera(NAMES.camera).id
    geoms, hole = [model.geom(n).id for n in DISTRACTORS], np.array(scene.train_hole_xy)
    seen: dict[str, list] = {k: [] for k in ("tilt", "gain", "shift", "turn", "shown", "reach", "balance")}
    for seed in range(200):
        randomizer.draw(model, hole, scene.platform_half_size, np.random.default_rng(seed))
        assert np.all((r.table_rgb[0] <= model.mat_rgba[table, :3]) & (model.mat_rgba[table, :3] <= r.table_rgb[1]))
        assert r.texrepeat[0] <= model.mat_texrepeat[table][0] <= r.texrepeat[1]
        jitter = model.mat_rgba[platform, :3] - nominal.mat_rgba[platform, :3]
        assert np.abs(jitter).max() <= r.platform_rgb_jitter + 1e-6  # float32 colours
        seen["tilt"].append(_angle_deg(model.light_dir[light], nominal.light_dir[light]))
        gain = model.light_diffuse[light] / nominal.light_diffuse[light]
        ambient = np.array(model.vis.headlight.ambient) / np.array(nominal.vis.headlight.ambient)
        seen["gain"] += [*gain, *ambient]
        seen["shift"].append(np.abs(model.cam_pos[cam] - nominal.cam_pos[cam]).max())
        turn = np.zeros(4)
        mujoco.mju_mulQuat(turn, nominal.cam_quat[cam] * [1, -1, -1, -1], model.cam_quat[cam])
        seen["turn"].append(math.degrees(2 * math.acos(min(1.0, abs(turn[0])))))
        shown = [g for g in geoms if model.geom_pos[g][2] != PARKED_Z]
        seen["shown"].append(len(shown))
        seen["reach"] += [np.abs(model.geom_pos[g][:2] - hole).max() - scene.platform_half_size for g in shown]
        wb = (1 - r.white_balance, 1 + r.white_balance)
        gains = randomizer.gains
        assert np.all(r.exposure[0] * wb[0] - 1e-9 <= gains) and np.all(gains <= r.exposure[1] * wb[1] + 1e-9)
        seen["balance"].append(gains.max() / gains.min())
        assert r.pixel_noise[0] <= randomizer.noise_std <= r.pixel_noise[1]
    for name, bound in (("tilt", r.light_tilt_deg), ("shift", r.mount_shift), ("turn", r.mount_turn_deg),
                        ("reach", r.distractor_reach)):
        assert 0.8 * bound < max(seen[name]) <= bound + 1e-6, (name, max(seen[name]))
    assert r.light_gain[0] - 1e-6 <= min(seen["gain"]) and max(seen["gain"]) <= r.light_gain[1] + 1e-6
    assert set(seen["shown"]) == {1, 2}
    assert 1.05 < max(seen["balance"]) <= wb[1] / wb[0] + 1e-9  # the channels are balanced apart


def test_the_ranges_are_the_documented_ones() -> None:
    """The README's domain randomisation, written out: platform blue shifted by up to 0.08 per
    channel, key light tilted by up to 25 deg, light x0.6 to x1.3, camera mount up to 2 mm per axis
    and 1.5 deg, exposure x0.8 to x1.25, white balance 1 +- 0.08, pixel noise std 1 to 4 levels
    (the range test above holds the draws to RANGES, not RANGES to these)."""
    r = RANGES
    assert (r.platform_rgb_jitter, r.light_tilt_deg, r.light_gain) == (0.08, 25.0, (0.6, 1.3))
    assert (r.mount_shift, r.mount_turn_deg) == (0.002, 1.5)
    assert (r.exposure, r.white_balance, r.pixel_noise) == ((0.8, 1.25), 0.08, (1.0, 4.0))


def test_camera_effects_saturate_instead_of_wrapping() -> None:
    """Gains and noise are clipped to 0..255 before the uint8 cast: a black frame stays dark under
    negative noise and a white one reads min(255, 255 x gain), never wrapped round."""
    scene = SceneConfig()
    model = build_randomizable_model(scene)
    randomizer = SceneRandomizer(model)
    for seed in range(5):
        randomizer.draw(model, np.array(scene.train_hole_xy), scene.platform_half_size, np.random.default_rng(seed))
        bound = 6 * randomizer.noise_std + 1
        assert randomizer.camera(np.zeros((60, 60, 3), np.uint8)).max() <= bound
        white = randomizer.camera(np.full((60, 60, 3), 255, np.uint8)).astype(float)
        for c in range(3):
            assert np.abs(white[..., c] - min(255.0, 255 * randomizer.gains[c])).max() <= bound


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


def test_pixel_noise_has_the_episode_s_drawn_std(envs: dict[str, PegInHoleEnv]) -> None:
    """Two exposures of one state differ by the pixel noise alone: over the unsaturated pixels
    var(a - b) / 2 is the episode's ``noise_std`` squared plus the rounding's 1/12 (about 8000
    pixels a frame: the std within 2 %; 5 % allowed), so the noise is what the episode drew."""
    env = envs["on"]
    for seed in range(4):
        env.reset(seed=seed)
        clean = env._wrist.render(env.data).astype(np.float32) * env._randomizer.gains.astype(np.float32)
        a, b = (env._observation()["image"].astype(float) for _ in range(2))
        unsaturated = (clean > 20) & (clean < 235)
        measured = math.sqrt((a - b)[unsaturated].var() / 2 - 1 / 12)
        assert measured == pytest.approx(env._randomizer.noise_std, rel=0.05)
