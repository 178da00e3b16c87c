"""``pih export-dataset`` / ``pih import-dataset --format lerobot``: the LeRobotDataset v3.0 layout.

The export is read back here with pyarrow and PyAV only (no pih reader): its files, info.json,
every low-dimensional value (exact), every frame (lossless: per-pixel error 0), every index and
timestamp, the statistics and the episodes metadata. Importing it gives back the demonstration
file it came from (same content hash), also when the episodes spread over several files and
chunks. The importer is also tested on a dataset built here with pyarrow and PyAV directly (two
video files, one lossy with B-frames and a long GOP), and on bad input through :func:`pih.cli.main`.

The source is the session's real collection (tests/conftest.py) with ``demo_9`` marked as a
failed demo and taken out of its mask, so the export has a demo in no split.
"""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path

import av
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pih.cli import main
from pih.data.hdf5 import content_hash, open_demos
from pih.data.schema import SPLITS, demo_index
from pih.data.splits import split_demos

FPS = 20
TASK = "insert the peg into the hole"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
WRIST = "observation.images.wrist"
VIDEO_COLUMNS = [f"videos/{WRIST}/{f}" for f in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
FAILED = "demo_9"


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def demos(real_demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real demos with demo_9 turned into a failed demo (outcome force_abort, in no mask)."""
    path = tmp_path_factory.mktemp("lerobot-demos") / "demos.hdf5"
    shutil.copyfile(real_demos, path)
    path.chmod(0o644)
    with h5py.File(path, "a") as f:
        f[f"data/{FAILED}"].attrs["outcome"] = "force_abort"
        for split in SPLITS:
            names = [n for n in f[f"mask/{split}"][()] if n.decode() != FAILED]
            del f[f"mask/{split}"]
            f.create_dataset(f"mask/{split}", data=np.array(names, dtype="S16"), shape=(len(names),))
    return path


@pytest.fixture(scope="module")
def exported(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lerobot-export") / "ds"
    assert main(["export-dataset", "--data", str(demos), "--format", "lerobot", "--out", str(out),
                 "--repo-id", "pih/test-demos", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def source(demos: Path) -> dict:
    """What the export must hold: every demo's arrays and attributes, and the masks."""
    with open_demos(demos) as d:
        masks = {s: d.split(s) for s in SPLITS}
        return {"episodes": {n: d.episode(n) for n in d.demos}, "masks": masks,
                "order": [n for s in SPLITS for n in masks[s]] + [FAILED]}


def _info(root: Path) -> dict:
    return json.loads((root / "meta/info.json").read_text())


def _episodes(root: Path) -> list[dict]:
    return pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()


def _data(root: Path) -> pa.Table:
    return pa.concat_tables(pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet")))


def _decode(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame (N, H, W, 3) of a video in presentation order and its time (N,) s."""
    with av.open(str(path)) as container:
        frames = [(f.time, f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
    frames.sort(key=lambda f: f[0])
    return np.array([t for t, _ in frames]), np.stack([im for _, im in frames])


def _matrix(table: pa.Table, key: str) -> np.ndarray:
    return np.stack(table[key].to_numpy(zero_copy_only=False))


# ------------------------------------------------------------------ the export, read back
def test_export_writes_the_v3_layout_and_info(exported: Path, source: dict) -> None:
    files = sorted(str(p.relative_to(exported)) for p in exported.rglob("*") if p.is_file())
    assert files == ["README.md", "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet",
                     f"videos/{WRIST}/chunk-000/file-000.mp4"]
    info = _info(exported)
    sizes = {s: len(source["masks"][s]) for s in SPLITS}
    frames = sum(e.num_samples for e in source["episodes"].values())
    assert {k: info[k] for k in ("codebase_version", "fps", "total_episodes", "total_frames", "total_tasks",
                                 "chunks_size", "data_path", "video_path")} == {
        "codebase_version": "v3.0", "fps": FPS, "total_episodes": 10, "total_frames": frames, "total_tasks": 1,
        "chunks_size": 1000, "data_path": DATA_PATH, "video_path": VIDEO_PATH}
    assert sum(sizes.values()) == 9
    a, b = sizes["train"], sizes["train"] + sizes["valid"]
    assert info["splits"] == {"train": f"0:{a}", "valid": f"{a}:{b}", "test": f"{b}:9"}
    features = info["features"]
    assert list(features) == ["observation.state", "observation.force", WRIST, "action", "phase", "next.reward",
                              "next.done", "timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert features["observation.state"] == {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]}
    assert features["observation.force"] == {"dtype": "float32", "shape": [6],
                                             "names": ["fx", "fy", "fz", "tx", "ty", "tz"]}
    assert features["action"] == {"dtype": "float32", "shape": [3], "names": ["dx", "dy", "dz"]}
    assert features["phase"] == {"dtype": "int64", "shape": [1], "names": None}
    assert features["next.done"] == {"dtype": "bool", "shape": [1], "names": None}
    assert features["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    assert features[WRIST] == {"dtype": "video", "shape": [60, 60, 3], "names": ["height", "width", "channels"],
                               "info": {"video.height": 60, "video.width": 60, "video.codec": "h264",
                                        "video.pix_fmt": "gbrp", "video.is_depth_map": False, "video.fps": FPS,
                                        "video.channels": 3, "has_audio": False}}
    assert info["pih"]["repo_id"] == "pih/test-demos"
    assert info["pih"]["phase_names"] == ["approach", "align", "insert"]
    assert info["pih"]["source"]["attrs"]["pih_format"] == "pih-demos"


def test_episodes_are_ordered_by_split_with_outcome_split_and_tasks(exported: Path, source: dict) -> None:
    rows = _episodes(exported)
    assert [r["episode_index"] for r in rows] == list(range(10))
    assert [r["pih/demo"] for r in rows] == source["order"]
    split_of = {n: s for s, names in source["masks"].items() for n in names}
    assert [r["split"] for r in rows] == [split_of.get(n) for n in source["order"]]
    assert rows[-1]["split"] is None and rows[-1]["outcome"] == "force_abort"
    assert [r["outcome"] for r in rows[:-1]] == ["full"] * 9
    for row in rows:
        episode = source["episodes"][row["pih/demo"]]
        assert row["tasks"] == [TASK]
        assert row["pih/seed"] == episode.seed
        assert row["pih/hole_position"] == episode.hole_position.tolist()
        assert row["pih/peak_force"] == episode.peak_force
        assert (row["meta/episodes/chunk_index"], row["meta/episodes/file_index"]) == (0, 0)
    tasks = pq.read_table(exported / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "__index_level_0__": [TASK]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]


def test_every_low_dim_value_index_and_timestamp_is_exact(exported: Path, source: dict) -> None:
    data, rows = _data(exported), _episodes(exported)
    assert data["index"].to_pylist() == list(range(len(data)))
    end = 0
    for e, row in enumerate(rows):
        episode = source["episodes"][row["pih/demo"]]
        t = episode.num_samples
        assert (row["dataset_from_index"], row["dataset_to_index"], row["length"]) == (end, end + t, t)
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        frames = data.slice(end, t)
        for key, expected in (("observation.state", episode.ee), ("observation.force", episode.ft),
                              ("action", episode.actions)):
            values = _matrix(frames, key)
            assert values.dtype == np.float32 and np.array_equal(values, expected), (e, key)
        assert np.array_equal(frames["phase"].to_numpy(), episode.phase)
        assert np.array_equal(frames["next.reward"].to_numpy(), episode.rewards)
        assert frames["next.done"].to_pylist() == episode.dones.astype(bool).tolist()
        assert frames["episode_index"].to_pylist() == [e] * t
        assert frames["frame_index"].to_pylist() == list(range(t))
        assert frames["task_index"].to_pylist() == [0] * t
        assert frames["timestamp"].type == pa.float32()
        assert np.array_equal(frames["timestamp"].to_numpy(), (np.arange(t) / FPS).astype(np.float32))
        assert row[VIDEO_COLUMNS[0]] == 0 and row[VIDEO_COLUMNS[1]] == 0
        assert row[VIDEO_COLUMNS[2]] == pytest.approx(end / FPS, abs=1e-12)
        assert row[VIDEO_COLUMNS[3]] == pytest.approx((end + t) / FPS, abs=1e-12)
        end += t
    assert end == len(data) == _info(exported)["total_frames"]


def test_every_frame_is_lossless(exported: Path, source: dict) -> None:
    """Decoded by PyAV alone: per-pixel error 0 (the bound pih.data.lerobot.video states), frame
    ``k`` of the file at ``k / fps`` s, and each episode's frames inside its [from, to) timestamps."""
    from pih.data.lerobot.video import MAX_PIXEL_ERROR

    times, frames = _decode(exported / VIDEO_PATH.format(video_key=WRIST, chunk_index=0, file_index=0))
    assert len(frames) == _info(exported)["total_frames"]
    assert np.allclose(times, np.arange(len(times)) / FPS, atol=1e-4, rtol=0)
    worst = 0
    for row in _episodes(exported):
        inside = (times >= row[VIDEO_COLUMNS[2]] - 1e-4) & (times < row[VIDEO_COLUMNS[3]] - 1e-4)
        expected = source["episodes"][row["pih/demo"]].image
        assert inside.sum() == len(expected)
        worst = max(worst, int(np.abs(frames[inside].astype(int) - expected).max()))
    assert worst == MAX_PIXEL_ERROR == 0


def test_every_second_frame_is_a_keyframe(exported: Path) -> None:
    """The README's video: H.264 with a keyframe every 2 frames, as LeRobot writes (what its
    random-access decoders seek to; x264 adds one where an episode cuts to the next and counts on
    from there); a file written with the encoder's default GOP or any longer one fails."""
    path = exported / VIDEO_PATH.format(video_key=WRIST, chunk_index=0, file_index=0)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        packets = sorted((p.pts, p.is_keyframe) for p in container.demux(stream) if p.pts is not None)
    assert len(packets) == _info(exported)["total_frames"]
    keys = [i for i, (_, key) in enumerate(packets) if key]
    assert keys[0] == 0 and np.diff(keys + [len(packets)]).max() <= 2, keys


def test_stats_are_the_statistics_of_every_frame(exported: Path, source: dict) -> None:
    stats = json.loads((exported / "meta/stats.json").read_text())
    assert set(stats) == set(_info(exported)["features"])
    episodes = [source["episodes"][n] for n in source["order"]]
    ft = np.concatenate([e.ft for e in episodes]).astype(np.float64)
    quantiles = {"q01": 0.01, "q10": 0.1, "q50": 0.5, "q90": 0.9, "q99": 0.99}
    expected = {"min": ft.min(0), "max": ft.max(0), "mean": ft.mean(0), "std": ft.std(0),
                **{k: np.quantile(ft, q, axis=0) for k, q in quantiles.items()}}
    assert set(stats["observation.force"]) == set(expected) | {"count"}
    assert stats["observation.force"]["count"] == [len(ft)]
    for key, value in expected.items():
        np.testing.assert_allclose(stats["observation.force"][key], value, rtol=1e-12, atol=1e-15, err_msg=key)
    levels = np.concatenate([e.image for e in episodes]).reshape(-1, 3).astype(np.int64)
    pixels = levels / 255
    image = stats[WRIST]
    assert np.array(image["mean"]).shape == (3, 1, 1) and image["count"] == [len(ft)]
    np.testing.assert_allclose(np.array(image["mean"]).ravel(), levels.sum(0) / len(levels) / 255, rtol=1e-15)
    np.testing.assert_allclose(np.array(image["std"]).ravel(), pixels.std(0), rtol=1e-9)
    np.testing.assert_allclose(np.array(image["min"]).ravel(), pixels.min(0), rtol=0)
    for key, q in quantiles.items():
        np.testing.assert_allclose(np.array(image[key]).ravel(), np.quantile(pixels, q, axis=0), rtol=1e-12,
                                   err_msg=key)
    first = _episodes(exported)[0]
    ee = source["episodes"][first["pih/demo"]].ee.astype(np.float64)
    np.testing.assert_array_equal(first["stats/observation.state/max"], ee.max(0))
    assert first["stats/observation.state/count"] == [len(ee)]


def test_import_gives_back_the_exported_file(exported: Path, demos: Path, tmp_path: Path) -> None:
    out = tmp_path / "back.hdf5"
    assert main(["import-dataset", "--format", "lerobot", "--data", str(exported), "--out", str(out),
                 "--no-progress"]) == 0
    assert content_hash(out) == content_hash(demos)
    with open_demos(out) as back, open_demos(demos) as original:
        assert {s: back.split(s) for s in SPLITS} == {s: original.split(s) for s in SPLITS}
        assert back.outcome(FAILED) == "force_abort"
        for key, value in original.episode(FAILED).arrays().items():
            assert np.array_equal(back.array(FAILED, key), value), key
        assert json.loads(back.attrs["imported_from"])["path"] == str(exported.resolve())


def test_a_merge_of_pih_exports_imports_each_episode_named_by_its_index(exported: Path, source: dict,
                                                                        tmp_path: Path, capsys) -> None:
    """LeRobot's ``aggregate_datasets`` keeps each part's ``pih/demo`` column, so a merge of two pih
    exports names ``demo_0`` twice (here: episode 3 named like episode 0). The import names every
    demo ``demo_<episode_index>``, each holding that episode's own arrays and split, and its summary
    line says so; a name that is not pih's ``demo_<N>`` is still refused (one line, exit 2)."""
    root = tmp_path / "merged"
    shutil.copytree(exported, root)
    rows = _episodes(root)
    _rewrite(root / EPISODES, _set("pih/demo", rows[0]["pih/demo"], episode=3))
    out = tmp_path / "merged.hdf5"
    capsys.readouterr()
    assert main(["import-dataset", "--format", "lerobot", "--data", str(root), "--out", str(out), "--no-progress"]) == 0
    assert "demos named demo_<episode_index> (pih/demo repeats" in capsys.readouterr().out
    with open_demos(out) as back:
        assert sorted(back.demos, key=lambda n: int(n.split("_")[1])) == [f"demo_{i}" for i in range(len(rows))]
        for row in rows:
            original, name = source["episodes"][row["pih/demo"]], f"demo_{row['episode_index']}"
            assert np.array_equal(back.array(name, "ee"), original.ee) and back.outcome(name) == original.outcome
            assert row["split"] is None or name in back.split(row["split"])
    _rewrite(root / EPISODES, _set("pih/demo", "trial_3", episode=2))
    assert main(["import-dataset", "--format", "lerobot", "--data", str(root), "--out", str(tmp_path / "bad.hdf5"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "episode 2 has a bad pih/demo 'trial_3' (pih's are demo_<N>)" in err[0], err


def test_a_noise_injected_collection_keeps_its_executed_actions(tmp_path: Path) -> None:
    """A DART collection (``pih collect``'s default) exports its executed actions as their own
    feature beside the clean labels (exactly, frame by frame; an episode the noise left alone
    executed its labels), and importing it gives back the same file, noise settings included."""
    from pih.data.demos import collect
    from pih.data.noise import NoiseInjection

    src = tmp_path / "dart.hdf5"
    collect(src, 4, seed=1, workers=1, progress=False, noise=NoiseInjection((3e-4,) * 3, episodes=0.5))
    out = tmp_path / "ds"
    assert main(["export-dataset", "--data", str(src), "--format", "lerobot", "--out", str(out), "--no-progress"]) == 0
    assert _info(out)["pih"]["repo_id"] == "local/ds"  # without --repo-id: local/<out name>, as the README loads it
    assert "# local/ds" in (out / "README.md").read_text().splitlines()  # the dataset card's title
    feature = _info(out)["features"]["executed_action"]
    assert feature == {"dtype": "float32", "shape": [3], "names": ["dx", "dy", "dz"]}
    assert list(_info(out)["features"]).index("executed_action") == list(_info(out)["features"]).index("action") + 1
    data, end, noisy = _data(out), 0, 0
    with open_demos(src) as d:
        for row in _episodes(out):
            episode = d.episode(row["pih/demo"])
            frames = data.slice(end, episode.num_samples)
            ran = episode.executed_actions if episode.executed_actions is not None else episode.actions
            assert np.array_equal(_matrix(frames, "executed_action"), ran)
            assert np.array_equal(_matrix(frames, "action"), episode.actions)
            noisy += episode.executed_actions is not None
            end += episode.num_samples
    assert 0 < noisy < 4  # both kinds of episode were checked
    back = tmp_path / "back.hdf5"
    assert main(["import-dataset", "--format", "lerobot", "--data", str(out), "--out", str(back), "--no-progress"]) == 0
    assert content_hash(back) == content_hash(src)
    with open_demos(back) as b, open_demos(src) as original:
        assert b.attrs["noise"] == original.attrs["noise"]
        for name in original.demos:
            x, y = b.episode(name).executed_actions, original.episode(name).executed_actions
            assert (x is None and y is None) or np.array_equal(x, y), name


def test_executed_actions_without_noise_settings_are_kept(demos: Path, tmp_path: Path) -> None:
    """A file whose episodes hold executed actions but whose root has no ``noise`` settings (a
    DAgger aggregate of clean demonstrations: the rollouts' executed actions beside the expert's
    labels) exports them as ``executed_action`` and imports back to the same file."""
    src = tmp_path / "aggregate.hdf5"
    shutil.copyfile(demos, src)
    with h5py.File(src, "a") as f:
        assert "noise" not in f.attrs
        actions = f["data/demo_3/actions"][()]
        f.create_dataset("data/demo_3/executed_actions", data=actions + np.float32(1e-4))
    out = tmp_path / "ds"
    assert main(["export-dataset", "--data", str(src), "--format", "lerobot", "--out", str(out), "--no-progress"]) == 0
    assert "executed_action" in _info(out)["features"]
    row = next(r for r in _episodes(out) if r["pih/demo"] == "demo_3")
    frames = _data(out).slice(row["dataset_from_index"], len(actions))
    assert np.array_equal(_matrix(frames, "executed_action"), actions + np.float32(1e-4))
    back = tmp_path / "back.hdf5"
    assert main(["import-dataset", "--format", "lerobot", "--data", str(out), "--out", str(back), "--no-progress"]) == 0
    assert content_hash(back) == content_hash(src)


def test_the_imported_episode_count_is_the_datasets_own(exported: Path, tmp_path: Path) -> None:
    """The root attribute ``episodes`` counts the episodes the import wrote, not the count pih's
    export recorded in info.json (LeRobot appends episodes to a dataset and keeps that block)."""
    ds = tmp_path / "ds"
    shutil.copytree(exported, ds)
    info = _info(ds)
    recorded = info["pih"]["source"]["attrs"]["episodes"]
    info["pih"]["source"]["attrs"]["episodes"] = recorded + 5
    (ds / "meta" / "info.json").write_text(json.dumps(info))
    back = tmp_path / "back.hdf5"
    assert main(["import-dataset", "--format", "lerobot", "--data", str(ds), "--out", str(back), "--no-progress"]) == 0
    with open_demos(back) as d:
        assert d.attrs["episodes"] == len(d.demos) == recorded


def test_episodes_spread_over_files_and_chunks_round_trip(demos: Path, tmp_path: Path) -> None:
    """With tiny file limits every episode gets a file of its own, four files to a chunk."""
    from pih.data.lerobot.reader import import_lerobot
    from pih.data.lerobot.writer import FileLimits, export_lerobot

    out = tmp_path / "ds"
    summary = export_lerobot(demos, out, limits=FileLimits(data_mb=1e-9, video_mb=1e-9, chunks_size=4), progress=False)
    assert (summary.data_files, summary.video_files) == (10, 10)
    places = [divmod(e, 4) for e in range(10)]
    assert sorted(str(p.relative_to(out)) for p in (out / "data").rglob("*.parquet")) == [
        DATA_PATH.format(chunk_index=c, file_index=f) for c, f in places]
    assert len(list((out / "videos" / WRIST).glob("chunk-*/file-*.mp4"))) == 10
    for e, row in enumerate(_episodes(out)):
        assert (row["data/chunk_index"], row["data/file_index"]) == places[e]
        assert (row[VIDEO_COLUMNS[0]], row[VIDEO_COLUMNS[1]], row[VIDEO_COLUMNS[2]]) == (*places[e], 0.0)
        assert row[VIDEO_COLUMNS[3]] == pytest.approx(row["length"] / FPS, abs=1e-12)
        frames = pq.read_table(out / DATA_PATH.format(chunk_index=places[e][0], file_index=places[e][1]))
        assert frames["index"].to_pylist() == list(range(row["dataset_from_index"], row["dataset_to_index"]))
    back = tmp_path / "back.hdf5"
    import_lerobot(out, back, progress=False)
    assert content_hash(back) == content_hash(demos)


def _file_of_each(sizes: list[int], limit: int) -> list[int]:
    """File number of each episode under the documented rule: a new file starts before an episode
    once the current one holds ``limit`` bytes (so a file exceeds it by at most one episode)."""
    number, held, out = -1, limit, []
    for size in sizes:
        if held >= limit:
            number, held = number + 1, 0
        out.append(number)
        held += size
    return out


def _clip_bytes(exported: Path, rows: list[dict]) -> list[int]:
    """Encoded bytes of each episode's frames in the one-file export (its packets by presentation time)."""
    with av.open(str(exported / VIDEO_PATH.format(video_key=WRIST, chunk_index=0, file_index=0))) as container:
        packets = [(float(p.pts * p.time_base), p.size) for p in container.demux(video=0) if p.pts is not None]
    return [sum(size for time, size in packets if row[VIDEO_COLUMNS[2]] - 1e-4 <= time < row[VIDEO_COLUMNS[3]] - 1e-4)
            for row in rows]


def test_a_data_file_ends_exactly_at_its_limit_and_chunks_hold_chunks_size_files(demos: Path, exported: Path,
                                                                                 source: dict, tmp_path: Path) -> None:
    """Several episodes to a file, two files to a chunk. A data file's size is its Arrow bytes: by
    hand 96 a frame (12 float32 values, phase, four int64 indices, reward, timestamp) plus the packed
    done bits. At a limit of episodes 0 and 1 together, episode 2 starts file 1 (``>`` for ``>=``
    keeps it in file 0; so does counting only the last episode's bytes); one byte more and it joins
    file 0 (catches MB read as 10^6 bytes). info.json names the limits; every frame is where its
    episode row says, and the import gives the demonstration file back."""
    from pih.data.lerobot.reader import import_lerobot
    from pih.data.lerobot.writer import MB, FileLimits, export_lerobot

    lengths = [source["episodes"][row["pih/demo"]].num_samples for row in _episodes(exported)]
    sizes = [t * (4 * (3 + 6 + 3) + 8 + 4 + 4 + 8 * 4) + -(-t // 8) for t in lengths]
    for limit, episode_2 in ((sizes[0] + sizes[1], 1), (sizes[0] + sizes[1] + 1, 0)):
        out = tmp_path / f"ds-{limit}"
        export_lerobot(demos, out, limits=FileLimits(data_mb=limit / MB, chunks_size=2), progress=False)
        numbers, rows = _file_of_each(sizes, limit), _episodes(out)
        assert numbers[:3] == [0, 0, episode_2] and len(set(numbers)) > 2  # a second chunk too
        assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [divmod(n, 2) for n in numbers]
        assert sorted(str(p.relative_to(out)) for p in (out / "data").rglob("*.parquet")) == [
            DATA_PATH.format(chunk_index=c, file_index=f) for c, f in sorted({divmod(n, 2) for n in numbers})]
        for number in set(numbers):
            frames = pq.read_table(out / DATA_PATH.format(chunk_index=number // 2, file_index=number % 2))
            assert frames["index"].to_pylist() == [i for r, n in zip(rows, numbers) if n == number
                                                   for i in range(r["dataset_from_index"], r["dataset_to_index"])]
        info = _info(out)
        assert (info["chunks_size"], info["data_files_size_in_mb"]) == (2, limit / MB)
    import_lerobot(out, tmp_path / "back.hdf5", progress=False)
    assert content_hash(tmp_path / "back.hdf5") == content_hash(demos)


def test_a_video_file_takes_episodes_until_it_holds_its_limit(demos: Path, exported: Path, tmp_path: Path) -> None:
    """A video limit of about 2.5 episodes' encoded bytes (read from the one-file export): episodes
    0-2 back to back in file 0, then 3 and 4 back to back in file 1 (a byte count not reset at a new
    file leaves every later episode in a file of its own); the encoder's lag of a frame or two
    cannot move these boundaries. info.json names the limit; the import gives the file back."""
    from pih.data.lerobot.reader import import_lerobot
    from pih.data.lerobot.writer import MB, FileLimits, export_lerobot

    clips = _clip_bytes(exported, _episodes(exported))
    limit = clips[0] + clips[1] + clips[2] // 2
    assert max(clips) < limit * 0.7  # one episode alone never fills a file
    out = tmp_path / "ds"
    export_lerobot(demos, out, limits=FileLimits(video_mb=limit / MB), progress=False)
    rows = _episodes(out)
    starts = [0, rows[0]["length"], rows[0]["length"] + rows[1]["length"], 0, rows[3]["length"]]
    assert [(r[VIDEO_COLUMNS[0]], r[VIDEO_COLUMNS[1]]) for r in rows[:5]] == [(0, 0)] * 3 + [(0, 1)] * 2
    assert [r[VIDEO_COLUMNS[2]] for r in rows[:5]] == pytest.approx([s / FPS for s in starts], abs=1e-12)
    assert _info(out)["video_files_size_in_mb"] == limit / MB
    import_lerobot(out, tmp_path / "back.hdf5", progress=False)
    assert content_hash(tmp_path / "back.hdf5") == content_hash(demos)


# ------------------------------------------------------------------ a dataset pih did not write
LENGTHS = (4, 6, 5, 3, 7)
SIZE = 32
FILES = ((0, 1, 2), (3, 4))
"""Episodes per video file: file-000 lossless, file-001 lossy H.264 with B-frames and one keyframe."""


def _foreign(root: Path, fps: int = FPS) -> dict:
    """A LeRobotDataset v3.0 written here with pyarrow and PyAV as LeRobot lays it out (no phase,
    outcome, split or pih columns; an extra feature pih ignores); returns what it holds."""
    rng = np.random.default_rng(7)
    t = sum(LENGTHS)
    values = {"observation.state": rng.normal(size=(t, 3)).astype(np.float32),
              "observation.force": rng.normal(size=(t, 6)).astype(np.float32),
              "action": rng.normal(size=(t, 3)).astype(np.float32) * 1e-3,
              "observation.velocity": rng.normal(size=(t, 2)).astype(np.float32)}
    images = rng.integers(0, 256, size=(t, SIZE, SIZE, 3), dtype=np.uint8)
    starts = np.concatenate([[0], np.cumsum(LENGTHS)])
    episode = np.repeat(np.arange(len(LENGTHS)), LENGTHS)
    frame = np.concatenate([np.arange(n) for n in LENGTHS])
    columns = {k: pa.FixedSizeListArray.from_arrays(pa.array(v.ravel()), v.shape[1]) for k, v in values.items()}
    columns |= {"timestamp": pa.array((frame / fps).astype(np.float32)), "frame_index": pa.array(frame),
                "episode_index": pa.array(episode), "index": pa.array(np.arange(t)),
                "task_index": pa.array(np.zeros(t, dtype=np.int64))}
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(columns), root / "data/chunk-000/file-000.parquet")
    decoded = []
    video_rows = []
    for file, members in enumerate(FILES):
        path = root / VIDEO_PATH.format(video_key=WRIST, chunk_index=0, file_index=file)
        rows = np.concatenate([np.arange(starts[e], starts[e + 1]) for e in members])
        _encode(path, images[rows], fps, lossless=file == 0)
        decoded.append(_decode(path)[1])
        offset = 0
        for e in members:
            video_rows.append({VIDEO_COLUMNS[0]: 0, VIDEO_COLUMNS[1]: file, VIDEO_COLUMNS[2]: offset / fps,
                               VIDEO_COLUMNS[3]: (offset + LENGTHS[e]) / fps})
            offset += LENGTHS[e]
    meta = [{"episode_index": e, "tasks": ["pick"], "length": n, "data/chunk_index": 0, "data/file_index": 0,
             "dataset_from_index": int(starts[e]), "dataset_to_index": int(starts[e + 1]), **video_rows[e],
             "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0} for e, n in enumerate(LENGTHS)]
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(meta), root / "meta/episodes/chunk-000/file-000.parquet")
    vector = {k: {"dtype": "float32", "shape": [v.shape[1]], "names": None} for k, v in values.items()}
    info = {"codebase_version": "v3.0", "robot_type": "so100", "total_episodes": len(LENGTHS), "total_frames": t,
            "total_tasks": 1, "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(LENGTHS)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": {**vector, WRIST: {"dtype": "video", "shape": [SIZE, SIZE, 3],
                                           "names": ["height", "width", "channels"], "info": {}},
                         **{k: {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
                            for k in columns if k not in vector}}}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return {"values": values, "images": images, "decoded": np.concatenate(decoded), "starts": starts}


def _encode(path: Path, frames: np.ndarray, fps: int, lossless: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", format="mp4") as container:
        if lossless:
            stream = container.add_stream("libx264rgb", rate=fps, options={"qp": "0"})
            stream.pix_fmt = "rgb24"
        else:
            stream = container.add_stream("libx264", rate=fps, options={"crf": "23", "bf": "2"})
            stream.pix_fmt = "yuv420p"
        stream.width = stream.height = SIZE
        for k, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = k, Fraction(1, fps)
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("foreign") / "ds"
    return root, _foreign(root)


def test_import_reads_a_dataset_built_without_pih(foreign: tuple[Path, dict], tmp_path: Path) -> None:
    root, built = foreign
    out = tmp_path / "demos.hdf5"
    assert main(["import-dataset", "--format", "lerobot", "--data", str(root), "--out", str(out), "--seed", "3",
                 "--no-progress"]) == 0
    names = [f"demo_{e}" for e in range(len(LENGTHS))]
    with open_demos(out) as demos:
        assert demos.demos == names
        assert demos.env_config.scene.image_size == SIZE
        assert demos.attrs["hole"] == "unknown" and demos.attrs["seed"] == 3
        assert {s: demos.split(s) for s in SPLITS} == split_demos(names, 3)
        for e, name in enumerate(names):
            rows = slice(built["starts"][e], built["starts"][e + 1])
            episode = demos.episode(name)
            assert np.array_equal(episode.ee, built["values"]["observation.state"][rows])
            assert np.array_equal(episode.ft, built["values"]["observation.force"][rows])
            assert np.array_equal(episode.actions, built["values"]["action"][rows])
            assert np.array_equal(episode.image, built["decoded"][rows]), e  # the frames PyAV decodes, in order
            if e in FILES[0]:
                assert np.array_equal(episode.image, built["images"][rows])  # lossless file: the source frames
            assert episode.outcome == "full" and episode.seed == -1 and np.isnan(episode.hole_position).all()
            assert episode.phase.tolist() == [0] * LENGTHS[e] and episode.rewards.tolist() == [0.0] * LENGTHS[e]
            assert episode.dones.tolist() == [0] * (LENGTHS[e] - 1) + [1]


def test_import_reads_episodes_metadata_spread_over_files_and_chunks(foreign: tuple[Path, dict],
                                                                    tmp_path: Path) -> None:
    """LeRobot 0.4 starts a new ``meta/episodes/chunk-*/file-*.parquet`` once one holds its size
    limit and when it resumes recording (lerobot/datasets/lerobot_dataset.py,
    ``_save_episode_metadata``), and reads them all (``load_nested_dataset``: every ``*/*.parquet``
    in path order). Split over three files in two chunks, the same rows import as the one file does."""
    root = tmp_path / "ds"
    shutil.copytree(foreign[0], root)
    rows = _episodes(root)
    (root / EPISODES).unlink()
    for (chunk, file), members in {(0, 0): rows[:2], (0, 1): rows[2:3], (1, 0): rows[3:]}.items():
        path = root / f"meta/episodes/chunk-{chunk:03d}/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        placed = [r | {"meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file} for r in members]
        pq.write_table(pa.Table.from_pylist(placed), path)
    spread, whole = tmp_path / "spread.hdf5", tmp_path / "whole.hdf5"
    for data, out in ((root, spread), (foreign[0], whole)):
        assert main(["import-dataset", "--format", "lerobot", "--data", str(data), "--out", str(out),
                     "--no-progress"]) == 0
    with open_demos(spread) as demos:
        assert [demos.episode(n).num_samples for n in demos.demos] == list(LENGTHS)
    assert content_hash(spread) == content_hash(whole)


# ------------------------------------------------------------------ bad input
def _edit_info(root: Path, edit) -> None:
    info = _info(root)
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))


BAD = {
    "missing key": (lambda i: i["features"].pop("observation.force"), [], "no feature observation.force"),
    "wrong shape": (lambda i: i["features"]["observation.state"].update(shape=[7]), [],
                    "observation.state is float32 of shape [7]"),
    "no video key": (None, ["--image-key", "observation.images.top"], "no video feature observation.images.top"),
    "old format": (lambda i: i.update(codebase_version="v2.1"), [], "codebase_version 'v2.1'"),
    "other fps": (lambda i: i.update(fps=30), [], "at 30 fps"),
    "negative split seed": (None, ["--seed", "-1"], "--seed must be >= 0, got -1"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_dataset_is_one_line_and_exit_status_2(case: str, foreign: tuple[Path, dict], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    edit, extra, message = BAD[case]
    root = tmp_path / "ds"
    shutil.copytree(foreign[0], root)
    if edit is not None:
        _edit_info(root, edit)
    out = tmp_path / "out" / "demos.hdf5"
    capsys.readouterr()
    status = main(["import-dataset", "--format", "lerobot", "--data", str(root), "--out", str(out), *extra,
                   "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and err.startswith("pih import-dataset: error: ") and message in err, err
    assert not out.exists() and (not out.parent.exists() or not any(out.parent.iterdir()))


@pytest.mark.parametrize("command", ["import-dataset", "export-dataset"])
def test_an_existing_out_is_never_overwritten(command: str, demos: Path, foreign: tuple[Path, dict],
                                              tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    if command == "import-dataset":
        data, out = foreign[0], tmp_path / "demos.hdf5"
        out.write_bytes(b"keep me")
    else:
        data, out = demos, tmp_path / "ds"
        out.mkdir()
        (out / "keep.txt").write_bytes(b"keep me")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    capsys.readouterr()
    status = main([command, "--format", "lerobot", "--data", str(data), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and "already exists" in err and err.startswith(f"pih {command}: error: ")
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    assert (out if command == "import-dataset" else out / "keep.txt").read_bytes() == b"keep me"


def test_a_folder_that_is_not_a_dataset_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    capsys.readouterr()
    status = main(["import-dataset", "--data", str(tmp_path), "--out", str(tmp_path / "d.hdf5"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert err == f"pih import-dataset: error: {tmp_path} is not a LeRobot dataset: it has no meta/info.json"
    assert not (tmp_path / "d.hdf5").exists()


# ------------------------------------------------------------------ files that disagree with their metadata
def _rewrite(path: Path, edit) -> None:
    """Rewrite the parquet file ``path`` with ``edit`` applied to its rows (dicts)."""
    rows = pq.read_table(path).to_pylist()
    edit(rows)
    pq.write_table(pa.Table.from_pylist(rows), path)


def _set(column: str, value, episode: int | None = None):
    def edit(rows: list[dict]) -> None:
        for r in rows:
            if episode is None or r["episode_index"] == episode:
                r[column] = value(r) if callable(value) else value
    return edit


def _with_phase(root: Path, phase: int) -> None:
    _rewrite(root / "data/chunk-000/file-000.parquet", _set("phase", phase))
    _edit_info(root, lambda i: i["features"].update(phase={"dtype": "int64", "shape": [1], "names": None}))


def _video_at(root: Path, fps: int) -> None:
    path = root / VIDEO_PATH.format(video_key=WRIST, chunk_index=0, file_index=0)
    _encode(path, _decode(path)[1], fps, lossless=True)


EPISODES = "meta/episodes/chunk-000/file-000.parquet"
DISAGREE = {
    "frame index": (lambda r: _rewrite(r / "data/chunk-000/file-000.parquet",
                                       _set("frame_index", lambda row: row["frame_index"] + 1, episode=1)),
                    "episode 1's frames in"),
    "video fps": (lambda r: _video_at(r, 10), "its timestamps do not match fps 20"),
    "timestamp": (lambda r: _rewrite(r / "data/chunk-000/file-000.parquet",
                                     _set("timestamp", lambda row: row["timestamp"] * 1.01, episode=2)),
                  "episode 2's frame 1 in"),
    "episode count": (lambda r: _edit_info(r, lambda i: i.update(total_episodes=6)),
                      "info.json says 6 episodes, the episodes metadata lists 5"),
    "episode gap": (lambda r: _rewrite(r / EPISODES, _set("episode_index", 5, episode=4)),
                    "episode_index in the episodes metadata is not 0..4"),
    "no column": (lambda r: _rewrite(r / EPISODES, lambda rows: [x.pop("dataset_to_index") for x in rows]),
                  "the episodes metadata has no column dataset_to_index"),
    "bad demo": (lambda r: _rewrite(r / EPISODES, _set("pih/demo", "demo_07")), "has a bad pih/demo 'demo_07'"),
    "split": (lambda r: _rewrite(r / EPISODES, _set("split", "holdout")), "has split 'holdout'"),
    "full in no split": (lambda r: _rewrite(r / EPISODES, _set("split", lambda row: None if row["episode_index"]
                                                                  in (1, 3) else "train")),
                         "full episode 1 and 1 more in no split (added after pih exported it?) would never be "
                         "trained on; pass --resplit"),
    "outcome": (lambda r: _rewrite(r / EPISODES, _set("outcome", "crashed")), "has outcome 'crashed'"),
    "phase": (lambda r: _with_phase(r, 3), "has a phase outside 0..2"),
    "row width": (lambda r: _rewrite(r / "data/chunk-000/file-000.parquet",
                                     _set("observation.state", [0.0] * 4)),
                  "column observation.state has rows of [4] values, info.json says 3"),
    "pih block": (lambda r: _edit_info(r, lambda i: i.update(pih=["not", "pih's"])), "'pih' block is not pih's"),
    "pih seed": (lambda r: _edit_info(r, lambda i: i.update(pih={"source": {"attrs": {
        "pih_format": "pih-demos", "seed": "zero"}}})), "pih.source.attrs.seed is 'zero', not an integer"),
    "frame size": (lambda r: _edit_info(r, lambda i: i["features"][WRIST].update(shape=[16, 16, 3])),
                   "video frames are (32, 32, 3), info.json says [16, 16, 3]"),
    # these imported silently, or ended in a traceback (a review of bad reads, 2026-12-18)
    "video span": (lambda r: _rewrite(r / EPISODES, _set(VIDEO_COLUMNS[2], lambda row: row[VIDEO_COLUMNS[2]] + 1 / FPS,
                                                         episode=1)),
                   "episode 1's video span 0.25..0.5 s is not its length 6 frames at 20 fps"),
    "nan force": (lambda r: _rewrite(r / "data/chunk-000/file-000.parquet",
                                     _set("observation.force", lambda row: [float("nan")] * 6 if row["frame_index"] == 2
                                          else row["observation.force"], episode=3)),
                  "episode 3 is not a valid demo (ft holds NaN or infinite values)"),
    "data path": (lambda r: _edit_info(r, lambda i: i.update(data_path="data/{chunk}/{file_index}.parquet")),
                  "episode 0's file does not follow from info.json's data_path 'data/{chunk}/{file_index}.parquet'"),
}


@pytest.mark.parametrize("case", sorted(DISAGREE))
def test_a_dataset_whose_files_disagree_is_one_line_and_exit_status_2(case: str, foreign: tuple[Path, dict],
                                                                      tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture) -> None:
    """What the reader promises to check beyond info.json (indices, timestamps, the episodes
    metadata, values): each disagreement is one error line, and no file is written. Without the
    check, most of these imported wrong frames or values silently."""
    edit, message = DISAGREE[case]
    root = tmp_path / "ds"
    shutil.copytree(foreign[0], root)
    edit(root)
    out = tmp_path / "out" / "demos.hdf5"
    capsys.readouterr()
    status = main(["import-dataset", "--format", "lerobot", "--data", str(root), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and err.startswith("pih import-dataset: error: ") and message in err, err
    assert not out.exists() and (not out.parent.exists() or not any(out.parent.iterdir()))


def test_resplit_draws_the_split_of_every_full_episode(foreign: tuple[Path, dict], tmp_path: Path) -> None:
    """--resplit ignores a split column that leaves full episodes out and draws pih's 60/20/20 of
    all the full episodes with --seed: each full episode lands in exactly one mask, as in a file
    imported without the column."""
    root = tmp_path / "ds"
    shutil.copytree(foreign[0], root)
    _rewrite(root / EPISODES, _set("split", lambda row: None if row["episode_index"] == 1 else "valid"))
    out, bare = tmp_path / "resplit.hdf5", tmp_path / "bare"
    assert main(["import-dataset", "--data", str(root), "--out", str(out), "--resplit", "--seed", "4",
                 "--no-progress"]) == 0
    shutil.copytree(root, bare)
    _rewrite(bare / EPISODES, lambda rows: [r.pop("split") for r in rows])
    assert main(["import-dataset", "--data", str(bare), "--out", str(tmp_path / "bare.hdf5"), "--seed", "4",
                 "--no-progress"]) == 0
    with open_demos(out) as d, open_demos(tmp_path / "bare.hdf5") as b:
        full = [n for n in d.demos if d.outcome(n) == "full"]
        masks = [d.split(s) for s in SPLITS]
        assert sorted(sum(masks, []), key=demo_index) == full and len(full) > 1
        assert masks == [b.split(s) for s in SPLITS]


# ------------------------------------------------------------------ per-episode statistics and column types
def test_each_episode_row_holds_that_episodes_own_statistics(exported: Path, source: dict) -> None:
    """The episodes parquet's ``stats/<feature>/<stat>`` are each episode's alone (LeRobot
    aggregates them), for the vectors and the wrist image alike; the dataset's image maximum is
    the largest pixel of each channel."""
    rows = _episodes(exported)
    for row in rows:
        episode = source["episodes"][row["pih/demo"]]
        for key, values in (("observation.force", episode.ft), ("action", episode.actions),
                            ("next.reward", episode.rewards)):
            x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
            for stat, expected in (("min", x.min(0)), ("max", x.max(0)), ("mean", x.mean(0)), ("std", x.std(0)),
                                   ("q50", np.quantile(x, 0.5, axis=0))):
                np.testing.assert_allclose(row[f"stats/{key}/{stat}"], expected, rtol=1e-12, atol=1e-15,
                                           err_msg=f"{row['pih/demo']} {key} {stat}")
        pixels = episode.image.reshape(-1, 3).astype(np.float64) / 255
        for stat, expected in (("min", pixels.min(0)), ("max", pixels.max(0)), ("mean", pixels.mean(0)),
                               ("q10", np.quantile(pixels, 0.1, axis=0))):
            np.testing.assert_allclose(np.ravel(row[f"stats/{WRIST}/{stat}"]), expected, rtol=1e-9, atol=1e-12,
                                       err_msg=f"{row['pih/demo']} image {stat}")
        assert row[f"stats/{WRIST}/count"] == [episode.num_samples]
    stats = json.loads((exported / "meta/stats.json").read_text())
    images = np.concatenate([e.image for e in source["episodes"].values()]).reshape(-1, 3)
    np.testing.assert_array_equal(np.ravel(stats[WRIST]["max"]), images.max(0) / 255)


def test_data_columns_are_of_the_types_info_json_declares(exported: Path) -> None:
    """LeRobot builds its Arrow schema from info.json's features: every data column must be of the
    declared dtype, a vector a fixed-size list of its shape; info.json says LeRobot's file limits."""
    info, schema = _info(exported), pq.read_schema(exported / DATA_PATH.format(chunk_index=0, file_index=0))
    arrow = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}
    columns = [k for k, f in info["features"].items() if f["dtype"] != "video"]
    assert schema.names == columns
    for key in columns:
        feature, kind = info["features"][key], schema.field(key).type
        if feature["names"] is None:
            assert feature["shape"] == [1] and kind == arrow[feature["dtype"]], key
        else:
            assert kind == pa.list_(arrow[feature["dtype"]], feature["shape"][0]), key
    assert (info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (100, 200)


def test_frames_per_second_is_the_control_rate_and_must_be_whole() -> None:
    """LeRobot's ``fps`` is an integer: 1 / control_period when that is whole (within float error:
    0.1 s gives 10), one clear error otherwise (0.03 s would be 33.3 frames per second)."""
    from pih.data.lerobot.writer import fps_of
    from pih.envs.peg_in_hole import EnvConfig
    from pih.errors import PihError

    assert [fps_of(EnvConfig(control_period=p)) for p in (0.05, 0.1, 0.02)] == [20, 10, 50]
    with pytest.raises(PihError, match="control_period 0.03 s gives 33.3333"):
        fps_of(EnvConfig(control_period=0.03))


def test_a_dataset_at_another_rate_is_refused_with_the_required_period(foreign: tuple[Path, dict]) -> None:
    """The refusal names the rate asked for and its period (40 fps: every 0.025 s), not pih's default 0.05 s."""
    from pih.data.lerobot.reader import open_lerobot
    from pih.errors import PihError

    with pytest.raises(PihError, match=r"at 20 fps; pih's controllers act at 40 fps \(every 0\.025 s\)"):
        open_lerobot(foreign[0], fps=40)


# ------------------------------------------------------------------ killed writes
def _killed_at_the_second(real):
    """``real`` for the first call, then a KeyboardInterrupt: the command killed mid-write."""
    calls = []

    def call(*args, **kwargs):
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)
    return call


@pytest.mark.parametrize("command", ["export-dataset", "import-dataset"])
def test_a_write_killed_midway_leaves_nothing_under_the_final_name_and_a_rerun_writes_it_whole(
        command: str, demos: Path, exported: Path, source: dict, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """Killed after the first episode: no ``--out`` (no half dataset a later step could read),
    no temporary folder or file beside it; the rerun writes the whole dataset."""
    import pih.data.lerobot.reader as reader
    import pih.data.lerobot.writer as writer

    if command == "export-dataset":
        data, out, module, name = demos, tmp_path / "ds", writer, "_write_episode"
    else:
        data, out, module, name = exported, tmp_path / "back.hdf5", reader, "_episode"
    argv = [command, "--format", "lerobot", "--data", str(data), "--out", str(out), "--no-progress"]
    with monkeypatch.context() as m:
        m.setattr(module, name, _killed_at_the_second(getattr(module, name)))
        assert main(argv) == 130  # Ctrl-C: cli.main's one line, then the cleanup the kill ran through
    assert capsys.readouterr().err.endswith(f"pih {command}: interrupted; rerun the same command to start over\n")
    assert list(tmp_path.iterdir()) == []
    assert main(argv) == 0
    if command == "export-dataset":
        assert _info(out)["total_episodes"] == len(_episodes(out)) == len(source["order"])
    else:
        assert content_hash(out) == content_hash(demos)


@pytest.mark.parametrize("command", ["export-dataset", "import-dataset"])
def test_a_rerun_removes_what_a_killed_write_left_beside_out(command: str, demos: Path, exported: Path,
                                                             tmp_path: Path) -> None:
    """A SIGKILL mid-write (no ``finally`` runs) leaves the temporary dataset beside ``--out``; the
    rerun, which starts over, deletes it."""
    if command == "export-dataset":
        data, out = demos, tmp_path / "ds"
        stale = tmp_path / ".tmp-ds.k1lled"
        (stale / "data" / "chunk-000").mkdir(parents=True)
        (stale / "data" / "chunk-000" / "file-000.parquet").write_bytes(b"PAR1 half a file")
    else:
        data, out = exported, tmp_path / "back.hdf5"
        stale = tmp_path / ".tmp-back.hdf5.k1lled"
        stale.write_bytes(b"\x89HDF\r\n\x1a\n half a file")
    assert main([command, "--format", "lerobot", "--data", str(data), "--out", str(out), "--no-progress"]) == 0
    assert sorted(tmp_path.iterdir()) == [out]
