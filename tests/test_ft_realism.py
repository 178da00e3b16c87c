"""The F/T sensor's realistic signal chain (issue 12, section 3): its statistics match its
settings, its filter has the stated time constant, it leaves the physics and the episode's start
alone, and with it off every reading is exactly what it was before the chain existed."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads)
import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest

from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
from pih.errors import PihError
from pih.sim.ft_realism import DATASHEET, FTRealism, FTSignalChain
from pih.sim.sensors import FTNoise

ZERO = (0.0,) * 6
DT, SUB = 0.05, 0.001
"""Control period and physics substep, s (the env's defaults)."""


def _chain(**settings: object) -> FTSignalChain:
    base = {"noise_std": ZERO, "bias_std": ZERO, "drift": ZERO}
    return FTSignalChain(FTRealism(**{**base, **settings}), SUB)


def _episodes(chain: FTSignalChain, n: int, steps: int, seed: int = 0) -> np.ndarray:
    """(n, steps + 1, 6) readings of a zero true wrench over ``n`` episodes of ``steps`` periods."""
    rngs = np.random.default_rng(seed).spawn(n)
    zero = np.zeros((int(round(DT / SUB)), 6))
    out = np.empty((n, steps + 1, 6))
    for e, rng in enumerate(rngs):
        out[e, 0] = chain.reset(np.zeros(6), rng)
        for k in range(steps):
            out[e, k + 1] = chain.step(zero, DT)
    return out


def test_defaults_are_the_named_datasheets_noise() -> None:
    r = FTRealism()
    assert DATASHEET == "Robotiq FT 300-S"
    assert r.noise_std == (0.1, 0.1, 0.1, 0.005, 0.005, 0.003)
    assert r.time_constant == pytest.approx(1 / (2 * math.pi * 10.0))
    # the README's assumptions beyond the datasheet: bias std twice the noise, drift 0.02 N and 0.001 N*m per sqrt(s)
    assert r.bias_std == pytest.approx([2 * s for s in r.noise_std], abs=1e-12)
    assert r.drift == (0.02, 0.02, 0.02, 0.001, 0.001, 0.001)


def test_white_noise_has_the_set_std_per_axis_and_no_mean() -> None:
    std = np.array([0.1, 0.2, 0.3, 0.005, 0.01, 0.003])
    readings = _episodes(_chain(noise_std=tuple(std)), n=4, steps=1500).reshape(-1, 6)
    np.testing.assert_allclose(readings.std(axis=0), std, rtol=0.05)
    assert np.all(np.abs(readings.mean(axis=0)) < 4 * std / math.sqrt(len(readings)))
    lag1 = [np.corrcoef(readings[:-1, i], readings[1:, i])[0, 1] for i in range(6)]
    assert np.all(np.abs(lag1) < 0.05)  # white: no correlation between samples


def test_bias_is_drawn_once_per_episode_with_the_set_spread() -> None:
    bias_std = np.array([0.2, 0.2, 0.4, 0.01, 0.01, 0.006])
    readings = _episodes(_chain(bias_std=tuple(bias_std)), n=3000, steps=3)
    assert np.all(readings == readings[:, :1])  # constant within an episode
    np.testing.assert_allclose(readings[:, 0].std(axis=0), bias_std, rtol=0.06)


def test_drift_variance_grows_linearly_with_time() -> None:
    drift = np.array([0.02, 0.02, 0.05, 0.001, 0.001, 0.002])
    readings = _episodes(_chain(drift=tuple(drift)), n=2000, steps=100)
    assert np.all(readings[:, 0] == 0)
    for k in (10, 100):
        np.testing.assert_allclose(readings[:, k].var(axis=0), drift**2 * k * DT, rtol=0.12)


def test_filter_step_response_has_its_time_constant() -> None:
    chain = _chain(cutoff_hz=5.0)
    tau = 1 / (2 * math.pi * 5.0)
    chain.reset(np.zeros(6), np.random.default_rng(0))
    step = np.ones((int(round(DT / SUB)), 6)) * [1, 2, 3, 0.1, 0.2, 0.3]
    for k in range(1, 6):
        reading = chain.step(step, DT)
        np.testing.assert_allclose(reading, step[0] * (1 - math.exp(-k * DT / tau)), rtol=1e-12)
    # an input that changes inside a period: exact for the held substep values
    chain.reset(np.zeros(6), np.random.default_rng(0))
    half = np.zeros((50, 6))
    half[25:] = 1.0
    np.testing.assert_allclose(chain.step(half, DT), 1 - math.exp(-25 * SUB / tau), rtol=1e-12)


def test_reset_settles_the_filter_at_the_wrench_at_rest() -> None:
    """A sensor that has been on for a while: with no bias, drift or noise the reading at reset is
    the wrench at rest, and a held rest wrench stays there (catches a filter started at zero)."""
    chain = _chain()
    rest = np.array([0.3, -0.2, 0.49, 0.01, -0.02, 0.003])
    np.testing.assert_array_equal(chain.reset(rest, np.random.default_rng(0)), rest)
    np.testing.assert_allclose(chain.step(np.tile(rest, (int(round(DT / SUB)), 1)), DT), rest, rtol=1e-12)


def test_the_env_drifts_at_the_set_rate_for_its_own_control_period() -> None:
    """In the environment, at a 0.1 s control period, the drift's increments per observation have
    std ``drift sqrt(0.1 s)``: the env hands the chain the period it ran (catches the substep or a
    fixed 0.05 s passed instead). In free air, without bias or noise, the reading at reset is the
    peg's weight and each change is the drift's increment."""
    drift, period = 0.2, 0.1
    cfg = EnvConfig(observe_image=False, control_period=period,
                    ft_realism=FTRealism(noise_std=ZERO, bias_std=ZERO, drift=(drift,) * 6))
    env = PegInHoleEnv(cfg)
    try:
        obs, _ = env.reset(seed=0)
        np.testing.assert_allclose(obs["ft"], [0, 0, cfg.scene.peg_mass * 9.81, 0, 0, 0], atol=1e-6)
        readings = [obs["ft"]] + [env.step(np.zeros(3))[0]["ft"] for _ in range(150)]
    finally:
        env.close()
    increments = np.diff(np.array(readings, dtype=float), axis=0)  # 900 samples: std within 2.4 %
    assert increments.std() == pytest.approx(drift * math.sqrt(period), rel=0.15)


def test_bad_settings_are_one_line_errors() -> None:
    with pytest.raises(PihError, match="noise_std must be six finite numbers"):
        FTRealism(noise_std=(0.1, 0.1, 0.1))
    with pytest.raises(PihError, match="cutoff_hz must be a positive number"):
        FTRealism(cutoff_hz=0.0)


def test_env_config_with_realism_round_trips_through_json() -> None:
    cfg = EnvConfig(ft_realism=FTRealism(cutoff_hz=20.0, drift=(0.01,) * 6))
    again = EnvConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    assert "ft_realism" not in EnvConfig().to_dict()  # a default config's JSON is as before


def _rollout(cfg: EnvConfig, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ee, ft, hole) of a reset and 40 random downward actions."""
    env = PegInHoleEnv(cfg)
    try:
        obs, info = env.reset(seed=seed, options={"hole": "random"})
        rng = np.random.default_rng(seed)
        ee, ft = [obs["ee"]], [obs["ft"]]
        for _ in range(40):
            obs, *_ = env.step((rng.uniform(-1, 1, 3) * 0.001 + [0, 0, -0.001]).astype(np.float32))
            ee.append(obs["ee"])
            ft.append(obs["ft"])
        return np.array(ee), np.array(ft), info["hole_position"]
    finally:
        env.close()


def test_realism_changes_the_reading_but_not_the_start_the_hole_or_the_physics() -> None:
    ideal = EnvConfig(observe_image=False)
    ee, ft, hole = _rollout(ideal, 3)
    ee_r, ft_r, hole_r = _rollout(dataclasses.replace(ideal, ft_realism=FTRealism()), 3)
    np.testing.assert_array_equal(ee, ee_r)
    np.testing.assert_array_equal(hole, hole_r)
    assert not np.array_equal(ft, ft_r)
    in_air = slice(0, 3)  # before contact the reading is the weight plus bias, drift and noise
    assert np.all(np.abs(ft_r[in_air] - ft[in_air])[:, :3] < 1.5)


GOLDEN = {"ideal": "409090452f15a99226f41cfefdb37440", "ft_noise": "654342a5cd9f531b00cbdca9c11f11fa"}
"""SHA-256 (first 32 hex digits) of the ft and ee observations of two 40-step episodes (seeds 0
and 7, random hole), computed with the code before the sensor chain existed (commit 598e5a2) on
mujoco 4.0.1; regenerate with the loop of :func:`test_defaults_read_exactly_as_before` run at that
commit."""


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_defaults_read_exactly_as_before(name: str) -> None:
    noise = FTNoise(force_std=0.3, torque_std=0.01, force_bias=(0.1, 0.0, -0.2)) if name == "ft_noise" else FTNoise()
    env = PegInHoleEnv(EnvConfig(observe_image=False, ft_noise=noise))
    h = hashlib.sha256()
    try:
        for seed in (0, 7):
            obs, info = env.reset(seed=seed, options={"hole": "random"})
            rng = np.random.default_rng(seed)
            for _ in range(40):
                h.update(obs["ft"].tobytes())
                h.update(obs["ee"].tobytes())
                obs, *_ = env.step((rng.uniform(-1, 1, 3) * 0.001 + [0, 0, -0.001]).astype(np.float32))
            h.update(info["hole_position"].tobytes())
    finally:
        env.close()
    assert h.hexdigest()[:32] == GOLDEN[name]
