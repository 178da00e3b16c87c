"""``pih collect``: determinism across workers, crash safety and resume, refusals, one-line errors."""

from __future__ import annotations

import os
from dataclasses import asdict
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

import pih  # noqa: F401
from pih.cli import main
from pih.data.demos import collect, content_hash, open_demos
from pih.data.schema import SPLITS
from pih.data.shards import MANIFEST, locked, make_manifest, partial_dir, write_manifest
from pih.envs.peg_in_hole import EnvConfig
from pih.errors import PihError
from pih.expert import ExpertConfig
from test_demos import BAD, make_bad

EPISODES = 12
"""Long enough that a SIGKILL lands mid-collection (about 60 ms per episode), short for the suite."""


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted collection with one worker (episodes run in this process)."""
    out = tmp_path_factory.mktemp("ref") / "demos.hdf5"
    summary = collect(out, EPISODES, seed=3, workers=1, progress=False)
    assert summary.collected == EPISODES and summary.episodes == EPISODES
    return out


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_reference_is_complete(reference: Path) -> None:
    assert not partial_dir(reference).exists(), "shards are removed once the file is written"
    assert not list(reference.parent.glob(".tmp-*"))
    with open_demos(reference) as demos:
        assert demos.attrs["episodes"] == EPISODES and demos.attrs["seed"] == 3 and demos.attrs["hole"] == "fixed"
        assert len(demos.demos) == EPISODES
        full = [n for n in demos.demos if demos.outcome(n) == "full"]
        assert full == demos.demos, "seed 3: the expert fully inserts in all 12 episodes"
        masks = [demos.split(s) for s in SPLITS]
        assert sorted(sum(masks, []), key=lambda n: int(n[5:])) == full
        assert [len(m) for m in masks] == [7, 2, 3]  # 60/20/20 of 12, rounded


def test_same_content_whatever_the_workers(reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pih.data import workers

    pools: list[int] = []  # the two workers are a pool of processes, not this process (a mutation ran them inline)
    real_pool = workers._run_pool
    monkeypatch.setattr(workers, "_run_pool", lambda job, indices, n: pools.append(n) or real_pool(job, indices, n))
    summary = collect(tmp_path / "two.hdf5", EPISODES, seed=3, workers=2, progress=False)
    assert pools == [2]
    assert content_hash(summary.out) == content_hash(reference)
    assert summary.out.read_bytes() == reference.read_bytes(), "the same bytes, so the same dataset fingerprint"
    other_seed = collect(tmp_path / "seed4.hdf5", 2, seed=4, workers=1, progress=False)
    with open_demos(other_seed.out) as a, open_demos(reference) as b:
        assert a.episode("demo_0").seed != b.episode("demo_0").seed


def start_collect(out: Path, workers: int) -> subprocess.Popen:
    """``pih collect`` of the reference settings in a subprocess (its own process group, like a shell job)."""
    cmd = [sys.executable, "-m", "pih.cli", "collect", "--episodes", str(EPISODES), "--seed", "3", "--noise", "0",
           "--workers", str(workers), "--out", str(out), "--no-progress"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_default_sigint)


def _default_sigint() -> None:
    """Ctrl-C as a terminal's job has it: a suite started in the background of a non-interactive
    shell (``make test &``) runs with SIGINT ignored, which its children would inherit."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_for_shards(proc: subprocess.Popen, folder: Path, count: int) -> None:
    deadline = time.monotonic() + 60
    while len(list(folder.glob("episode_*.npz"))) < count and time.monotonic() < deadline:
        assert proc.poll() is None, f"collect ended early: {proc.stderr.read()}"
        time.sleep(0.005)


def test_resume_after_sigkill_equals_uninterrupted(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed.hdf5"
    folder = partial_dir(out)
    proc = start_collect(out, workers=1)
    wait_for_shards(proc, folder, 3)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = sorted(folder.glob("episode_*.npz"))
    assert 3 <= len(kept) < EPISODES and not out.exists(), "killed mid-collection"
    # a shard damaged on disk and half-written temporary files (of a shard, of the final file) are redone
    kept[1].write_bytes(kept[1].read_bytes()[:100])
    (folder / ".tmp-episode_000011.npz.x").write_bytes(b"partial")
    (tmp_path / ".tmp-killed.hdf5.y").write_bytes(b"partial")
    temporary = list(folder.glob(".tmp-*"))  # ours, and one the kill left if it hit a shard's write
    summary = collect(out, EPISODES, seed=3, workers=2, resume=True, progress=False)
    assert summary.reused == len(kept) - 1 and summary.discarded == 1 + len(temporary)
    assert summary.collected == EPISODES - summary.reused
    assert content_hash(out) == content_hash(reference) and out.read_bytes() == reference.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name], "no shards or temporary files left"


def test_ctrl_c_keeps_finished_episodes(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "interrupted.hdf5"
    proc = start_collect(out, workers=2)
    wait_for_shards(proc, partial_dir(out), 2)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends to the whole job
    assert proc.wait(timeout=30) == 130
    assert "rerun with --resume" in proc.stderr.read()
    kept = len(list(partial_dir(out).glob("episode_*.npz")))
    summary = collect(out, EPISODES, seed=3, workers=1, resume=True, progress=False)
    assert summary.reused == kept and content_hash(out) == content_hash(reference)


def test_two_collections_cannot_write_the_same_shards(tmp_path: Path) -> None:
    out = tmp_path / "demos.hdf5"
    with locked(partial_dir(out)):
        write_manifest(partial_dir(out), make_manifest({"episodes": 2, "seed": 0, "hole": "fixed",
                                                        "env_config": EnvConfig().to_dict(),
                                                        "expert_config": asdict(ExpertConfig())}))
        with pytest.raises(PihError, match="another pih collect is writing"):
            collect(out, 2, seed=0, workers=1, resume=True, progress=False)
    assert collect(out, 2, seed=0, workers=1, resume=True, progress=False).collected == 2


def test_resume_of_a_finished_file_changes_nothing(reference: Path) -> None:
    before = snapshot(reference.parent)
    summary = collect(reference, EPISODES, seed=3, workers=1, resume=True, progress=False)
    assert summary.collected == 0 and summary.episodes == EPISODES
    assert snapshot(reference.parent) == before


def test_numpy_integers_are_the_same_settings(reference: Path) -> None:
    """``collect(out, np.int64(n), seed=np.int64(s))`` (counts from a numpy loop) is the collection
    of the plain ints: the finished file's resume accepts them as its own settings, nothing changes."""
    import numpy as np

    before = snapshot(reference.parent)
    summary = collect(reference, np.int64(EPISODES), seed=np.int32(3), workers=np.int64(1), resume=True,
                      progress=False)
    assert summary.collected == 0 and summary.episodes == EPISODES
    assert snapshot(reference.parent) == before


def test_existing_output_is_refused_without_resume_or_force(reference: Path) -> None:
    before = snapshot(reference.parent)
    with pytest.raises(PihError, match="already exists.*--force"):
        collect(reference, EPISODES, seed=3, workers=1, progress=False)
    with pytest.raises(PihError, match="other seed"):
        collect(reference, EPISODES, seed=5, workers=1, resume=True, progress=False)
    assert snapshot(reference.parent) == before


def test_partial_run_is_refused_then_resumed_only_with_its_settings(tmp_path: Path) -> None:
    out = tmp_path / "demos.hdf5"
    collect(out, 2, seed=1, workers=1, progress=False)
    folder = partial_dir(out)
    out.rename(tmp_path / "kept.hdf5")
    folder.mkdir()
    write_manifest(folder, make_manifest({"episodes": 2, "seed": 1, "hole": "random", "env_config": {},
                                          "expert_config": {}}))
    before = snapshot(tmp_path)
    with pytest.raises(PihError, match="unfinished collection.*--resume"):
        collect(out, 2, seed=1, workers=1, progress=False)
    with pytest.raises(PihError, match="cannot resume .*hole.*'random'"):
        collect(out, 2, seed=1, workers=1, resume=True, progress=False)
    assert snapshot(tmp_path) == before


def test_force_replaces_output_and_partial_run(reference: Path, tmp_path: Path, ordinary_file_mode: int) -> None:
    out = tmp_path / "demos.hdf5"
    out.write_text("not a dataset")
    partial_dir(out).mkdir()
    (partial_dir(out) / MANIFEST).write_text("{}")
    summary = collect(out, EPISODES, seed=3, workers=1, force=True, progress=False)
    assert summary.episodes == EPISODES and content_hash(out) == content_hash(reference)
    assert not partial_dir(out).exists()
    assert (out.stat().st_mode & 0o777) == ordinary_file_mode, "the dataset gets ordinary permissions"


def test_failed_episodes_are_stored_but_not_in_masks(tmp_path: Path) -> None:
    pressing = ExpertConfig(press_depth=0.02)  # the servo pushes ~100 N into the platform: protective stop
    summary = collect(tmp_path / "abort.hdf5", 3, workers=1, expert_config=pressing, progress=False)
    assert summary.outcomes == {"full": 0, "partial": 0, "touch": 0, "force_abort": 3, "no_contact": 0}
    with open_demos(summary.out) as demos:
        outcomes = {n: demos.outcome(n) for n in demos.demos}
        assert len(outcomes) == 3 and sorted(outcomes.values()) == sorted(
            o for o, n in summary.outcomes.items() for _ in range(n))
        assert demos.attrs["expert_config"]["press_depth"] == 0.02
        in_masks = [n for s in SPLITS for n in demos.split(s)]
        assert sorted(in_masks) == sorted(n for n, o in outcomes.items() if o == "full")


@pytest.mark.parametrize("settings, message", [
    (dict(episodes=0), "episodes must be a positive integer"),
    (dict(episodes=-3), "episodes must be a positive integer"),
    (dict(hole="diagonal"), "unknown hole mode 'diagonal'"),
    (dict(workers=0), "workers must be an integer >= 1"),
    (dict(seed=-1), "seed must be an integer >= 0"),
    (dict(resume=True, force=True), "either --resume"),
])
def test_bad_settings_write_nothing(tmp_path: Path, settings: dict, message: str) -> None:
    kwargs = dict(out=tmp_path / "d" / "demos.hdf5", episodes=2, workers=1, progress=False) | settings
    with pytest.raises(PihError, match=message):
        collect(**kwargs)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ the CLI
def test_cli_collects_and_prints_a_summary(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Without options ``pih collect`` collects the recipe's DART demonstrations (pih.recipe: the
    library's collection with 0.3 mm noise, same content); ``--noise 0`` the paper's clean ones."""
    from pih import recipe
    from pih.data.noise import NoiseInjection

    out = tmp_path / "cli.hdf5"
    assert main(["collect", "--episodes", "3", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("3 episodes (full 3)") and "demos/min" in line and "kB/demo" in line
    with open_demos(out) as demos:
        assert len(demos.demos) == 3 and demos.attrs["noise"]["sigma"] == [float(recipe.NOISE_MM) / 1000] * 3
        assert all(demos.episode(n).executed_actions is not None for n in demos.demos)
    dart = collect(tmp_path / "dart.hdf5", 3, seed=0, workers=1, progress=False,
                   noise=NoiseInjection((float(recipe.NOISE_MM) / 1000,) * 3))
    assert content_hash(out) == content_hash(dart.out)
    clean = tmp_path / "clean.hdf5"
    assert main(["collect", "--episodes", "3", "--noise", "0", "--out", str(clean), "--workers", "1",
                 "--no-progress"]) == 0
    with open_demos(clean) as demos:
        assert not demos.attrs.get("noise") and all(demos.episode(n).executed_actions is None for n in demos.demos)
    assert content_hash(clean) == content_hash(collect(tmp_path / "lib.hdf5", 3, seed=0, workers=1,
                                                       progress=False).out)


def test_cli_collects_with_the_hole_randomised(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``pih collect --hole random`` to completion: a valid file whose episodes each have their own
    hole over the 200 mm workspace, the start 20 mm above it, and every outcome recorded."""
    import numpy as np

    out = tmp_path / "random.hdf5"
    assert main(["collect", "--episodes", "4", "--hole", "random", "--seed", "2", "--noise", "0", "--out", str(out),
                 "--workers", "1", "--no-progress"]) == 0
    assert capsys.readouterr().out.startswith("4 episodes (full 4)")
    with open_demos(out) as demos:
        assert demos.attrs["hole"] == "random" and demos.attrs["episodes"] == 4 and len(demos.demos) == 4
        episodes = [demos.episode(n) for n in demos.demos]
        assert sorted(n for s in SPLITS for n in demos.split(s)) == sorted(demos.demos)
    cfg = EnvConfig()
    holes = np.array([e.hole_position for e in episodes])
    assert len({tuple(h) for h in holes}) == 4, "each episode has its own hole"
    offsets = holes[:, :2] - cfg.scene.train_hole_xy
    assert np.abs(offsets).max() <= cfg.hole_workspace_half and np.abs(offsets).max() > 0.02
    np.testing.assert_array_equal(holes[:, 2], cfg.scene.platform_height)
    for e in episodes:
        assert e.outcome == "full" and np.isfinite(e.peak_force) and 0 < e.peak_force < 50.0
        start = e.ee[0].astype(float) - e.hole_position
        assert np.abs(start[:2]).max() <= cfg.start_half_size and start[2] == pytest.approx(cfg.start_height, abs=1e-3)
        assert np.abs(e.ee[-1][:2] - e.hole_position[:2]).max() < 0.001, "it ends in its own hole"


def test_cli_defaults_are_the_ones_its_help_states(cli_help: dict) -> None:
    """``pih collect`` without options: 1000 episodes (the paper's) into data/demos.hdf5, hole fixed, the
    scripted expert, ideal conditions, every episode and step noisy ("default 1"), as its help says (catches
    a default changed without its help)."""
    from pih.cli import build_parser
    from pih.data.noise import NoiseInjection

    args = build_parser().parse_args(["collect"])
    assert (args.episodes, args.out, args.hole, args.expert, args.conditions) == \
        (1000, Path("data/demos.hdf5"), "fixed", "scripted", "ideal")
    noise = NoiseInjection.from_cli(args.noise)
    assert (noise.episodes, noise.steps) == (1, 1) and (args.noise_episodes, args.noise_steps) == (None, None)
    help_ = cli_help["collect"]
    assert f"(default {args.episodes}," in help_["episodes"] and f"(default {args.out})" in help_["out"]
    assert "fixed (training location, default)" in help_["hole"] and "demonstrator (default)" in help_["expert"]
    assert "(default 1)" in help_["noise_episodes"] and "(default 1)" in help_["noise_steps"]


@pytest.mark.parametrize("kind", sorted(BAD))
@pytest.mark.parametrize("flag", [[], ["--resume"]])
def test_cli_refuses_bad_existing_file_in_one_line(kind: str, flag: list[str], reference: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    path = make_bad(kind, reference, tmp_path)
    before = snapshot(tmp_path)
    status = main(["collect", "--episodes", "2", "--out", str(path), "--workers", "1", "--no-progress", *flag])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert BAD[kind] in err and "--force" in err
    assert snapshot(tmp_path) == before, "the bad file is neither modified nor replaced"


@pytest.mark.parametrize("args, message", [
    (["--episodes", "0"], "episodes must be a positive integer"),
    (["--hole", "diagonal"], "unknown hole mode"),
    (["--workers", "0"], "workers must be"),
])
def test_cli_bad_settings_exit_2(args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    status = main(["collect", "--out", str(tmp_path / "x.hdf5"), *args])
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("field, value", [
    ("format_version", -1), ("episodes", 3), ("seed", 2), ("hole", "random"),
    ("env_config", dict(EnvConfig().to_dict(), max_step=0.001)),
    ("expert_config", dict(asdict(ExpertConfig()), press_depth=0.02)),
    ("noise", {"sigma": [0.0003] * 3}), ("mujoco_version", "0.0.1"), ("pih_version", "0.0.1"),
])
def test_a_resume_is_refused_when_any_one_setting_differs(field: str, value: object, tmp_path: Path) -> None:
    """A shard folder whose manifest differs from this run's in one setting alone (every one that decides what
    the episodes are) is refused on --resume, naming it, and left as it was. Catches a field dropped from
    ``SETTINGS``: its shards would be merged with episodes simulated under other settings."""
    out = tmp_path / "demos.hdf5"
    run = make_manifest({"episodes": 2, "seed": 1, "hole": "fixed", "env_config": EnvConfig().to_dict(),
                         "expert_config": asdict(ExpertConfig()), "noise": None})
    assert field in run
    write_manifest(partial_dir(out), run | {field: value})
    before = snapshot(tmp_path)
    with pytest.raises(PihError, match=f"cannot resume .*its {field} differ"):
        collect(out, 2, seed=1, workers=1, resume=True, progress=False)
    assert snapshot(tmp_path) == before
