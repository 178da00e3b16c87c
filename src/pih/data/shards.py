"""Crash-safe storage of a collection in progress: one ``.npz`` shard per finished episode.

A collection writing ``demos.hdf5`` keeps its episodes in ``demos.hdf5.partial/``:

- ``manifest.json``: the settings of the collection (episodes, seed, hole, env and expert config);
  a resume with other settings is refused.
- ``episode_000123.npz``: episode 123, written atomically (temporary file, then rename), so a
  process killed mid-write leaves only a ``.tmp-*`` file that the next run deletes.

The final HDF5 file is assembled from the shards only when all exist; it is never open while
episodes are collected, so a SIGKILL cannot corrupt it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from pih.data.schema import ARRAY_KEYS, FORMAT, FORMAT_VERSION, OPTIONAL_KEYS, Episode
from pih.errors import PihError
from pih.io import atomic_path, read_json, write_json

try:
    import fcntl
except ImportError:  # not POSIX: no locking
    fcntl = None  # type: ignore[assignment]

MANIFEST = "manifest.json"
PARTIAL_FORMAT = f"{FORMAT}-partial"
_SHARD_RE = re.compile(r"^episode_(\d{6,})\.npz$")
_META_KEYS = ("index", "seed", "outcome", "hole_position", "peak_force")
SETTINGS = ("format_version", "episodes", "seed", "hole", "env_config", "expert_config", "noise", "mujoco_version",
            "pih_version")
"""Manifest fields that must match for a resume (other versions could simulate other episodes)."""


@dataclass(frozen=True)
class ShardInfo:
    """What a valid shard holds, without its arrays."""

    index: int
    outcome: str
    num_samples: int


def partial_dir(out: Path) -> Path:
    """The shard folder of a collection writing ``out``: ``<out>.partial``."""
    return out.with_name(out.name + ".partial")


def shard_path(folder: Path, index: int) -> Path:
    """``<folder>/episode_<index:06d>.npz``."""
    return folder / f"episode_{index:06d}.npz"


# ---------------------------------------------------------------------- shards
def write_shard(folder: Path, index: int, episode: Episode) -> Path:
    """Write ``episode`` as the shard of episode ``index``, atomically; returns its path."""
    target = shard_path(folder, index)
    meta = {
        "index": np.int64(index), "seed": np.int64(episode.seed), "outcome": np.str_(episode.outcome),
        "hole_position": np.asarray(episode.hole_position, dtype=np.float64),
        "peak_force": np.float64(episode.peak_force),
    }
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as f:  # a file object, so numpy does not append ".npz" to the name
            np.savez_compressed(f, **episode.arrays(), **episode.optional_arrays(), **meta)
    return target


def read_shard(path: Path, index: int, seed: int) -> Episode | None:
    """The episode in shard ``path`` if it is complete and belongs to episode ``index`` with env
    seed ``seed``; ``None`` for a missing, truncated, corrupt or foreign shard."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not set(ARRAY_KEYS) | set(_META_KEYS) <= set(z.files) <= set(ARRAY_KEYS) | set(_META_KEYS) | set(OPTIONAL_KEYS):
                return None
            data = {key: z[key] for key in z.files}  # reading checks each member's CRC
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error):
        return None
    if int(data["index"]) != index or int(data["seed"]) != seed:
        return None
    episode = Episode(
        **{key: data[key] for key in ARRAY_KEYS}, outcome=str(data["outcome"]),
        hole_position=data["hole_position"], seed=int(data["seed"]), peak_force=float(data["peak_force"]),
        **{key: data[key] for key in OPTIONAL_KEYS if key in data},
    )
    try:
        episode.check()
    except ValueError:
        return None
    return episode


def scan_shards(folder: Path, seeds: dict[int, int]) -> tuple[dict[int, ShardInfo], list[Path]]:
    """Validate the shards in ``folder`` against ``seeds`` (episode index -> env seed).

    Returns the valid shards by index, and the files that were discarded (deleted): corrupt or
    partial shards, shards of indices outside ``seeds`` and leftover temporary files.
    """
    valid: dict[int, ShardInfo] = {}
    discarded: list[Path] = []
    for path in sorted(folder.iterdir()):
        if path.name == MANIFEST:
            continue
        match = _SHARD_RE.match(path.name)
        index = int(match.group(1)) if match else -1
        canonical = index in seeds and path == shard_path(folder, index)
        episode = read_shard(path, index, seeds[index]) if canonical else None
        if episode is None:
            path.unlink(missing_ok=True)
            discarded.append(path)
        else:
            valid[index] = ShardInfo(index, episode.outcome, episode.num_samples)
    return valid, discarded


def is_own_file(path: Path) -> bool:
    """Whether ``path`` (in a shard folder) is one pih writes: a shard, the manifest or a temp file."""
    return path.is_file() and (path.name == MANIFEST or bool(_SHARD_RE.match(path.name)) or path.name.startswith(".tmp-"))


def clear_partial(folder: Path) -> None:
    """Delete the shards, manifest and temporary files of a shard folder, keeping the folder;
    refuses (PihError) if it holds anything pih did not write."""
    if not folder.exists():
        return
    if not folder.is_dir():
        raise PihError(f"{folder} exists and is not a folder of pih shards; move it away")
    foreign = [p.name for p in folder.iterdir() if not is_own_file(p)]
    if foreign:
        raise PihError(f"{folder} holds files pih did not write ({', '.join(sorted(foreign)[:3])}); remove it by hand")
    for path in folder.iterdir():
        path.unlink()


def remove_partial(folder: Path) -> None:
    """Delete a shard folder (see :func:`clear_partial`)."""
    clear_partial(folder)
    folder.rmdir()


@contextlib.contextmanager
def locked(folder: Path) -> Iterator[None]:
    """Create ``folder`` and hold an exclusive lock on it, so two collections cannot write the same
    shards; the kernel releases it when the process dies, even by SIGKILL."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder, os.O_RDONLY)
    except OSError as exc:
        raise PihError(f"cannot create {folder} ({exc.strerror}); choose another --out") from exc
    try:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise PihError(f"another pih collect is writing {folder}; wait for it or stop it") from None
        yield
    finally:
        os.close(fd)  # also releases the lock


# -------------------------------------------------------------------- manifest
def make_manifest(settings: dict[str, Any]) -> dict[str, Any]:
    """The manifest of a collection with ``settings`` (episodes, seed, hole, env and expert config);
    the format and package versions are added."""
    import mujoco

    import pih

    manifest = {"pih_format": PARTIAL_FORMAT, "format_version": FORMAT_VERSION, **settings,
                "mujoco_version": mujoco.__version__, "pih_version": pih.__version__}
    return json.loads(json.dumps(manifest))  # tuples -> lists, as read back


def write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """Create ``folder`` and write its manifest atomically."""
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / MANIFEST, manifest)


def read_manifest(folder: Path) -> dict[str, Any]:
    """The manifest of a shard folder, or a one-line PihError if it is missing or not pih's."""
    if not (folder / MANIFEST).is_file():
        raise PihError(f"{folder} has no {MANIFEST}, so it is not a pih collection in progress; use --force to start over")
    manifest = read_json(folder / MANIFEST, what="collection manifest")
    if not isinstance(manifest, dict) or manifest.get("pih_format") != PARTIAL_FORMAT:
        raise PihError(f"{folder / MANIFEST} is not a pih collection manifest; use --force to start over")
    return manifest


def settings_mismatch(found: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """Names of the :data:`SETTINGS` fields that differ between two manifests."""
    return [key for key in SETTINGS if found.get(key) != wanted.get(key)]

