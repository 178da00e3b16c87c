"""The scripted expert: what it achieves with the hole randomised (seeds 0 to 49), phase order, how it moves."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads; registers the env)
from collections import Counter

import numpy as np
import pytest

from pih.envs.peg_in_hole import PHASES, EnvConfig, PegInHoleEnv
from pih.expert import ExpertConfig, ScriptedExpert

EPISODES = 50


def _episode(env: PegInHoleEnv, expert: ScriptedExpert, seed: int, hole: str = "random") -> tuple[str, list[dict]]:
    """Run one expert episode (at most the registered 150 steps); the outcome and a record per step."""
    obs, info = env.reset(seed=seed, options={"hole": hole})
    expert.reset(obs, info["hole_position"])
    steps = []
    for _ in range(150):
        action, phase = expert.act(obs)
        steps.append({"phase": phase, "action": action, "ee": obs["ee"].astype(float), "rim": info["hole_position"][2],
                      "hole": info["hole_position"]})
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info["outcome"], steps


@pytest.fixture(scope="module")
def episodes() -> list[tuple[str, list[dict]]]:
    env = PegInHoleEnv(EnvConfig(observe_image=False))
    expert = ScriptedExpert(ExpertConfig(), max_step=env.config.max_step)
    try:
        return [_episode(env, expert, seed) for seed in range(EPISODES)]
    finally:
        env.close()


def test_expert_inserts_fully_with_the_hole_randomised(episodes: list) -> None:
    outcomes = Counter(outcome for outcome, _ in episodes)
    assert outcomes == {"full": EPISODES}, outcomes  # fixed seeds, fixed outcomes: all 50 insert (200 of 200 measured)


def test_phases_go_approach_align_insert_and_never_back(episodes: list) -> None:
    for outcome, steps in episodes:
        order = [PHASES.index(s["phase"]) for s in steps]
        assert order == sorted(order), order
        if outcome == "full":
            assert [p for i, p in enumerate(order) if i == 0 or p != order[i - 1]] == [0, 1, 2]


def test_expert_moves_as_the_paper_describes(episodes: list) -> None:
    """Approach straight down; align by sliding on the surface towards the hole centre; insert down."""
    for outcome, steps in episodes:
        for s in steps:
            assert s["action"].dtype == np.float32 and s["action"].shape == (3,)
            a = s["action"].astype(float)
            assert np.abs(a).max() <= 0.002 + 1e-9
            if s["phase"] == "approach":
                assert a[0] == 0.0 and a[1] == 0.0
            elif s["phase"] == "insert":
                assert a[2] < 0 and np.abs(a[:2]).max() <= ExpertConfig().align_tolerance + 1e-9
        align = [s for s in steps if s["phase"] == "align"]
        assert align, "no alignment phase"
        for s in align[1:-1]:  # on the surface: within half a millimetre of the rim height
            assert abs(s["ee"][2] - s["rim"]) < 5e-4
        start = align[0]
        d0 = np.linalg.norm(start["ee"][:2] - start["hole"][:2])
        if outcome == "full":  # aligned (or dropped in) when insertion starts
            first = next(s for s in steps if s["phase"] == "insert")
            assert np.linalg.norm(first["ee"][:2] - first["hole"][:2]) < 0.0005
        # along a straight line to the centre: the lateral commands all point at the hole
        direction = (start["hole"][:2] - start["ee"][:2]) / max(d0, 1e-9)
        for s in align[:-1]:
            lateral = s["action"][:2].astype(float)
            if np.linalg.norm(lateral) > 1e-4:
                assert lateral @ direction / np.linalg.norm(lateral) > 0.95


def test_expert_is_deterministic_and_succeeds_at_the_fixed_hole() -> None:
    env = PegInHoleEnv(EnvConfig(observe_image=False))
    expert = ScriptedExpert(max_step=env.config.max_step)
    try:
        runs = [_episode(env, expert, seed, hole="fixed") for seed in (0, 1, 2, 0)]
    finally:
        env.close()
    assert [r[0] for r in runs] == ["full"] * 4
    np.testing.assert_array_equal([s["action"] for s in runs[0][1]], [s["action"] for s in runs[3][1]])


def test_contact_is_the_tared_press_force_or_the_rim_height() -> None:
    """Approach ends at contact: the tared press force over ``contact_force`` (1 N) even 3 mm above
    the rim, or the tip within 0.2 mm of the rim height with no force at all. Constructed states,
    the sensor reading 2 N at rest (a bias the tare removes). Catches dropping either clause of
    the contact test, or the tare."""
    hole = np.array([0.4, 0.0, 0.05])
    rest_fz = 2.0

    def phase(ee_mm: tuple[float, float, float], press: float) -> str:
        expert = ScriptedExpert(ExpertConfig(), max_step=0.002)
        expert.reset({"ee": hole + [0.003, 0.0, 0.02], "ft": np.r_[0.0, 0.0, rest_fz, 0.0, 0.0, 0.0]}, hole)
        ft = np.r_[0.0, 0.0, rest_fz - press, 0.0, 0.0, 0.0]
        return expert.act({"ee": hole + np.asarray(ee_mm) / 1000, "ft": ft})[1]

    assert phase((3, 0, 3), press=1.5) == "align"  # touching something above the rim: the force says so
    assert phase((3, 0, 3), press=0.5) == "approach"  # under the 1 N threshold
    assert phase((3, 0, 3), press=0.0) == "approach"  # the 2 N bias alone is no contact
    assert phase((3, 0, 0.1), press=0.0) == "align"  # at the rim height: contact without a force reading
    assert phase((3, 0, 0.3), press=0.0) == "approach"
