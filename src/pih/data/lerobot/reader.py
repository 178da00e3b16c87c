"""``pih import-dataset --format lerobot``: a LeRobotDataset v3.0 folder as a pih demonstration file.

The dataset needs ``observation.state`` (3 values: the peg-tip position, m, base frame),
``observation.force`` (6: the wrist wrench, N and N*m), ``action`` (3: the set-point change, m)
and a video feature of square RGB frames (default ``observation.images.wrist``), at the fps of
pih's controllers (20). The importer trusts that the values mean what pih's do; float64 values
are cast to float32. What a dataset does not hold gets a stated default:

- ``phase``: the ``phase`` column, else 0 (``approach``) on every step (pih only inspects it);
- ``rewards`` / ``dones``: ``next.reward`` / ``next.done``, else 0 / 1 on the last step only;
- ``outcome``: the episodes' ``outcome`` column, else ``full`` (a dataset of demonstrations);
- masks: the episodes' ``split`` column, else pih's 60/20/20 split of the ``full`` episodes drawn
  with ``seed`` (LeRobot's own ``splits`` is ``"train": "0:N"``, every episode);
- demo names, seeds, hole positions, peak forces: the ``pih/*`` columns, else ``demo_<episode_index>``,
  -1, NaN, NaN; root attributes: info.json's ``pih.source.attrs``, else those of a collection with
  the default env config at the video's image size (``hole`` "unknown", ``expert_config`` {}).

An export of pih's own (:mod:`pih.data.lerobot.writer`) thus comes back as the file it was made
from, to the same :func:`~pih.data.hdf5.content_hash`. Every problem (not a v3.0 dataset, a
missing key, a wrong shape, disagreeing indices or timestamps) is a one-line :class:`PihError`.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pih.data.hdf5 import open_demos, root_attrs, write_demos
from pih.data.lerobot import layout as L
from pih.data.lerobot.video import TOLERANCE_S, VideoReader
from pih.data.schema import SPLITS, Episode, demo_index, demo_name
from pih.envs.outcomes import OUTCOMES
from pih.envs.peg_in_hole import PHASES, EnvConfig
from pih.errors import PihError, is_integer
from pih.io import new_file_path, remove_stale

FLOAT_DTYPES = ("float32", "float64", "float16")
_DEMO_RE = re.compile(r"^demo_\d+$")
_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                    "dataset_to_index")
_VIDEO_FIELDS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")


@dataclass(frozen=True)
class LeRobotSource:
    """A validated LeRobotDataset v3.0 folder; use :func:`open_lerobot`.

    - ``info``: ``meta/info.json``; ``episodes``: the rows of ``meta/episodes/*/*.parquet`` by
      ``episode_index`` (0..E-1); ``image_key``: the video feature read as pih's wrist image.
    """

    root: Path
    info: dict[str, Any]
    episodes: list[dict[str, Any]]
    image_key: str

    @property
    def fps(self) -> int:
        """Frames per second of the dataset (info.json ``fps``)."""
        return int(self.info["fps"])

    @property
    def image_size(self) -> int:
        """Side of the (square) wrist images, pixels (the image feature's shape)."""
        return int(self.info["features"][self.image_key]["shape"][0])

    @property
    def pih(self) -> dict[str, Any]:
        """info.json's ``pih`` block (empty for a dataset pih did not write)."""
        return dict(self.info.get(L.PIH_INFO) or {})

    @property
    def columns(self) -> set[str]:
        """Columns of the episodes parquet."""
        return set(self.episodes[0]) if self.episodes else set()

    def data_path(self, row: dict[str, Any]) -> Path:
        """The data parquet file that holds episode ``row`` (a row of the episodes parquet)."""
        return self._file("data_path", row, "data/chunk_index", "data/file_index")

    def video_path(self, row: dict[str, Any]) -> Path:
        """The MP4 file that holds episode ``row``'s wrist frames."""
        return self._file("video_path", row, L.video_column(self.image_key, "chunk_index"),
                          L.video_column(self.image_key, "file_index"), video_key=self.image_key)

    def _file(self, template: str, row: dict[str, Any], chunk: str, file: str, **fields: str) -> Path:
        """info.json's path ``template`` filled in for episode ``row``; a template or index it cannot
        take (an unknown field, a null index) is a one-line :class:`PihError`."""
        try:
            return self.root / str(self.info[template]).format(chunk_index=int(row[chunk]), file_index=int(row[file]),
                                                               **fields)
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise PihError(f"LeRobot dataset {self.root}: episode {row.get('episode_index')}'s file does not follow "
                           f"from info.json's {template} {self.info[template]!r} and its {chunk!r}, {file!r} "
                           f"({type(exc).__name__}: {exc})") from exc


@dataclass(frozen=True)
class ImportSummary:
    """What :func:`import_lerobot` wrote."""

    out: Path
    episodes: int
    frames: int
    outcomes: dict[str, int]
    splits: dict[str, int]
    bytes: int
    seconds: float
    renamed: bool = False
    """Whether the demos are named by ``episode_index`` because ``pih/demo`` repeats a name."""

    def line(self) -> str:
        """One line: episodes per outcome, samples, the file written and its size, the split sizes,
        how the demos were named where not by ``pih/demo``, seconds."""
        outcomes = ", ".join(f"{k} {v}" for k, v in self.outcomes.items())
        splits = "/".join(str(self.splits[s]) for s in SPLITS)
        named = f"; demos named demo_<episode_index> ({L.DEMO_COLUMN} repeats: a merge of pih exports?)" \
            if self.renamed else ""
        return (f"{self.episodes} episodes ({outcomes}), {self.frames} samples -> {self.out} "
                f"{self.bytes / 1e6:.1f} MB; train/valid/test {splits}{named}; {self.seconds:.1f} s")


# ------------------------------------------------------------------ opening
def open_lerobot(root: str | Path, image_key: str = L.IMAGE, fps: int | None = None) -> LeRobotSource:
    """Read and check ``meta/info.json`` and the episodes metadata of the dataset folder ``root``.

    ``fps``: the frame rate required (default: ``1 / control_period`` of pih's env config, 20).
    """
    root = Path(root)
    info = _load_info(root)
    _check_features(root, info, image_key)
    required = fps if fps is not None else _required_fps(info)
    if info.get("fps") != required:
        raise PihError(f"LeRobot dataset {root} is at {info.get('fps')} fps; pih's controllers act at {required} "
                       f"fps (every {1 / required:g} s): resample it first")
    for key in ("data_path", "video_path"):
        if not isinstance(info.get(key), str):
            raise PihError(f"LeRobot dataset {root}: meta/info.json has no {key}")
    episodes = _load_episodes(root, info, image_key)
    return LeRobotSource(root=root, info=info, episodes=episodes, image_key=image_key)


def _load_info(root: Path) -> dict[str, Any]:
    path = root / L.INFO_PATH
    if not root.is_dir():
        raise PihError(f"LeRobot dataset {root} is not a folder")
    if not path.is_file():
        raise PihError(f"{root} is not a LeRobot dataset: it has no {L.INFO_PATH}")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PihError(f"LeRobot dataset {root}: {L.INFO_PATH} is not readable JSON ({exc})") from exc
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise PihError(f"LeRobot dataset {root}: {L.INFO_PATH} has no features")
    block = info.get(L.PIH_INFO)
    if block is not None and not (isinstance(block, dict) and isinstance(block.get("source") or {}, dict)
                                  and isinstance((block.get("source") or {}).get("attrs") or {}, dict)):
        raise PihError(f"LeRobot dataset {root}: {L.INFO_PATH}'s {L.PIH_INFO!r} block is not pih's (an object "
                       "whose source.attrs is an object); remove it to import the dataset as one pih did not write")
    version = info.get("codebase_version")
    if version != L.CODEBASE_VERSION:
        raise PihError(f"LeRobot dataset {root} has codebase_version {version!r}; pih reads {L.CODEBASE_VERSION} "
                       "(LeRobot 0.4; convert older ones with LeRobot's convert_dataset_v21_to_v30)")
    return info


def _check_features(root: Path, info: dict[str, Any], image_key: str) -> None:
    features = info["features"]
    for key, length in L.REQUIRED.items():
        feature = features.get(key)
        if not isinstance(feature, dict):
            raise PihError(f"LeRobot dataset {root} has no feature {key} ({length} values); pih needs "
                           f"{', '.join(f'{k} ({n})' for k, n in L.REQUIRED.items())} and a video feature")
        if list(feature.get("shape") or []) != [length] or feature.get("dtype") not in FLOAT_DTYPES:
            raise PihError(f"LeRobot dataset {root}: feature {key} is {feature.get('dtype')} of shape "
                           f"{feature.get('shape')}; pih needs float32 of shape [{length}]")
    videos = [k for k, f in features.items() if isinstance(f, dict) and f.get("dtype") == "video"]
    image = features.get(image_key)
    if not isinstance(image, dict) or image.get("dtype") != "video":
        raise PihError(f"LeRobot dataset {root} has no video feature {image_key}; its video features: "
                       f"{', '.join(videos) or 'none'} (choose one with --image-key)")
    shape = list(image.get("shape") or [])
    if len(shape) != 3 or shape[0] != shape[1] or shape[2] != 3:
        raise PihError(f"LeRobot dataset {root}: video {image_key} has shape {shape}; pih needs square RGB "
                       "frames [S, S, 3] (height, width, channels)")


def _load_episodes(root: Path, info: dict[str, Any], image_key: str) -> list[dict[str, Any]]:
    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise PihError(f"LeRobot dataset {root} has no episodes metadata (meta/episodes/*/*.parquet)")
    try:
        rows = [row for path in paths for row in pq.read_table(path).to_pylist()]
    except (OSError, pa.ArrowException) as exc:
        raise PihError(f"LeRobot dataset {root}: episodes metadata is unreadable ({exc})") from exc
    needed = (*_EPISODE_COLUMNS, *(L.video_column(image_key, f) for f in _VIDEO_FIELDS))
    missing = [c for c in needed if c not in rows[0]] if rows else list(needed)
    if missing:
        raise PihError(f"LeRobot dataset {root}: the episodes metadata has no column {missing[0]}"
                       f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}")
    rows.sort(key=lambda r: int(r["episode_index"]))
    if [int(r["episode_index"]) for r in rows] != list(range(len(rows))):
        raise PihError(f"LeRobot dataset {root}: episode_index in the episodes metadata is not 0..{len(rows) - 1}")
    if info.get("total_episodes") not in (None, len(rows)):
        raise PihError(f"LeRobot dataset {root}: info.json says {info['total_episodes']} episodes, "
                       f"the episodes metadata lists {len(rows)}")
    return rows


# ------------------------------------------------------------------ episodes
class _DataFiles:
    """The per-frame columns of one data file at a time (episodes come in file order)."""

    def __init__(self, source: LeRobotSource) -> None:
        self.source = source
        features = source.info["features"]
        self.columns = [k for k in (L.STATE, L.FORCE, L.ACTION, L.EXECUTED, L.PHASE, L.REWARD, L.DONE) if k in features]
        self.columns += ["index", "episode_index", "frame_index", "timestamp"]
        self._path: Path | None = None
        self._table: pa.Table | None = None
        self._index: np.ndarray | None = None

    def rows(self, row: dict[str, Any]) -> pa.Table:
        """The frames of episode ``row``: rows ``dataset_from_index`` .. ``dataset_to_index`` of its file."""
        path = self.source.data_path(row)
        if path != self._path:
            self._table, self._path = self._read(path), path
            self._index = self._table["index"].to_numpy()
        first, last = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        frames = self._table.slice(int(np.searchsorted(self._index, first)), max(0, last - first))
        if not _consistent(frames, row):
            raise PihError(f"LeRobot dataset {self.source.root}: episode {row['episode_index']}'s frames in {path} "
                           f"do not match its metadata (index {first}..{last - 1}, length {row['length']}, "
                           f"frame_index from 0)")
        times = _column(self.source, frames, "timestamp", 1).reshape(-1)
        off = np.flatnonzero(~(np.abs(times - np.arange(len(times)) / self.source.fps) <= TOLERANCE_S))
        if off.size:
            j = int(off[0])
            raise PihError(f"LeRobot dataset {self.source.root}: episode {row['episode_index']}'s frame {j} in {path} "
                           f"has timestamp {times[j]:.6g} s, not frame_index / fps = {j / self.source.fps:.6g} s "
                           f"(tolerance {TOLERANCE_S} s): pih reads the frames at fixed steps of 1 / fps")
        return frames

    def _read(self, path: Path) -> pa.Table:
        if not path.is_file():
            raise PihError(f"LeRobot dataset {self.source.root}: data file {path} does not exist")
        try:
            names = pq.read_schema(path).names
            missing = [c for c in self.columns if c not in names]
            if missing:
                raise PihError(f"LeRobot dataset {self.source.root}: data file {path} has no column {missing[0]}")
            return pq.read_table(path, columns=self.columns)
        except (OSError, pa.ArrowException) as exc:
            raise PihError(f"LeRobot dataset {self.source.root}: data file {path} is unreadable ({exc})") from exc


def _consistent(frames: pa.Table, row: dict[str, Any]) -> bool:
    """Whether ``frames`` are episode ``row``'s: ``index`` from..to, its ``episode_index``, ``frame_index`` 0..T-1."""
    first, last, length = int(row["dataset_from_index"]), int(row["dataset_to_index"]), int(row["length"])
    return (last - first == length == len(frames)
            and np.array_equal(frames["index"].to_numpy(), np.arange(first, last))
            and np.array_equal(frames["episode_index"].to_numpy(), np.full(length, int(row["episode_index"])))
            and np.array_equal(frames["frame_index"].to_numpy(), np.arange(length)))


def read_episodes(source: LeRobotSource) -> Iterator[tuple[str, Episode, str | None]]:
    """``(demo name, episode, split or None)`` of every episode, in episode order (names as
    :func:`demo_names` gives them); frames decoded from the video by timestamp
    (``from_timestamp + frame_index / fps``)."""
    data = _DataFiles(source)
    names, _ = demo_names(source)
    with VideoReader() as video:
        for row, name in zip(source.episodes, names):
            frames = data.rows(row)
            length = int(row["length"])
            start = _video_start(source, row, length)
            image = video.frames(source.video_path(row), start, length, source.fps)
            yield name, _episode(source, row, frames, image), _split(source, row)


def _video_start(source: LeRobotSource, row: dict[str, Any], length: int) -> float:
    """Episode ``row``'s ``from_timestamp`` (s), once its video span (to - from) holds its ``length``
    frames at the dataset's fps to within half a frame; else its frames would be shifted, partly
    another episode's (a one-line :class:`PihError`)."""
    start, end = (float(row[L.video_column(source.image_key, f)]) for f in ("from_timestamp", "to_timestamp"))
    if not abs(end - start - length / source.fps) < 0.5 / source.fps:  # NaN too
        raise PihError(f"LeRobot dataset {source.root}: episode {row['episode_index']}'s video span "
                       f"{start:g}..{end:g} s is not its length {length} frames at {source.fps} fps")
    return start


def _episode(source: LeRobotSource, row: dict[str, Any], frames: pa.Table, image: np.ndarray) -> Episode:
    t, e = int(row["length"]), int(row["episode_index"])
    size = source.image_size
    if image.shape != (t, size, size, 3):
        raise PihError(f"LeRobot dataset {source.root}: episode {e}'s video frames are {image.shape[1:]}, "
                       f"info.json says {[size, size, 3]}")
    phase = _column(source, frames, L.PHASE, 1, np.zeros(t)).reshape(t)
    if np.any((phase < 0) | (phase >= len(PHASES)) | (phase != np.round(phase))):
        raise PihError(f"LeRobot dataset {source.root}: episode {e} has a phase outside 0..{len(PHASES) - 1}")
    dones = np.zeros(t)
    dones[-1] = 1
    episode = Episode(
        image=image, ft=_column(source, frames, L.FORCE, 6), ee=_column(source, frames, L.STATE, 3),
        actions=_column(source, frames, L.ACTION, 3), phase=phase.astype(np.uint8),
        rewards=_column(source, frames, L.REWARD, 1, np.zeros(t)).reshape(t).astype(np.float32),
        dones=_column(source, frames, L.DONE, 1, dones).reshape(t).astype(np.uint8),
        outcome=_outcome(source, row), seed=int(_value(row, L.SEED_COLUMN, -1)),
        hole_position=np.asarray(_value(row, L.HOLE_COLUMN, [np.nan] * 3), dtype=np.float64),
        peak_force=float(_value(row, L.PEAK_FORCE_COLUMN, np.nan)),
        executed_actions=_executed(source, frames, t),
    )
    try:
        episode.check()
    except ValueError as exc:
        raise PihError(f"LeRobot dataset {source.root}: episode {e} is not a valid demo ({exc})") from exc
    return episode


def _executed(source: LeRobotSource, frames: pa.Table, t: int) -> np.ndarray | None:
    """The executed actions (T, 3) of a noise-injected collection's episode; None where the dataset
    has no :data:`layout.EXECUTED` feature or the episode executed its labels exactly (no noise)."""
    if L.EXECUTED not in frames.column_names:
        return None
    ran = _column(source, frames, L.EXECUTED, 3)
    return None if np.array_equal(ran, _column(source, frames, L.ACTION, 3)) else ran


def _column(source: LeRobotSource, frames: pa.Table, key: str, width: int,
            default: np.ndarray | None = None) -> np.ndarray:
    """Column ``key`` as (T, width) float32 (vector features) or float64 (scalars, width 1)."""
    if key not in frames.column_names:
        return np.asarray(default, dtype=np.float64)
    column = frames[key].combine_chunks()
    t = len(column)
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) \
            or pa.types.is_large_list(column.type):
        lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
        if not np.all(lengths == width):
            found = sorted(set(lengths.tolist()))
            raise PihError(f"LeRobot dataset {source.root}: column {key} has rows of {found} values, "
                           f"info.json says {width}")
        values = column.flatten().to_numpy(zero_copy_only=False)
    else:
        values = column.to_numpy(zero_copy_only=False)
    try:
        return values.astype(np.float64).reshape(t, 1) if width == 1 else values.astype(np.float32).reshape(t, width)
    except (TypeError, ValueError) as exc:
        raise PihError(f"LeRobot dataset {source.root}: column {key} is not numeric of width {width} ({exc})") from exc


def _value(row: dict[str, Any], column: str, default: Any) -> Any:
    value = row.get(column)
    return default if value is None else value


def demo_names(source: LeRobotSource) -> tuple[list[str], bool]:
    """Each episode's demo name, in episode order, and whether they are ``demo_<episode_index>``
    because the ``pih/demo`` column repeats a name: LeRobot's ``aggregate_datasets`` keeps every
    part's column, so a merge of several pih exports holds ``demo_0`` once per part (the splits
    and per-episode columns stay each part's). A name that is not ``demo_<N>`` is a :class:`PihError`."""
    given = [str(_value(row, L.DEMO_COLUMN, demo_name(int(row["episode_index"])))) for row in source.episodes]
    for row, name in zip(source.episodes, given):
        if not _DEMO_RE.match(name) or name != demo_name(demo_index(name)):
            raise PihError(f"LeRobot dataset {source.root}: episode {row['episode_index']} has a bad "
                           f"{L.DEMO_COLUMN} {name!r} (pih's are demo_<N>)")
    if len(set(given)) == len(given):
        return given, False
    return [demo_name(int(row["episode_index"])) for row in source.episodes], True


def _outcome(source: LeRobotSource, row: dict[str, Any]) -> str:
    outcome = row.get(L.OUTCOME_COLUMN) or "full"
    if outcome not in OUTCOMES:
        raise PihError(f"LeRobot dataset {source.root}: episode {row['episode_index']} has outcome {outcome!r}; "
                       f"use one of {', '.join(OUTCOMES)}")
    return str(outcome)


def _split(source: LeRobotSource, row: dict[str, Any]) -> str | None:
    split = row.get(L.SPLIT_COLUMN)
    if split is not None and split not in SPLITS:
        raise PihError(f"LeRobot dataset {source.root}: episode {row['episode_index']} has split {split!r}; "
                       f"use one of {', '.join(SPLITS)} or null")
    return split


# ------------------------------------------------------------------ importing
def import_lerobot(data: str | Path, out: str | Path, image_key: str = L.IMAGE, seed: int = 0,
                   progress: bool = True, resplit: bool = False) -> ImportSummary:
    """Write the LeRobotDataset folder ``data`` as the new pih demonstration file ``out``.

    ``seed``: the split seed where the dataset has no ``split`` column or ``resplit`` ignores it
    (and the file's ``seed`` attribute where it has no pih attributes). A ``split`` column that
    leaves a full episode in no split (one LeRobot appended after pih exported the dataset) is a
    :class:`PihError`: it would never be trained on; ``resplit`` draws pih's 60/20/20 split of the
    full episodes instead. ``out`` must not exist, and is never replaced.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    out = Path(out)
    if out.exists():
        raise PihError(f"{out} already exists; choose a new --out (it is never overwritten)")
    if int(seed) < 0:
        raise PihError(f"--seed must be >= 0, got {seed}")
    source = open_lerobot(data, image_key)
    remove_stale(out)  # what a killed import left beside it: this one starts over
    attrs = _root_attrs(source, seed)
    use_splits = L.SPLIT_COLUMN in source.columns and not resplit
    if use_splits:
        _check_every_full_episode_has_a_split(source)
    masks: dict[str, list[str]] = {s: [] for s in SPLITS}
    frames = 0

    def episodes() -> Iterator[tuple[int, Episode]]:
        nonlocal frames
        rows = tqdm(read_episodes(source), total=len(source.episodes), desc="import", unit="episode",
                    file=sys.stderr, disable=not progress, dynamic_ncols=True)
        for name, episode, split in rows:
            if split is not None:
                masks[split].append(name)
            frames += episode.num_samples
            yield demo_index(name), episode

    with new_file_path(out) as tmp:
        outcomes = write_demos(tmp, episodes(), attrs, masks if use_splits else None)
        with open_demos(tmp) as demos:
            splits = {s: len(demos.split(s)) for s in SPLITS}
    counts = {o: sum(1 for v in outcomes.values() if v == o) for o in OUTCOMES}
    return ImportSummary(out=out, episodes=len(outcomes), frames=frames,
                         outcomes={k: v for k, v in counts.items() if v}, splits=splits, bytes=out.stat().st_size,
                         seconds=time.perf_counter() - start, renamed=demo_names(source)[1])


def _check_every_full_episode_has_a_split(source: LeRobotSource) -> None:
    """:class:`PihError` when a full episode has no ``split`` (pih's masks hold every full demo, so
    only an episode added without pih's columns has none; it would be in no mask)."""
    orphans = [int(row["episode_index"]) for row in source.episodes
               if row.get(L.SPLIT_COLUMN) is None and (row.get(L.OUTCOME_COLUMN) or "full") == "full"]
    if orphans:
        more = f" and {len(orphans) - 1} more" if len(orphans) > 1 else ""
        raise PihError(f"LeRobot dataset {source.root}: full episode {orphans[0]}{more} in no {L.SPLIT_COLUMN} "
                       "(added after pih exported it?) would never be trained on; pass --resplit to draw a new "
                       "60/20/20 split of the full episodes with --seed")


def _root_attrs(source: LeRobotSource, seed: int) -> dict[str, Any]:
    """The source file's root attributes where pih wrote the dataset, else a collection's defaults;
    plus ``imported_from`` (JSON: folder, codebase version, repo id, image key)."""
    import pih

    given = (source.pih.get("source") or {}).get("attrs")
    if isinstance(given, dict) and given.get("pih_format") == "pih-demos":
        attrs = {k: json.dumps(v) if k in ("env_config", "expert_config", "phase_names", "noise") and v is not None
                 else v
                 for k, v in given.items()}
        attrs["episodes"] = len(source.episodes)  # LeRobot may have appended episodes since pih wrote it
        if not is_integer(attrs.get("seed")):
            raise PihError(f"LeRobot dataset {source.root}: {L.INFO_PATH}'s pih.source.attrs.seed is "
                           f"{attrs.get('seed')!r}, not an integer")
    else:
        attrs = root_attrs(seed, len(source.episodes), "unknown", _env_config(source.image_size), {})
    origin = {"format": "lerobot", "codebase_version": source.info["codebase_version"],
              "path": str(source.root.resolve()), "repo_id": source.pih.get("repo_id"),
              "image_key": source.image_key, "by_pih_version": pih.__version__}
    return attrs | {"imported_from": json.dumps(origin)}


def _required_fps(info: dict[str, Any]) -> int:
    """``1 / control_period`` of the env config the dataset's pih attributes name, else pih's default (20)."""
    env = ((info.get(L.PIH_INFO) or {}).get("source") or {}).get("attrs", {}).get("env_config")
    try:
        config = EnvConfig.from_dict(env) if isinstance(env, dict) else EnvConfig()
    except (TypeError, ValueError):
        config = EnvConfig()
    return round(1 / config.control_period)


def _env_config(image_size: int) -> EnvConfig:
    """pih's default env config with the dataset's image size."""
    config = EnvConfig()
    scene = dataclasses.replace(config.scene, image_size=image_size,
                                render_buffer=max(config.scene.render_buffer, image_size))
    return dataclasses.replace(config, scene=scene)
