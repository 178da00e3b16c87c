"""Noise injection (DART): executed actions change, labels stay the expert's clean actions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pih.cli import main
from pih.data.demos import collect
from pih.data.hdf5 import content_hash, load_split, open_demos
from pih.data.noise import EpisodeNoise, NoiseInjection
from pih.data.schema import demo_index
from pih.errors import PihError
from pih.expert import ExpertConfig, ScriptedExpert

SIGMA = (0.0005, 0.0005, 0.0002)
EPISODES = 6


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("dart")
    common = dict(episodes=EPISODES, seed=3, hole="random", workers=1, progress=False)
    return {"clean": (collect(root / "clean.hdf5", **common), root / "clean.hdf5")[1],
            "noisy": (collect(root / "noisy.hdf5", noise=NoiseInjection(SIGMA), **common), root / "noisy.hdf5")[1]}


def test_noise_changes_executed_actions_and_not_labels(files: dict[str, Path]) -> None:
    with open_demos(files["clean"]) as clean, open_demos(files["noisy"]) as noisy:
        assert noisy.attrs["noise"] == {"sigma": list(SIGMA), "episodes": 1.0, "steps": 1.0}
        assert "noise" not in clean.attrs
        assert json.loads(noisy._f["data"].attrs["env_args"])["pih_collection"]["noise"]["sigma"] == list(SIGMA)
        errors = []
        for name in noisy.demos:
            a, b = clean.episode(name), noisy.episode(name)
            assert a.executed_actions is None and b.executed_actions is not None
            np.testing.assert_array_equal(a.ee[0], b.ee[0])  # same start ...
            np.testing.assert_array_equal(a.actions[0], b.actions[0])  # ... same first label
            assert not np.array_equal(b.executed_actions[0], b.actions[0])  # but not what was executed
            errors.append(b.executed_actions - b.actions)
    errors = np.concatenate(errors)
    inside = np.all(np.abs(errors) < 0.0015, axis=1)  # steps the action limit did not clip
    np.testing.assert_allclose(errors[inside].std(axis=0), SIGMA, rtol=0.35)
    np.testing.assert_allclose(errors[inside].mean(axis=0), 0.0, atol=0.00025)


def test_labels_are_the_experts_actions_for_the_states_it_saw(files: dict[str, Path]) -> None:
    """Replaying the recorded observations to a fresh expert told what was executed gives back every
    label: the labels are the expert's clean actions from the states the noise led to."""
    with open_demos(files["noisy"]) as demos:
        max_step = demos.env_config.max_step
        for name in demos.demos:
            episode = demos.episode(name)
            expert = ScriptedExpert(ExpertConfig(**demos.attrs["expert_config"]), max_step=max_step)
            obs = lambda t: {"ee": episode.ee[t], "ft": episode.ft[t]}  # noqa: E731
            expert.reset(obs(0), episode.hole_position)
            for t in range(episode.num_samples):
                action, _ = expert.act(obs(t))
                np.testing.assert_array_equal(action, episode.actions[t], err_msg=f"{name} step {t}")
                expert.executed(episode.executed_actions[t])


def test_the_expert_recovers_from_the_perturbed_states(files: dict[str, Path]) -> None:
    with open_demos(files["noisy"]) as demos:
        assert demos.outcome_counts().get("full", 0) == EPISODES
        split = load_split(files["noisy"], "train", ["actions"])
        assert len(split.arrays["actions"]) == sum(demos.num_samples(n) for n in demos.split("train"))


def test_executed_actions_are_clipped_to_the_action_limit(files: dict[str, Path]) -> None:
    """What the file says was executed is what the env executed: label plus noise, clipped to
    +-max_step per axis (the approach's 2 mm steps plus noise reach the limit)."""
    with open_demos(files["noisy"]) as demos:
        limit = np.float32(demos.env_config.max_step)
        executed = np.concatenate([demos.episode(n).executed_actions for n in demos.demos])
    assert np.abs(executed).max() <= limit
    assert np.any(np.abs(executed) == limit), "no step reached the limit: the clip would go untested"


def test_noise_is_inactive_when_no_episode_or_no_step_may_be_perturbed() -> None:
    assert NoiseInjection(SIGMA).active
    assert not NoiseInjection(SIGMA, episodes=0.0).active and not NoiseInjection(SIGMA, steps=0.0).active
    assert not NoiseInjection((0.0, 0.0, 0.0)).active


def test_cli_sigma_is_in_mm_per_axis_x_y_z() -> None:
    assert NoiseInjection.from_cli("0.5,0.5,0.2").sigma == pytest.approx((0.0005, 0.0005, 0.0002), abs=1e-15)
    assert NoiseInjection.from_cli("0.3").sigma == pytest.approx((0.0003,) * 3, abs=1e-15)


def test_a_fraction_of_episodes_is_noisy_the_same_at_any_worker_count(tmp_path: Path) -> None:
    noise = NoiseInjection(SIGMA, episodes=0.5)
    one = collect(tmp_path / "one.hdf5", 8, seed=5, workers=1, progress=False, noise=noise).out
    two = collect(tmp_path / "two.hdf5", 8, seed=5, workers=2, progress=False, noise=noise).out
    assert content_hash(one) == content_hash(two)
    with open_demos(one) as demos:
        noisy = [demos.episode(n).executed_actions is not None for n in demos.demos]
    assert 0 < sum(noisy) < len(noisy)
    assert sum(noisy) == sum(EpisodeNoise(noise, 5, i).noisy for i in range(8))


def test_each_episode_executes_the_noise_of_its_own_stream(tmp_path: Path) -> None:
    """Episode i of a collection seeded s is noisy or clean as ``EpisodeNoise(noise, s, i)`` says, and a noisy
    one executes exactly that stream's perturbation of each label: unperturbed steps at the label, the others
    label plus noise, clipped. Catches the runner seeding an episode's noise with another seed or index (index
    + 1 kept the count of noisy episodes that the worker-count test compares)."""
    noise = NoiseInjection(SIGMA, episodes=0.5, steps=0.5)
    out = collect(tmp_path / "d.hdf5", 5, seed=3, workers=1, progress=False, noise=noise).out
    with open_demos(out) as demos:
        max_step = demos.env_config.max_step
        episodes = {demo_index(n): demos.episode(n) for n in demos.demos}
    streams = {i: EpisodeNoise(noise, 3, i) for i in episodes}
    noisy = {i for i, stream in streams.items() if stream.noisy}
    assert sorted(episodes) == list(range(5)) and 0 < len(noisy) < 5
    assert {i for i, e in episodes.items() if e.executed_actions is not None} == noisy
    for i in sorted(noisy):
        e = episodes[i]
        want = np.stack([streams[i].perturb(label, max_step) for label in e.actions])
        np.testing.assert_array_equal(e.executed_actions, want, err_msg=f"episode {i}")
        clean_steps = np.all(want == e.actions, axis=1)
        assert 0 < clean_steps.sum() < len(clean_steps), "half the steps are perturbed, not none or all"


def test_noise_of_a_step_fraction_perturbs_only_those_steps() -> None:
    noise = EpisodeNoise(NoiseInjection(SIGMA, steps=0.3), collection_seed=1, index=0)
    action = np.array([0.001, 0.0, -0.001], np.float32)
    out = np.array([noise.perturb(action, 0.002) for _ in range(400)])
    changed = np.any(out != action, axis=1).mean()
    assert 0.2 < changed < 0.4


def test_a_finished_file_is_not_resumed_with_other_noise(files: dict[str, Path]) -> None:
    with pytest.raises(PihError, match="noise"):
        collect(files["noisy"], EPISODES, seed=3, hole="random", workers=1, progress=False, resume=True)


@pytest.mark.parametrize("flags", [["--noise", "abc"], ["--noise", "0.5,0.5"], ["--noise", "-1"],
                                   ["--noise", "0.5", "--noise-steps", "2"],
                                   ["--noise", "0", "--noise-episodes", "0.5"]])
def test_bad_noise_settings_are_one_line_and_exit_status_2(flags: list[str], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d.hdf5"
    code = main(["collect", "--episodes", "2", "--out", str(out), "--no-progress", *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "noise" in err[0], err
    assert not out.exists()


@pytest.mark.parametrize("flags, message", [
    (["--noise", "0", "--noise-episodes", "0.5"], "--noise-episodes and --noise-steps need a --noise SIGMA_MM above 0"),
    (["--noise", "0.5", "--noise-episodes", "0"], "--noise-episodes 0 perturbs no step; give a fraction above 0"),
    (["--noise", "0.5", "--noise-steps", "0"], "--noise-steps 0 perturbs no step; give a fraction above 0"),
])
def test_noise_that_perturbs_nothing_names_what_makes_it_nothing(flags: list[str], message: str, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """A zero sigma and a zero fraction are refused with their own reasons (a zero fraction was
    told its sigma of 0.5 mm was not above 0)."""
    assert main(["collect", "--episodes", "2", "--out", str(tmp_path / "d.hdf5"), "--no-progress", *flags]) == 2
    assert message in capsys.readouterr().err
