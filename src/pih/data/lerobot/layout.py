"""The names of a LeRobotDataset v3.0 (LeRobot 0.4) and how pih's demo arrays map onto them.

A dataset folder, as LeRobot 0.4 reads it (``{chunk}``/``{file}`` are 3-digit indices; a chunk
holds up to :data:`CHUNKS_SIZE` files and a new file starts once the current one reaches its size
limit, at an episode boundary)::

    meta/info.json                                   codebase_version "v3.0", fps, features, splits, paths
    meta/stats.json                                  per feature: min, max, mean, std, count, q01..q99
    meta/tasks.parquet                               the task strings (pandas index) and task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: length, file indices, ranges, stats
    data/chunk-{chunk}/file-{file}.parquet           one row per frame: every non-video feature
    videos/observation.images.wrist/chunk-{chunk}/file-{file}.mp4   the wrist frames, episodes back to back

This module holds the names only, so the writer, the reader and the tests spell them once.
"""

from __future__ import annotations

from typing import Any

CODEBASE_VERSION = "v3.0"
"""``info.json`` ``codebase_version`` of the layout written and read here (LeRobot 0.4's)."""
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
CARD_PATH = "README.md"

CHUNKS_SIZE = 1000
"""Files per chunk folder (LeRobot's default)."""
DATA_FILE_MB = 100
"""A data file is closed once it holds this many MB (LeRobot's default)."""
VIDEO_FILE_MB = 200
"""A video file is closed once it holds this many MB (LeRobot's default)."""

STATE = "observation.state"
FORCE = "observation.force"
IMAGE = "observation.images.wrist"
ACTION = "action"
EXECUTED = "executed_action"
"""Feature of a file with executed actions (a noise-injected collection, ``pih collect --noise``, or
a DAgger aggregate): the set-point change the env executed, where ``action`` is the expert's clean
label for the frame (DART)."""
PHASE = "phase"
REWARD = "next.reward"
DONE = "next.done"
INDEX_KEYS: tuple[str, ...] = ("timestamp", "frame_index", "episode_index", "index", "task_index")
"""LeRobot's per-frame bookkeeping columns, in its order."""

KEY_MAP: dict[str, str] = {
    "ee": STATE, "ft": FORCE, "image": IMAGE, "actions": ACTION, "phase": PHASE, "rewards": REWARD, "dones": DONE,
}
"""pih array (:data:`pih.data.schema.ARRAY_KEYS`) -> LeRobot feature."""
NAMES: dict[str, list[str]] = {
    STATE: ["x", "y", "z"],
    FORCE: ["fx", "fy", "fz", "tx", "ty", "tz"],
    ACTION: ["dx", "dy", "dz"],
    EXECUTED: ["dx", "dy", "dz"],
    IMAGE: ["height", "width", "channels"],
}
"""``names`` of each vector and image feature; scalar features have ``names: null``."""
UNITS: dict[str, str] = {
    STATE: "peg-tip position, base frame, m",
    FORCE: "wrist wrench: force N, torque N*m; sensor frame, axes parallel to the base frame",
    ACTION: "set-point change commanded after observing the frame, base frame, m",
    EXECUTED: "set-point change the env executed after the frame (the label plus the injected noise, clipped "
              "to the action bound), base frame, m; only in noise-injected collections",
    IMAGE: "wrist camera RGB frame, uint8",
    PHASE: "index into info.json pih.phase_names of the expert phase that chose the action",
    REWARD: "the environment's reward after the action",
    DONE: "true on an episode's last frame (terminated or truncated)",
}
"""What each feature holds (units and frames as :class:`pih.data.schema.Episode` states them)."""
REQUIRED: dict[str, int] = {STATE: 3, FORCE: 6, ACTION: 3}
"""Vector features an imported dataset must have, with their length."""

TASK = "insert the peg into the hole"
"""The one task of every episode (``task_index`` 0)."""
SPLIT_COLUMN = "split"
"""Episodes-parquet column: ``train``, ``valid``, ``test`` or null (in no mask)."""
OUTCOME_COLUMN = "outcome"
"""Episodes-parquet column: the episode's outcome (:data:`pih.envs.outcomes.OUTCOMES`)."""
DEMO_COLUMN = "pih/demo"
SEED_COLUMN = "pih/seed"
HOLE_COLUMN = "pih/hole_position"
PEAK_FORCE_COLUMN = "pih/peak_force"
PIH_INFO = "pih"
"""``info.json`` key of pih's own block: units, phase names, repo id, the source file's root attributes."""


def index_features() -> dict[str, dict[str, Any]]:
    """LeRobot's bookkeeping features: ``timestamp`` float32 s, the others int64, each shape (1,)."""
    return {key: {"dtype": "float32" if key == "timestamp" else "int64", "shape": [1], "names": None}
            for key in INDEX_KEYS}


def features(image_size: int, video_info: dict[str, Any], executed: bool = False) -> dict[str, dict[str, Any]]:
    """The ``info.json`` features of an exported pih dataset, in column order.

    ``image_size``: side of the square wrist frame, px; ``video_info``: the video's ``info`` block
    (:func:`pih.data.lerobot.video.video_info`); ``executed``: the file has executed actions (noise
    injection, DAgger rollouts), so they get their own feature (:data:`EXECUTED`) after ``action``.
    """
    vector = {key: {"dtype": "float32", "shape": [len(NAMES[key])], "names": list(NAMES[key])}
              for key in (STATE, FORCE, ACTION, EXECUTED)}
    extra = {EXECUTED: vector[EXECUTED]} if executed else {}
    image = {"dtype": "video", "shape": [image_size, image_size, 3], "names": list(NAMES[IMAGE]), "info": video_info}
    scalars = {PHASE: {"dtype": "int64", "shape": [1], "names": None},
               REWARD: {"dtype": "float32", "shape": [1], "names": None},
               DONE: {"dtype": "bool", "shape": [1], "names": None}}
    return {STATE: vector[STATE], FORCE: vector[FORCE], IMAGE: image, ACTION: vector[ACTION], **extra, **scalars,
            **index_features()}


def file_indices(number: int, chunks_size: int = CHUNKS_SIZE) -> tuple[int, int]:
    """``(chunk_index, file_index)`` of the ``number``-th file (0-based) of one kind."""
    return number // chunks_size, number % chunks_size


def video_column(key: str, field: str) -> str:
    """Episodes-parquet column ``videos/<key>/<field>`` (chunk_index, file_index, from/to_timestamp)."""
    return f"videos/{key}/{field}"


def stats_column(key: str, stat: str) -> str:
    """Episodes-parquet column ``stats/<key>/<stat>`` of one episode's statistics."""
    return f"stats/{key}/{stat}"


def split_ranges(counts: dict[str, int]) -> dict[str, str]:
    """info.json ``splits`` for episodes ordered split by split: ``{"train": "0:6", "valid": "6:8", ...}``."""
    ranges, start = {}, 0
    for split, n in counts.items():
        ranges[split] = f"{start}:{start + n}"
        start += n
    return ranges
