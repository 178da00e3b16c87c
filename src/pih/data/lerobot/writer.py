"""``pih export-dataset --format lerobot``: a pih demonstration file as a LeRobotDataset v3.0.

Mapping (per frame ``t`` of demo ``demo_<i>``; units and frames as :class:`pih.data.schema.Episode`):

==============================  ========================  =======================================
LeRobot feature                 pih array                 dtype, shape, names
==============================  ========================  =======================================
``observation.state``           ``obs/ee``                float32 (3,) x, y, z: peg tip, base frame, m
``observation.force``           ``obs/ft``                float32 (6,) fx, fy, fz (N), tx, ty, tz (N*m)
``observation.images.wrist``    ``obs/image``             video (H, W, 3) uint8 RGB, lossless
``action``                      ``actions``               float32 (3,) dx, dy, dz: set-point change, m
``phase``                       ``phase``                 int64: index into info.json pih.phase_names
``next.reward``                 ``rewards``               float32
``next.done``                   ``dones``                 bool
==============================  ========================  =======================================

plus LeRobot's ``timestamp`` (``frame_index / fps``, float32 s), ``frame_index``, ``episode_index``,
``index`` and ``task_index`` (0: the one task, :data:`~pih.data.lerobot.layout.TASK`). fps is
``1 / control_period`` (20).

Episodes are ordered by split: the ``train`` mask, then ``valid``, then ``test`` (each in demo
order), then the demos in no mask (the failed ones). So each split is one range of episode
indices and info.json ``splits`` says it the way LeRobot does (``{"train": "0:600", "valid":
"600:800", "test": "800:1000"}``; the failed demos come after the last range). The episodes
parquet also names each episode's ``split`` (null for none) and ``outcome``, and keeps pih's demo
name, seed, hole position and peak force (``pih/*`` columns), so ``pih import-dataset`` restores
the demonstration file exactly (same :func:`~pih.data.hdf5.content_hash`).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pih.data.hdf5 import DemoFile, open_demos
from pih.data.lerobot import layout as L
from pih.data.lerobot.stats import image_stats, pixel_counts, to_json, vector_stats
from pih.data.lerobot.video import VideoWriter, video_info
from pih.data.schema import SPLITS, Episode
from pih.envs.peg_in_hole import EnvConfig
from pih.errors import PihError
from pih.io import check_folder, remove_stale

ROBOT_TYPE = "pih_mujoco"
"""info.json ``robot_type``: the simulated arm of :mod:`pih.sim`."""
MB = 1024 ** 2


@dataclass(frozen=True)
class FileLimits:
    """When a new file starts: after ``data_mb`` / ``video_mb`` MB in the current one (checked at
    episode boundaries), and a new chunk folder after ``chunks_size`` files (LeRobot's defaults)."""

    data_mb: float = L.DATA_FILE_MB
    video_mb: float = L.VIDEO_FILE_MB
    chunks_size: int = L.CHUNKS_SIZE


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_lerobot` wrote."""

    out: Path
    episodes: int
    frames: int
    outcomes: dict[str, int]
    splits: dict[str, str]
    """info.json ``splits``: episode ranges per mask."""
    data_files: int
    video_files: int
    bytes: int
    seconds: float

    def line(self) -> str:
        """One line: episodes, outcomes, frames, files, size, splits, time."""
        outcomes = ", ".join(f"{k} {v}" for k, v in self.outcomes.items())
        splits = ", ".join(f"{k} {v}" for k, v in self.splits.items())
        return (f"{self.episodes} episodes ({outcomes}), {self.frames} frames -> {self.out} (LeRobot "
                f"{L.CODEBASE_VERSION}): {self.data_files} data file(s), {self.video_files} video file(s), "
                f"{self.bytes / 1e6:.1f} MB; splits (episode ranges) {splits}; {self.seconds:.1f} s")


def export_lerobot(data: str | Path, out: str | Path, repo_id: str | None = None, progress: bool = True,
                   limits: FileLimits = FileLimits()) -> ExportSummary:
    """Write the demonstration file ``data`` as a LeRobotDataset v3.0 folder ``out`` (a new path).

    ``repo_id`` (default ``local/<out name>``) goes into info.json's ``pih`` block and the dataset
    card. The folder is written under a temporary name beside ``out`` and renamed at the end, so
    ``out`` is complete or absent; an existing ``out`` is refused.
    """
    start = time.perf_counter()
    out = Path(out)
    if out.exists():
        raise PihError(f"{out} already exists; choose a new --out folder (it is never overwritten)")
    remove_stale(out)  # what a killed export left beside it: this one starts over
    with open_demos(data) as demos:
        fps = fps_of(demos.env_config)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}.", dir=_parent(out)))
        try:
            written = _write_dataset(demos, tmp, fps, repo_id or f"local/{out.name}", limits, progress)
            tmp.chmod(0o777 & ~_umask())
            try:
                os.rename(tmp, out)
            except OSError as exc:
                raise PihError(f"{out} appeared while the dataset was being written ({exc.strerror}); "
                               "it was left as it is") from exc
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return ExportSummary(out=out, seconds=time.perf_counter() - start, bytes=size, **written)


def fps_of(env_config: EnvConfig) -> int:
    """Frames per second of a demo file: ``1 / control_period``, which must be a whole number."""
    fps = 1.0 / env_config.control_period
    if abs(fps - round(fps)) > 1e-9:
        raise PihError(f"LeRobot needs a whole number of frames per second; control_period "
                       f"{env_config.control_period} s gives {fps:g}")
    return int(round(fps))


def episode_order(demos: DemoFile) -> list[tuple[str, str | None]]:
    """``(demo name, split or None)`` of every demo in export order: train, valid, test, then the rest."""
    ordered = [(name, split) for split in SPLITS for name in demos.split(split)]
    listed = {name for name, _ in ordered}
    return ordered + [(name, None) for name in demos.demos if name not in listed]


# ------------------------------------------------------------------ writing
@dataclass
class _Totals:
    """Running values over the episodes written so far."""

    frames: int = 0
    columns: dict[str, list[np.ndarray]] = field(default_factory=dict)
    pixels: np.ndarray | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)


def _write_dataset(demos: DemoFile, root: Path, fps: int, repo_id: str, limits: FileLimits,
                   progress: bool) -> dict[str, Any]:
    from tqdm import tqdm

    order = episode_order(demos)
    size = demos.env_config.scene.image_size
    executed = bool(demos.attrs.get("noise")) or any(demos.has_optional(n, "executed_actions") for n in demos.demos)
    data = _DataWriter(root, int(limits.data_mb * MB), limits.chunks_size)
    video = VideoWriter(root, L.IMAGE, fps, size, int(limits.video_mb * MB), limits.chunks_size)
    totals = _Totals()
    try:
        episodes = tqdm(order, desc="export", unit="demo", file=sys.stderr, disable=not progress, dynamic_ncols=True)
        for index, (name, split) in enumerate(episodes):
            _write_episode(demos.episode(name), index, name, split, fps, data, video, totals, executed)
    finally:
        data.close()
        video.close()
    counts = {s: sum(1 for _, split in order if split == s) for s in SPLITS}
    info = _info(demos, fps, size, video_info(video.paths[0]), totals.frames, L.split_ranges(counts), repo_id, limits,
                 executed)
    _write_meta(root, info, totals)
    outcomes: dict[str, int] = {}
    for name, _ in order:
        outcomes[demos.outcome(name)] = outcomes.get(demos.outcome(name), 0) + 1
    return {"episodes": len(order), "frames": totals.frames, "outcomes": outcomes, "splits": info["splits"],
            "data_files": len(data.paths), "video_files": len(video.paths)}


def _write_episode(episode: Episode, index: int, name: str, split: str | None, fps: int, data: "_DataWriter",
                   video: VideoWriter, totals: _Totals, executed: bool = False) -> None:
    columns = frame_columns(episode, index, totals.frames, fps, executed)
    where = data.add_episode(columns)
    clip = video.add_episode(episode.image)
    counts = pixel_counts(episode.image)
    stats = {key: vector_stats(values) for key, values in columns.items()} | {
        L.IMAGE: image_stats(counts, episode.num_samples)}
    totals.rows.append(_episode_row(episode, index, name, split, totals.frames, where, clip, stats))
    for key, values in columns.items():
        totals.columns.setdefault(key, []).append(values)
    totals.pixels = counts if totals.pixels is None else totals.pixels + counts
    totals.frames += episode.num_samples


def frame_columns(episode: Episode, episode_index: int, first_index: int, fps: int,
                  executed: bool = False) -> dict[str, np.ndarray]:
    """One episode's data-file columns by LeRobot feature, (T,) or (T, D), in info.json order.

    ``first_index``: dataset-wide ``index`` of its first frame; ``timestamp`` is ``frame_index / fps``
    in float32 s. ``executed`` (a file with executed actions): add :data:`layout.EXECUTED`, the
    executed actions (T, 3) m, which for an episode the noise left alone are its labels.
    """
    t = episode.num_samples
    frame = np.arange(t, dtype=np.int64)
    ran = episode.executed_actions if episode.executed_actions is not None else episode.actions
    return {
        L.STATE: episode.ee, L.FORCE: episode.ft, L.ACTION: episode.actions,
        **({L.EXECUTED: ran} if executed else {}),
        L.PHASE: episode.phase.astype(np.int64), L.REWARD: episode.rewards, L.DONE: episode.dones.astype(bool),
        "timestamp": (frame / fps).astype(np.float32), "frame_index": frame,
        "episode_index": np.full(t, episode_index, dtype=np.int64), "index": first_index + frame,
        "task_index": np.zeros(t, dtype=np.int64),
    }


def arrow_table(columns: dict[str, np.ndarray]) -> pa.Table:
    """Columns (T,) as Arrow scalars, (T, D) as fixed-size lists of D (LeRobot's ``Sequence(length=D)``)."""
    arrays = {}
    for key, values in columns.items():
        if values.ndim == 2:
            arrays[key] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
        else:
            arrays[key] = pa.array(values)
    return pa.table(arrays)


class _DataWriter:
    """Frames into ``data/chunk-*/file-*.parquet``; a new file once the current one holds
    ``file_bytes`` (Arrow size, uncompressed)."""

    def __init__(self, root: Path, file_bytes: int, chunks_size: int) -> None:
        self.root, self.file_bytes, self.chunks_size = root, file_bytes, chunks_size
        self.paths: list[Path] = []
        self._writer: pq.ParquetWriter | None = None
        self._bytes = 0

    def add_episode(self, columns: dict[str, np.ndarray]) -> dict[str, int]:
        """Append one episode's frames; returns its ``chunk_index`` and ``file_index``."""
        table = arrow_table(columns)
        if self._writer is None or self._bytes >= self.file_bytes:
            self._open_next(table.schema)
        self._writer.write_table(table)
        self._bytes += table.nbytes
        chunk, file = L.file_indices(len(self.paths) - 1, self.chunks_size)
        return {"chunk_index": chunk, "file_index": file}

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _open_next(self, schema: pa.Schema) -> None:
        self.close()
        chunk, file = L.file_indices(len(self.paths), self.chunks_size)
        path = self.root / L.DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = pq.ParquetWriter(path, schema, compression="snappy")
        self.paths.append(path)
        self._bytes = 0


# ------------------------------------------------------------------ metadata
def _episode_row(episode: Episode, index: int, name: str, split: str | None, first: int, where: dict[str, int],
                 clip: dict[str, Any], stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    row: dict[str, Any] = {
        "episode_index": index, "tasks": [L.TASK], "length": episode.num_samples,
        "data/chunk_index": where["chunk_index"], "data/file_index": where["file_index"],
        "dataset_from_index": first, "dataset_to_index": first + episode.num_samples,
    }
    row |= {L.video_column(L.IMAGE, k): v for k, v in clip.items()}
    row |= {L.stats_column(key, stat): value.tolist() for key, s in stats.items() for stat, value in s.items()}
    row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, L.OUTCOME_COLUMN: episode.outcome,
            L.SPLIT_COLUMN: split, L.DEMO_COLUMN: name, L.SEED_COLUMN: int(episode.seed),
            L.HOLE_COLUMN: np.asarray(episode.hole_position, dtype=np.float64).tolist(),
            L.PEAK_FORCE_COLUMN: float(episode.peak_force)}
    return row


_EPISODE_TYPES: dict[str, pa.DataType] = {
    "episode_index": pa.int64(), "tasks": pa.list_(pa.string()), "length": pa.int64(),
    L.OUTCOME_COLUMN: pa.string(), L.SPLIT_COLUMN: pa.string(), L.DEMO_COLUMN: pa.string(),
    L.SEED_COLUMN: pa.int64(), L.HOLE_COLUMN: pa.list_(pa.float64(), 3), L.PEAK_FORCE_COLUMN: pa.float64(),
}


def _episode_type(column: str) -> pa.DataType | None:
    if column in _EPISODE_TYPES:
        return _EPISODE_TYPES[column]
    if column.endswith(("_index", "_from_index", "_to_index")):
        return pa.int64()
    if column.endswith("_timestamp"):
        return pa.float64()
    return None  # stats: nested lists of float64, count a list of int64


def _episodes_table(rows: list[dict[str, Any]]) -> pa.Table:
    return pa.table({col: pa.array([r[col] for r in rows], type=_episode_type(col)) for col in rows[0]})


def _tasks_table() -> pa.Table:
    """``meta/tasks.parquet`` as pandas writes LeRobot's DataFrame (task strings as its index)."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array([0], pa.int64()), "__index_level_0__": pa.array([L.TASK], pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _info(demos: DemoFile, fps: int, size: int, video: dict[str, Any], frames: int, splits: dict[str, str],
          repo_id: str, limits: FileLimits, executed: bool = False) -> dict[str, Any]:
    return {
        "codebase_version": L.CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
        "total_episodes": len(demos.demos), "total_frames": frames, "total_tasks": 1,
        "chunks_size": limits.chunks_size, "data_files_size_in_mb": limits.data_mb,
        "video_files_size_in_mb": limits.video_mb, "fps": fps, "splits": splits,
        "data_path": L.DATA_PATH, "video_path": L.VIDEO_PATH, "features": L.features(size, video, executed),
        L.PIH_INFO: {
            "repo_id": repo_id, "phase_names": demos.phase_names, "units": L.UNITS,
            "splits": "episodes are ordered train, valid, test, then those in no split (failed demos); "
                      "the episodes parquet's split column names each one's",
            "source": {"file": Path(demos.path).name, "attrs": demos.attrs},
        },
    }


def _write_meta(root: Path, info: dict[str, Any], totals: _Totals) -> None:
    stats = {key: vector_stats(np.concatenate(parts)) for key, parts in totals.columns.items()}
    stats[L.IMAGE] = image_stats(totals.pixels, totals.frames)
    episodes = root / L.EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(_episodes_table(totals.rows), episodes)
    pq.write_table(_tasks_table(), root / L.TASKS_PATH)
    (root / L.STATS_PATH).write_text(json.dumps(to_json(stats), indent=4))
    (root / L.INFO_PATH).write_text(json.dumps(info, indent=4))
    (root / L.CARD_PATH).write_text(_card(info))


def _card(info: dict[str, Any]) -> str:
    """A dataset card with the YAML header the Hugging Face Hub reads (as LeRobot's)."""
    pih = info[L.PIH_INFO]
    return "\n".join([
        "---", "license: mit", "task_categories:", "- robotics", "tags:", "- LeRobot", "- pih", "- peg-in-hole",
        "configs:", "- config_name: default", "  data_files: data/*/*.parquet", "---", "",
        f"# {pih['repo_id']}", "",
        f"Expert peg-in-hole demonstrations from `pih` (MuJoCo), exported as a LeRobotDataset "
        f"{info['codebase_version']}: {info['total_episodes']} episodes, {info['total_frames']} frames at "
        f"{info['fps']} fps. Splits (episode ranges): "
        + ", ".join(f"{k} {v}" for k, v in info["splits"].items()) + ".", "",
        "## meta/info.json", "", "```json", json.dumps({k: v for k, v in info.items() if k != L.PIH_INFO}, indent=4),
        "```", "",
    ])


def _parent(out: Path) -> Path:
    """``out``'s folder, made if missing; a one-line :class:`PihError` when a file is in the way."""
    parent = out.parent
    check_folder(parent, f"--out {out}:")
    parent.mkdir(parents=True, exist_ok=True)
    return parent


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask

