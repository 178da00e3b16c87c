"""The force-aware expert: its reflexes on constructed states, its equality with the scripted
expert where no reflex fires, and insertion from states off its own path."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest

from pih.data.episodes import episode_seed, make_env, make_expert, run_expert_episode
from pih.data.noise import EpisodeNoise, NoiseInjection
from pih.envs.peg_in_hole import EnvConfig
from pih.expert import ExpertConfig
from pih.force_expert import ExpertInput, ForceAwareConfig, ForceAwareExpert, label, phase_of

CFG = ForceAwareConfig()
MAX_STEP = 0.002
HOLE = np.array([0.4, 0.0, 0.05])
TARE = np.array([0.0, 0.0, 0.196])  # the peg's weight as the sensor reads it at rest


def state(ee_mm: tuple[float, float, float], setpoint_mm: tuple[float, float, float] | None = None,
          force: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ExpertInput:
    """A constructed state: tip and set-point in mm from the rim centre; ``force`` the external
    force the flange reads on top of the weight (N): a press of P N reads fz = weight - P."""
    ee = HOLE + np.asarray(ee_mm) / 1000
    sp = ee if setpoint_mm is None else HOLE + np.asarray(setpoint_mm) / 1000
    ft = np.zeros(6)
    ft[:3] = TARE + np.asarray(force)
    return ExpertInput(ee=ee, setpoint=sp, ft=ft, tare=TARE, hole=HOLE)


def test_phases_come_from_the_state() -> None:
    assert phase_of(state((3, 0, 20)), CFG) == "approach"
    assert phase_of(state((3, 0, 0.05), force=(0, 0, -3)), CFG) == "align"
    assert phase_of(state((0.05, 0, 0.05), force=(0, 0, -3)), CFG) == "insert"
    assert phase_of(state((0.1, 0, -4)), CFG) == "insert"


@pytest.mark.parametrize("where", [(3.0, 0.0, 0.05), (0.1, 0.0, -4.0)], ids=["surface", "in-hole"])
def test_it_lifts_on_a_constructed_high_force(where: tuple[float, float, float]) -> None:
    calm, _ = label(state(where, force=(0, 0, -3)), CFG, MAX_STEP)
    pressed, _ = label(state(where, force=(0, 0, -20)), CFG, MAX_STEP)
    assert pressed[2] >= CFG.backoff_step - 1e-9 > calm[2]


def test_it_yields_to_the_wall_against_the_lateral_force() -> None:
    # in the hole, 0.3 mm off axis towards +x, the flange pushing the peg +x into the wall with 6 N
    free, _ = label(state((0.3, 0, -4), (0.3, 0, -4.5)), CFG, MAX_STEP)
    pressed, _ = label(state((0.3, 0, -4), (0.3, 0, -4.5), force=(6, 0, 0)), CFG, MAX_STEP)
    assert free[0] == pytest.approx(-CFG.align_tolerance, abs=1e-7)  # the centring correction alone
    assert pressed[0] == pytest.approx(-CFG.align_tolerance - 6 * CFG.yield_gain, abs=1e-7)
    assert pressed[1] == pytest.approx(0.0, abs=1e-9)


def test_it_yields_only_over_2_newtons_by_one_over_the_servo_stiffness() -> None:
    """The README's reflex: in the hole on the axis, a lateral force over 2 N (its magnitude, not
    each axis) moves the set-point against it by 1 / k_servo = 0.2 mm per N; 1.9 N leaves it where
    it is. Catches another threshold, a per-axis test or a gain that is not the servo's compliance."""
    from pih.sim.scene import SceneConfig

    gain = 1 / SceneConfig().servo_kp
    assert gain == pytest.approx(0.0002)
    calm, _ = label(state((0, 0, -4), (0, 0, -4.5), force=(1.9, 0, 0)), CFG, MAX_STEP)
    assert calm[:2] == pytest.approx([0.0, 0.0], abs=1e-12)
    pushed, _ = label(state((0, 0, -4), (0, 0, -4.5), force=(2.5, 0, 0)), CFG, MAX_STEP)
    assert pushed[:2] == pytest.approx([-2.5 * gain, 0.0], abs=1e-9)
    diagonal, _ = label(state((0, 0, -4), (0, 0, -4.5), force=(1.5, -1.5, 0)), CFG, MAX_STEP)  # 2.12 N
    assert diagonal[:2] == pytest.approx([-1.5 * gain, 1.5 * gain], abs=1e-9)


def test_it_realigns_when_its_descent_is_blocked() -> None:
    # in the hole, the set-point 3 mm below the tip: the peg is stuck, stop pushing
    action, phase = label(state((0.1, 0, -4), (0.1, 0, -7)), CFG, MAX_STEP)
    assert phase == "insert"
    assert action[2] == pytest.approx(MAX_STEP)  # towards settle_depth below the tip, clipped
    moving, _ = label(state((0.1, 0, -4), (0.1, 0, -4.6)), CFG, MAX_STEP)
    assert moving[2] == pytest.approx(-CFG.insert_step)


def test_a_label_is_a_function_of_the_state_alone() -> None:
    expert = ForceAwareExpert(CFG, MAX_STEP)
    obs = {"ee": HOLE + [0.003, 0, 0.02], "ft": np.r_[TARE, 0, 0, 0]}
    expert.reset(obs, HOLE)
    probe = {"ee": HOLE + [0.0001, 0, -0.004], "ft": np.r_[TARE + [0, 0, -20], 0, 0, 0]}
    first = expert.label(probe, HOLE + [0.0001, 0, -0.005])
    for _ in range(5):  # acting moves the tracked set-point; labelling a given state does not care
        expert.act(obs)
    again = expert.label(probe, HOLE + [0.0001, 0, -0.005])
    np.testing.assert_array_equal(first[0], again[0])
    assert first[1] == again[1]


def test_it_acts_as_the_scripted_expert_where_no_reflex_fires() -> None:
    env = make_env(EnvConfig())
    try:
        for i in range(3):
            seed = episode_seed(0, i)
            scripted = run_expert_episode(env, make_expert(env, ExpertConfig()), seed, "random")
            aware = run_expert_episode(env, make_expert(env, ForceAwareConfig()), seed, "random")
            np.testing.assert_allclose(scripted.actions, aware.actions, rtol=0, atol=1e-8)  # 10 nm: float order
            np.testing.assert_array_equal(scripted.phase, aware.phase)
    finally:
        env.close()


def test_the_phase_thresholds_are_the_documented_ones() -> None:
    """Touching: press over 1 N, or the tip within 0.2 mm of the rim height; on the surface,
    insert within 0.15 mm of the axis; 0.5 mm below the rim, insert wherever the tip is.
    Catches dropping either clause of the contact test or a looser alignment tolerance."""
    assert phase_of(state((3, 0, 3), force=(0, 0, -1.5)), CFG) == "align"
    assert phase_of(state((3, 0, 3), force=(0, 0, -0.5)), CFG) == "approach"
    assert phase_of(state((3, 0, 0.1)), CFG) == "align"
    assert phase_of(state((3, 0, 0.3)), CFG) == "approach"
    assert phase_of(state((0.1, 0, 0.05)), CFG) == "insert"
    assert phase_of(state((0.2, 0, 0.05)), CFG) == "align"
    assert phase_of(state((1.0, 0, -0.6)), CFG) == "insert"
    assert phase_of(state((1.0, 0, -0.4)), CFG) == "align"


def test_it_backs_off_only_above_12_newtons() -> None:
    """The README's threshold: 11 N of press on the surface leaves the descent to the press depth, 13 N lifts."""
    below, _ = label(state((3, 0, 0.05), force=(0, 0, -11)), CFG, MAX_STEP)
    above, _ = label(state((3, 0, 0.05), force=(0, 0, -13)), CFG, MAX_STEP)
    assert below[2] == pytest.approx(-CFG.press_depth - 0.00005, abs=1e-9)  # towards 0.6 mm below the rim
    assert above[2] == pytest.approx(CFG.backoff_step, abs=1e-9)


def test_a_blocked_descent_brings_the_setpoint_back_to_0_3_mm_below_the_tip() -> None:
    """Set-point 2.2 mm below the tip (blocked: over 2 mm): the move is 2.2 - 0.3 = 1.9 mm up, under
    the 2 mm clip, so both the block depth and the settle depth show; 1.8 mm below is still descending."""
    blocked, _ = label(state((0.1, 0, -4), (0.1, 0, -6.2)), CFG, MAX_STEP)
    assert blocked[2] == pytest.approx(0.0019, abs=1e-8)
    descending, _ = label(state((0.1, 0, -4), (0.1, 0, -5.8)), CFG, MAX_STEP)
    assert descending[2] == pytest.approx(-CFG.insert_step, abs=1e-9)


def test_the_episode_interface_tares_at_reset_and_tracks_the_servo() -> None:
    """``reset`` tares the reading at rest (here biased 3 N along x), ``follow`` hands the servo's
    set-point over and ``act`` moves it by what it returns. In the hole with only the bias on the
    sensor: no yield (untared, 3 N would pass the 2 N wall force); the followed set-point 2.2 mm
    below the tip is blocked (1.9 mm up), and after that move it descends again."""
    bias = np.array([3.0, 0.0, TARE[2]])
    expert = ForceAwareExpert(CFG, MAX_STEP)
    expert.reset({"ee": HOLE + [0.0001, 0, 0.02], "ft": np.r_[bias, 0, 0, 0]}, HOLE)
    obs = {"ee": HOLE + [0.0001, 0, -0.004], "ft": np.r_[bias, 0, 0, 0]}
    expert.follow(HOLE + [0.0001, 0, -0.0062])
    first, phase = expert.act(obs)
    assert phase == "insert"
    assert first[0] == pytest.approx(-0.0001, abs=1e-9) and first[2] == pytest.approx(0.0019, abs=1e-8)
    second, _ = expert.act(obs)
    assert second[2] == pytest.approx(-CFG.insert_step, abs=1e-9)


def _handover(env, seed: int, offset: tuple[float, float], prefix: list[tuple[float, float, float]]) -> tuple[str, float]:
    """Drive the peg with ``prefix`` (m per step), then give the expert the servo's set-point and
    let it finish; the outcome and the peak force after the handover."""
    u = env.unwrapped
    obs, info = env.reset(seed=seed, options={"hole": "random", "peg_offset": offset})
    expert = ForceAwareExpert(CFG, u.config.max_step)
    expert.reset(obs, info["hole_position"])
    for a in prefix:
        obs, _, terminated, truncated, info = env.step(np.asarray(a))
        assert not (terminated or truncated), "the constructed prefix must leave the episode running"
    expert.follow(u.robot.setpoint(u.data))
    forces = []
    while True:
        action, _ = expert.act(obs)
        obs, _, terminated, truncated, info = env.step(action)
        forces.append(u.trace_state()["contact_force"])
        if terminated or truncated:
            return str(info["outcome"]), max(forces)


OFF_PATH = {
    # 2 mm off axis and pressed 8 mm into the surface (about 40 N, just under the stop)
    "pushed-misaligned": ((0.002, 0.0), [(0, 0, -0.002)] * 13),
    # dropped 4 mm into the hole, then the set-point wound 6 mm towards the +x wall
    "wound-against-wall": ((0.0, 0.0), [(0, 0, -0.002)] * 12 + [(0.0015, 0, -0.0005)] * 4),
    # a random walk down from 14 mm off axis
    "random-walk": ((0.01, -0.01), [tuple(step) for step in
                                    np.random.default_rng(0).uniform(-0.002, 0.002, (15, 3)) - [0, 0, 0.001]]),
}


@pytest.mark.parametrize("case", sorted(OFF_PATH))
def test_it_inserts_from_states_off_its_own_path(case: str) -> None:
    offset, prefix = OFF_PATH[case]
    env = make_env(EnvConfig(observe_image=False))
    try:
        for seed in range(3):
            outcome, _ = _handover(env, seed, offset, prefix)
            assert outcome == "full", (case, seed)
    finally:
        env.close()


def _noisy_episode(env, expert: ForceAwareExpert, seed: int, noise: EpisodeNoise) -> str:
    """An episode as ``pih collect --noise`` runs it, without recording (no images: faster)."""
    obs, info = env.reset(seed=seed, options={"hole": "random"})
    expert.reset(obs, info["hole_position"])
    while True:
        applied = noise.perturb(expert.act(obs)[0], MAX_STEP)
        expert.executed(applied)
        obs, _, terminated, truncated, info = env.step(applied)
        if terminated or truncated:
            return str(info["outcome"])


def test_it_inserts_99_percent_with_the_hole_random_and_noise_injected() -> None:
    env = make_env(EnvConfig(observe_image=False))
    expert = ForceAwareExpert(CFG, MAX_STEP)
    noise = NoiseInjection((0.0005, 0.0005, 0.0005))
    try:
        outcomes = Counter(_noisy_episode(env, expert, episode_seed(3, i), EpisodeNoise(noise, 3, i))
                           for i in range(100))
    finally:
        env.close()
    assert outcomes["full"] >= 99, outcomes


def test_collect_records_which_expert_made_the_file(tmp_path: Path) -> None:
    from pih.cli import main

    out = tmp_path / "aware.hdf5"
    assert main(["collect", "--episodes", "5", "--out", str(out), "--expert", "force-aware", "--workers", "1",
                 "--no-progress"]) == 0
    with h5py.File(out, "r") as f:
        recorded = json.loads(f.attrs["expert_config"])
    assert recorded["kind"] == "force-aware"
    assert recorded["backoff_force"] == CFG.backoff_force
