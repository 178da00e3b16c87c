"""DAgger: the aggregate is a valid demonstration file whose rollout labels are the expert's for
the states the mixture visited; rounds resume; the rollouts do not depend on the worker count."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pih.dagger import DAGGER_FILE, DaggerConfig, read_rollouts, rollout_seed, rollouts, run_dagger
from pih.data.demos import open_demos
from pih.data.schema import SPLITS
from pih.errors import PihError
from pih.force_expert import ExpertInput, ForceAwareConfig, label
from pih.train import TrainConfig, train

EPISODES = 3
MAX_STEP = 0.002


def _train_config(demos: Path, out: Path) -> TrainConfig:
    return TrainConfig(data=demos, controller="resnet+ft", out=out, encoder_weights="random", epochs=1, patience=1,
                       batch_size=64)


@pytest.fixture(scope="module")
def dagger_run(real_demos: Path, tmp_path_factory: pytest.TempPathFactory, one_torch_thread) -> DaggerConfig:
    out = tmp_path_factory.mktemp("dagger") / "run"
    cfg = DaggerConfig(train=_train_config(real_demos, out / "round_0"), out=out, rounds=1, episodes=EPISODES,
                       beta=0.5, batch=2)
    run_dagger(cfg, workers=1, progress=False, train_fn=lambda c, progress: train(c, progress=False))
    return cfg


def test_the_aggregate_is_a_valid_file_that_keeps_the_demos(dagger_run: DaggerConfig, real_demos: Path) -> None:
    with open_demos(real_demos) as demos, open_demos(dagger_run.out / "data_1.hdf5") as agg:
        assert len(agg.demos) == len(demos.demos) + EPISODES
        for name in demos.demos:
            np.testing.assert_array_equal(agg.array(name, "image"), demos.array(name, "image"))
            np.testing.assert_array_equal(agg.array(name, "actions"), demos.array(name, "actions"))
        added = [n for n in agg.demos if n not in set(demos.demos)]
        assert agg.split("train") == demos.split("train") + added  # whatever their outcome
        for split in ("valid", "test"):
            assert agg.split(split) == demos.split(split)
        info = json.loads(agg.attrs["dagger"])
        assert info["round"] == 1 and info["rollouts"] == EPISODES and info["beta"] == 0.5


def test_rollout_labels_are_the_experts_actions_for_the_visited_states(dagger_run: DaggerConfig,
                                                                       real_demos: Path) -> None:
    episodes = read_rollouts(dagger_run.out / "data_1.hdf5", real_demos)
    mixed = 0
    for ep in episodes:
        assert ep.executed_actions is not None
        # the servo's set-point before step t: the tip at rest plus everything executed so far
        setpoints = ep.ee[0].astype(float) + np.vstack([np.zeros(3), np.cumsum(ep.executed_actions[:-1], axis=0)])
        tare = ep.ft[0, :3].astype(float)
        for t in range(ep.num_samples):
            state = ExpertInput(ee=ep.ee[t].astype(float), setpoint=setpoints[t], ft=ep.ft[t].astype(float),
                                tare=tare, hole=ep.hole_position)
            expected, phase = label(state, ForceAwareConfig(), MAX_STEP)
            np.testing.assert_allclose(ep.actions[t], expected, rtol=0, atol=1e-6)  # 1 um (float32 records)
        mixed += int(np.any(np.abs(ep.executed_actions - ep.actions) > 1e-6))
    assert mixed > 0, "with beta 0.5 some executed actions must be the controller's"


def test_a_finished_round_is_kept_when_run_again(dagger_run: DaggerConfig) -> None:
    out = dagger_run.out
    stamps = {p: p.stat().st_mtime_ns for p in (out / "data_1.hdf5", out / "round_1" / "model.safetensors",
                                                  out / "round_0" / "model.safetensors")}
    before = json.loads((out / DAGGER_FILE).read_text())

    def refuse(cfg: TrainConfig, progress: bool) -> Path:
        assert cfg.resume and not cfg.force, "a finished round must not be retrained"
        return train(cfg, progress=False)

    after = run_dagger(dagger_run, workers=1, progress=False, train_fn=refuse)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    for b, a in zip(before["rounds"], after["rounds"]):
        assert {k: v for k, v in a.items() if k != "rollout_seconds"} == \
               {k: v for k, v in b.items() if k != "rollout_seconds"}


def test_a_second_round_aggregates_every_rollout_so_far_from_the_previous_controller(
        dagger_run: DaggerConfig, real_demos: Path, tmp_path: Path) -> None:
    """Two rounds of one short rollout each on the finished round 0: round 2 rolls out round 1's
    controller with beta halved (0.5, 0.25), and its aggregate keeps round 1's rollout beside its
    own, both in the train mask (catches an aggregate of the last round only, a stale policy, or
    a beta schedule off by one round)."""
    cfg = dataclasses.replace(dagger_run, out=tmp_path / "two", rounds=2, episodes=1, batch=1, max_steps=4,
                              round0=dagger_run.out / "round_0")
    record = run_dagger(cfg, workers=1, progress=False, train_fn=lambda c, progress: train(c, progress=False))
    assert [r["beta"] for r in record["rounds"]] == [1.0, 0.5, 0.25]
    first = read_rollouts(cfg.out / "data_1.hdf5", real_demos)
    both = read_rollouts(cfg.out / "data_2.hdf5", real_demos)
    assert len(first) == 1 and len(both) == 2
    for key in ("ee", "actions", "executed_actions"):
        np.testing.assert_array_equal(getattr(both[0], key), getattr(first[0], key))
    for r, ep in zip((1, 2), both):  # the mixture: the expert's action where the round's draw is under beta_r
        env_seed, mix_seed = rollout_seed(cfg.seed, r, 0).generate_state(2, dtype=np.uint32)
        expert_steps = np.random.default_rng(int(mix_seed)).random(ep.num_samples) < cfg.beta_of(r)
        assert ep.seed == int(env_seed)
        np.testing.assert_array_equal(np.all(ep.executed_actions == ep.actions, axis=1), expert_steps)
    assert both[0].seed != both[1].seed, "each round draws its own starts"
    with open_demos(real_demos) as demos, open_demos(cfg.out / "data_2.hdf5") as agg:
        added = [n for n in agg.demos if n not in set(demos.demos)]
        assert agg.split("train") == demos.split("train") + added and len(added) == 2
        info = json.loads(agg.attrs["dagger"])
    assert info["round"] == 2 and info["policy"] == "round_1"
    assert record["rounds"][2]["rollout_samples"] == sum(ep.num_samples for ep in both)


def test_beta_one_rolls_out_the_expert_itself(dagger_run: DaggerConfig) -> None:
    cfg = dataclasses.replace(dagger_run, beta=1.0, episodes=2)
    pairs = rollouts(dagger_run.out / "round_0", 1, cfg, workers=1)
    for _, ep in pairs:
        np.testing.assert_array_equal(ep.executed_actions, ep.actions)
        assert ep.outcome == "full"


def test_rollouts_are_the_same_for_any_worker_count(dagger_run: DaggerConfig) -> None:
    cfg = dataclasses.replace(dagger_run, episodes=2, batch=1)
    one = rollouts(dagger_run.out / "round_0", 1, cfg, workers=1)
    two = rollouts(dagger_run.out / "round_0", 1, cfg, workers=2)
    assert [i for i, _ in one] == [i for i, _ in two] == [0, 1]
    for (_, a), (_, b) in zip(one, two):
        for key in ("ee", "ft", "actions", "executed_actions", "image"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


def test_cli_defaults_are_200_rollouts_at_the_demos_hole_and_beta_halved_from_0_5(tmp_path: Path) -> None:
    """The README's ``pih dagger``: 200 rollouts a round by default, the hole where the demos were
    (fixed), beta 0.5 in round 1 and halved each round after; the flags' defaults and the library's
    agree, so a default changed in one place only fails."""
    from pih.cli import build_parser

    args = build_parser().parse_args(["dagger", "--data", str(tmp_path / "d.hdf5"), "--controller", "resnet",
                                      "--out", str(tmp_path / "dag")])
    assert (args.episodes, args.hole, args.beta, args.beta_decay) == (200, "fixed", 0.5, 0.5)
    cfg = DaggerConfig(train=None, out=tmp_path / "dag")
    assert (cfg.episodes, cfg.hole, cfg.beta, cfg.beta_decay, cfg.rounds) == (200, "fixed", 0.5, 0.5, args.rounds)
    assert [cfg.beta_of(r) for r in (1, 2, 3)] == [0.5, 0.25, 0.125]


@pytest.mark.parametrize("flags, message", [
    (["--rounds", "0"], "rounds must be >= 1"),
    (["--beta", "1.5"], "beta must be in [0, 1]"),
    (["--episodes", "0"], "episodes per round must be >= 1"),
])
def test_bad_settings_are_one_line_and_exit_status_2(flags: list[str], message: str, real_demos: Path,
                                                     tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from pih.cli import main

    out = tmp_path / "dag"
    code = main(["dagger", "--data", str(real_demos), "--controller", "resnet", "--out", str(out), *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
    assert not out.exists()


def test_a_missing_demo_file_is_one_line_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from pih.cli import main

    out = tmp_path / "dag"
    code = main(["dagger", "--data", str(tmp_path / "none.hdf5"), "--controller", "resnet", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert not out.exists()


# ------------------------------------------------------------------------------------ killed runs
def _one_short_round(dagger_run: DaggerConfig, out: Path, **changes) -> DaggerConfig:
    """One round of one 4-step rollout on the fixture's finished round 0."""
    return dataclasses.replace(dagger_run, out=out, rounds=1, episodes=1, batch=1, max_steps=4,
                               round0=dagger_run.out / "round_0", **changes)


def _train(cfg: TrainConfig, progress: bool) -> Path:
    return train(cfg, progress=False)


def _killed_in_round_1s_training(cfg: DaggerConfig, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run ``cfg`` and kill it in round 1's training after its epochs, before summary.json."""
    import pih.train as train_mod

    def killed(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(train_mod, "_finish", killed)
        with pytest.raises(KeyboardInterrupt):
            run_dagger(cfg, workers=1, progress=False, train_fn=_train)


def test_a_round_killed_while_retraining_continues_on_its_rollouts_and_checkpoint(
        dagger_run: DaggerConfig, real_demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A kill in round 1's training (the run folder holds a config and a checkpoint) leaves
    data_1.hdf5 whole and dagger.json at round 0; the rerun keeps that aggregate byte for byte
    without rolling out again, resumes the training instead of restarting it, and ends with the
    weights of a run that was never killed."""
    import pih.dagger as dagger_mod
    from safetensors.torch import load_file

    cfg = _one_short_round(dagger_run, tmp_path / "d")
    _killed_in_round_1s_training(cfg, monkeypatch)
    assert (cfg.out / "round_1" / "config.json").is_file() and not (cfg.out / "round_1" / "summary.json").exists()
    assert [r["round"] for r in json.loads((cfg.out / DAGGER_FILE).read_text())["rounds"]] == [0]
    aggregate = (cfg.out / "data_1.hdf5").read_bytes()
    calls: list[TrainConfig] = []

    def resumed(c: TrainConfig, progress: bool) -> Path:
        calls.append(c)
        return _train(c, progress)

    def no_rollouts(*args: object, **kwargs: object) -> None:
        raise AssertionError("the interrupted round was rolled out again")

    with monkeypatch.context() as m:
        m.setattr(dagger_mod, "rollouts", no_rollouts)
        record = run_dagger(cfg, workers=1, progress=False, train_fn=resumed)
    assert [(c.resume, c.force) for c in calls] == [(True, False)]
    assert [r["round"] for r in record["rounds"]] == [0, 1] and (cfg.out / "round_1" / "summary.json").is_file()
    assert (cfg.out / "data_1.hdf5").read_bytes() == aggregate
    assert len(read_rollouts(cfg.out / "data_1.hdf5", real_demos)) == 1
    assert not list(cfg.out.glob(".tmp-*")) and not list((cfg.out / "round_1").glob(".tmp-*"))
    whole = _one_short_round(dagger_run, tmp_path / "whole")
    run_dagger(whole, workers=1, progress=False, train_fn=_train)
    a, b = (load_file(str(c.out / "round_1" / "model.safetensors")) for c in (cfg, whole))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_killed_round_rerun_with_other_training_settings_is_refused_and_kept(
        dagger_run: DaggerConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """pih dagger has no --force: a rerun whose training settings differ from the interrupted
    round's is refused in one line naming them, and the round's files stay as they were."""
    cfg = _one_short_round(dagger_run, tmp_path / "d")
    _killed_in_round_1s_training(cfg, monkeypatch)
    before = {p.relative_to(cfg.out): p.read_bytes() for p in cfg.out.rglob("*") if p.is_file()}
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=5e-4))
    with pytest.raises(PihError, match=r"cannot continue the DAgger run in .*: round_1 was trained with other "
                                       r"training settings \(lr\); choose another --out"):
        run_dagger(other, workers=1, progress=False, train_fn=_train)
    assert {p.relative_to(cfg.out): p.read_bytes() for p in cfg.out.rglob("*") if p.is_file()} == before


def test_a_rerun_with_other_rollout_settings_does_not_pass_off_the_old_round(dagger_run: DaggerConfig,
                                                                             tmp_path: Path) -> None:
    """A finished round is kept only for the settings it was rolled out with: a rerun with another
    beta is refused in one line naming it (dagger.json never claims settings its data were not
    drawn with), and nothing of the first run changes; more rounds with the same settings continue."""
    first = _one_short_round(dagger_run, tmp_path / "d")
    run_dagger(first, workers=1, progress=False, train_fn=_train)
    before = {p.name: p.read_bytes() for p in first.out.iterdir() if p.is_file()}
    with pytest.raises(PihError, match=r"cannot continue the DAgger run in .*\(beta 0.5 -> 0.9\); choose another"):
        run_dagger(dataclasses.replace(first, beta=0.9), workers=1, progress=False, train_fn=_train)
    assert {p.name: p.read_bytes() for p in first.out.iterdir() if p.is_file()} == before
    with open_demos(first.out / "data_1.hdf5") as agg:
        assert json.loads(agg.attrs["dagger"])["beta"] == json.loads((first.out / "dagger.json").read_text())[
            "settings"]["beta"] == 0.5


def test_a_rerun_removes_the_temporary_aggregate_a_killed_write_left(dagger_run: DaggerConfig,
                                                                      tmp_path: Path) -> None:
    """A SIGKILL while data_1.hdf5 is written leaves its temporary file (an HDF5 file the size of
    demos + rollouts); the rerun deletes it, as pih train deletes its run folder's."""
    cfg = _one_short_round(dagger_run, tmp_path / "d")
    cfg.out.mkdir(parents=True)
    stale = cfg.out / ".tmp-data_1.hdf5.k1lled"
    stale.write_bytes(b"\x89HDF\r\n\x1a\n half an aggregate")

    def killed(cfg: TrainConfig, progress: bool) -> Path:  # stop at the retraining: the rollouts are written
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_dagger(cfg, workers=1, progress=False, train_fn=killed)
    assert (cfg.out / "data_1.hdf5").is_file()
    assert not stale.exists()


def test_a_second_dagger_on_a_folder_being_written_is_refused_and_leaves_it_intact(dagger_run: DaggerConfig,
                                                                                   tmp_path: Path) -> None:
    """While one pih dagger writes its folder (here paused before round 1's training, its aggregate
    written), a second on that --out is one line that touches nothing; the first then finishes."""
    import threading

    from background import in_background

    cfg, paused, go = _one_short_round(dagger_run, tmp_path / "d"), threading.Event(), threading.Event()

    def pausing(c: TrainConfig, progress: bool) -> Path:
        paused.set()
        go.wait(60)
        return _train(c, progress)

    with in_background(lambda: run_dagger(cfg, workers=1, progress=False, train_fn=pausing), go):
        assert paused.wait(120), "the first run never reached round 1's training"
        before = {p.name: p.stat().st_mtime_ns for p in cfg.out.iterdir()}
        with pytest.raises(PihError, match="another pih dagger is writing"):
            run_dagger(cfg, workers=1, progress=False, train_fn=_train)
        assert {p.name: p.stat().st_mtime_ns for p in cfg.out.iterdir()} == before
    assert [r["round"] for r in json.loads((cfg.out / DAGGER_FILE).read_text())["rounds"]] == [0, 1]


def test_an_out_folder_that_is_not_a_dagger_run_keeps_its_files(dagger_run: DaggerConfig, tmp_path: Path) -> None:
    """``--out`` naming an existing folder pih dagger did not write (here one already holding a
    ``data_1.hdf5``) is refused in one line naming what it holds, before anything is written."""
    cfg = _one_short_round(dagger_run, tmp_path / "mine")
    cfg.out.mkdir()
    (cfg.out / "data_1.hdf5").write_bytes(b"someone else's file")
    with pytest.raises(PihError, match=r"is not a pih dagger folder \(no dagger.json; it holds data_1.hdf5\)"):
        run_dagger(cfg, workers=1, progress=False, train_fn=_train)
    assert sorted(p.name for p in cfg.out.iterdir()) == ["data_1.hdf5"]
    assert (cfg.out / "data_1.hdf5").read_bytes() == b"someone else's file"
