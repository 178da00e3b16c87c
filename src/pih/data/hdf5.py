"""The demonstration file in robomimic's layout (format version 1): writer, validating reader, hash.

Layout (``docs/ARCHITECTURE.md``)::

    /                      attrs: pih_format, format_version, seed, episodes, hole, env_config (JSON),
                                  expert_config (JSON), mujoco_version, pih_version, phase_names (JSON)
    /data                  attrs: total, env_args (JSON, robomimic style)
    /data/demo_<i>         attrs: num_samples, outcome, seed, hole_position (3,), peak_force
    /data/demo_<i>/obs/{image,ft,ee}, actions, phase, rewards, dones
    /mask/{train,valid,test}   (n,) bytes: names of successful demos, 60/20/20 by episode

The reader opens files read-only and turns every problem (not HDF5, truncated, not a pih file,
another format version, a missing key, damaged metadata, NaN or infinite values in an array it
reads) into a one-line :class:`~pih.errors.PihError`.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import h5py
import mujoco
import numpy as np

from pih.data.schema import (
    ARRAY_KEYS, DEMO_ATTRS, ENV_TYPE, FORMAT, FORMAT_VERSION, OPTIONAL_KEYS, ROOT_ATTRS, SPLITS, SUCCESS, Episode,
    dataset_path, demo_index, demo_name, step_dtypes,
)
from pih.data.splits import split_demos
from pih.envs import ENV_ID
from pih.envs.peg_in_hole import PHASES, EnvConfig
from pih.errors import PihError

IMAGE_CHUNK_STEPS = 64
"""Frames per image chunk: a whole demo of the expert (about 30 steps) is one chunk (<= 0.7 MB)."""
GZIP_LEVEL = 4
"""gzip level of the image datasets (level 9 is 5x slower for 15 % less)."""
_DEMO_RE = re.compile(r"^demo_\d+$")


# ---------------------------------------------------------------------- writer
def root_attrs(seed: int, episodes: int, hole: str, env_config: EnvConfig, expert_config: dict,
               noise: dict | None = None) -> dict[str, Any]:
    """The root attributes of a file collected with these settings (plus ``git_commit`` and
    ``torch_version`` where known: collection runs no torch, but every artefact names it).
    ``noise``: the collection's :class:`pih.data.noise.NoiseInjection` as a dict, when active."""
    import pih
    from pih.provenance import git_commit, torch_version

    attrs = {
        "pih_format": FORMAT, "format_version": FORMAT_VERSION, "seed": int(seed), "episodes": int(episodes),
        "hole": hole, "env_config": json.dumps(env_config.to_dict()), "expert_config": json.dumps(expert_config),
        "mujoco_version": mujoco.__version__, "pih_version": pih.__version__, "phase_names": json.dumps(list(PHASES)),
    }
    optional = {"git_commit": git_commit(), "torch_version": torch_version(),
                "noise": json.dumps(noise) if noise else None}
    return attrs | {k: v for k, v in optional.items() if v}


def env_args(env_config: EnvConfig, noise: dict | None = None) -> dict[str, Any]:
    """robomimic's ``env_args``: how to rebuild the environment the demos come from; a noisy
    collection adds ``pih_collection.noise`` (the env itself is the same)."""
    args = {"env_name": ENV_ID, "type": ENV_TYPE, "env_kwargs": {"config": env_config.to_dict()}}
    if noise:
        args["pih_collection"] = {"noise": noise}
    return args


def write_demos(path: Path, episodes: Iterable[tuple[int, Episode]], attrs: dict[str, Any],
                masks: dict[str, list[str]] | None = None) -> dict[str, str]:
    """Write a demonstration file at ``path`` (a new file; callers write a temporary path and rename).

    ``episodes`` yields ``(index, episode)`` (collection yields them in index order; any order
    writes the same file) and is consumed one at a time, so only one episode is in memory.
    ``attrs`` are the root attributes (:func:`root_attrs`). The masks split the ``full`` demos with
    the file's seed, unless ``masks`` gives them (split -> demo names, as an imported dataset
    states them). Returns the outcome of every demo by name.
    """
    env_config = EnvConfig.from_dict(json.loads(attrs["env_config"]))
    outcomes: dict[str, str] = {}
    with h5py.File(path, "w") as f:
        f.attrs.update(attrs)
        data = f.create_group("data")
        total = 0
        for index, episode in episodes:
            _write_demo(data, demo_name(index), episode)
            outcomes[demo_name(index)] = episode.outcome
            total += episode.num_samples
        data.attrs["total"] = total
        noise = json.loads(attrs["noise"]) if "noise" in attrs else None
        data.attrs["env_args"] = json.dumps(env_args(env_config, noise))
        _write_masks(f, outcomes, int(attrs["seed"]), masks)
    return outcomes


def _write_demo(data: h5py.Group, name: str, episode: Episode) -> None:
    group = data.create_group(name)
    group.attrs.update({
        "num_samples": episode.num_samples, "outcome": episode.outcome, "seed": int(episode.seed),
        "hole_position": np.asarray(episode.hole_position, dtype=np.float64), "peak_force": float(episode.peak_force),
    })
    for key, array in episode.arrays().items():
        if key == "image":
            chunks = (min(len(array), IMAGE_CHUNK_STEPS), *array.shape[1:])
            group.create_dataset(dataset_path(key), data=array, chunks=chunks, compression="gzip",
                                 compression_opts=GZIP_LEVEL)
        else:
            group.create_dataset(dataset_path(key), data=array)
    for key, array in episode.optional_arrays().items():
        group.create_dataset(key, data=array)


def _write_masks(f: h5py.File, outcomes: dict[str, str], seed: int, given: dict[str, list[str]] | None) -> None:
    successful = [name for name, outcome in outcomes.items() if outcome == SUCCESS]
    if given is None:
        splits = split_demos(successful, seed)
    else:
        splits = {split: sorted(given.get(split, []), key=demo_index) for split in SPLITS}
    masks = f.create_group("mask")
    for split, names in splits.items():
        masks.create_dataset(split, data=np.array([n.encode() for n in names], dtype="S16"), shape=(len(names),))


# ---------------------------------------------------------------------- reader
@dataclass(frozen=True)
class SplitArrays:
    """The samples of one split, concatenated over its demos in mask order.

    - ``arrays``: short key (``ee``, ``ft``, ``image``, ``actions``, ``phase``, ...) -> (N, ...) array,
      dtypes as stored (image uint8 (N, 60, 60, 3); ft, ee, actions float32).
    - ``episode`` (N,) int64: episode index ``i`` of ``demo_<i>`` each sample comes from.
    - ``step`` (N,) int64: time step of each sample within its episode.
    - ``starts`` (E+1,) int64: demo ``j`` is rows ``starts[j]:starts[j+1]``.
    - ``demos``: the E demo names.
    """

    arrays: dict[str, np.ndarray]
    episode: np.ndarray
    step: np.ndarray
    starts: np.ndarray
    demos: list[str]

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def __len__(self) -> int:
        return int(self.starts[-1])

    @property
    def num_episodes(self) -> int:
        """Number of demos E in the split."""
        return len(self.demos)


class DemoFile:
    """A validated, read-only demonstration file; use :func:`open_demos` (a context manager)."""

    def __init__(self, path: Path, handle: h5py.File) -> None:
        self.path = path
        self._f = handle
        self._attrs = _decoded_attrs(path, handle.attrs)
        self.env_config: EnvConfig = _env_config(path, self._attrs["env_config"])
        """The env config the demos were collected with."""
        self.demos: list[str] = sorted(handle["data"].keys(), key=demo_index)
        """All demo names (successful or not) in episode order."""

    @property
    def attrs(self) -> dict[str, Any]:
        """Root attributes; ``env_config``, ``expert_config`` and ``phase_names`` decoded from JSON."""
        return dict(self._attrs)

    @property
    def phase_names(self) -> list[str]:
        """The phase labels the ``phase`` arrays index (root attribute ``phase_names``)."""
        return list(self._attrs["phase_names"])

    def split(self, name: str) -> list[str]:
        """Demo names in mask ``name`` (``train``, ``valid`` or ``test``)."""
        if name not in SPLITS:
            raise PihError(f"unknown split {name!r}; use one of {', '.join(SPLITS)}")
        return [n.decode() for n in self._read(f"mask/{name}")]

    def outcome(self, name: str) -> str:
        """The outcome attribute of demo ``name``."""
        return str(self._group(name).attrs["outcome"])

    def outcome_counts(self) -> dict[str, int]:
        """Number of demos per outcome (only outcomes that occur)."""
        counts: dict[str, int] = {}
        for name in self.demos:
            counts[self.outcome(name)] = counts.get(self.outcome(name), 0) + 1
        return counts

    def num_samples(self, name: str) -> int:
        """Recorded steps T of demo ``name``."""
        return int(self._group(name).attrs["num_samples"])

    def array(self, name: str, key: str) -> np.ndarray:
        """Array ``key`` (short name, see :data:`~pih.data.schema.ARRAY_KEYS`) of demo ``name``, (T, ...)."""
        if key not in ARRAY_KEYS:
            raise PihError(f"unknown key {key!r}; use one of {', '.join(ARRAY_KEYS)}")
        return self._read(f"data/{name}/{dataset_path(key)}")

    def has_optional(self, name: str, key: str) -> bool:
        """Whether demo ``name`` holds the optional array ``key`` (:data:`~pih.data.schema.OPTIONAL_KEYS`),
        without reading it."""
        return key in self._group(name)

    def episode(self, name: str) -> Episode:
        """Every array and attribute of demo ``name``."""
        group = self._group(name)
        return Episode(
            **{key: self.array(name, key) for key in ARRAY_KEYS}, outcome=str(group.attrs["outcome"]),
            hole_position=np.asarray(group.attrs["hole_position"], dtype=np.float64), seed=int(group.attrs["seed"]),
            peak_force=float(group.attrs.get("peak_force", np.nan)),
            **{key: self._read(f"data/{name}/{key}") for key in OPTIONAL_KEYS if key in group},
        )

    def close(self) -> None:
        """Close the HDF5 file."""
        self._f.close()

    def __enter__(self) -> "DemoFile":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _group(self, name: str) -> h5py.Group:
        if name not in self._f["data"]:
            raise PihError(f"dataset {self.path} has no demo {name!r}")
        return self._f["data"][name]

    def _read(self, key: str) -> np.ndarray:
        try:
            array = self._f[key][()]
        except (OSError, KeyError) as exc:
            raise PihError(f"dataset {self.path} is corrupt: cannot read {key} ({_first_line(exc)}); recollect it") from exc
        if array.dtype.kind == "f" and not np.isfinite(array).all():  # training would only say it diverged
            raise PihError(f"dataset {self.path} is corrupt: {key} holds NaN or infinite values; recollect it")
        return array


def open_demos(path: str | Path) -> DemoFile:
    """Open and validate a demonstration file read-only; a one-line PihError names any problem.

    A file validated before in this process, unchanged on disk since (:func:`file_identity`), is
    not walked again: the walk over 1000 demos is 2.3 s on the AVX2 VM, and a study's worker opens
    the same file for each network whose controller reads keys it has not read yet.
    """
    path = Path(path)
    identity = file_identity(path)
    handle = _open_hdf5(path)
    try:
        if identity is None or identity not in _VALIDATED:
            _validate(path, handle)
            if identity is not None and identity == file_identity(path):  # unchanged while it was walked
                _VALIDATED.add(identity)
        return DemoFile(path, handle)
    except PihError:
        handle.close()
        raise
    except (OSError, KeyError, RuntimeError, ValueError, TypeError, AttributeError) as exc:
        handle.close()  # h5py's errors on damaged metadata, or attributes and masks of the wrong type
        raise PihError(f"dataset {path} is corrupt or malformed ({type(exc).__name__}: {_first_line(exc)}); "
                       "recollect it") from exc
    except BaseException:
        handle.close()
        raise


_VALIDATED: set[tuple] = set()
"""Identities (:func:`file_identity`) of the demonstration files this process has validated."""


def file_identity(path: Path) -> tuple | None:
    """The file as it is on disk: (resolved path, device, inode, size, modification time in ns);
    None if it cannot be stat'ed. Any rewrite, append or replacement changes it."""
    try:
        resolved = path.resolve()
        st = resolved.stat()
    except (OSError, RuntimeError):  # RuntimeError: a symbolic link loop (Python < 3.13)
        return None
    return (str(resolved), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def load_split(path: str | Path, split: str, keys: Sequence[str] = ("ee", "ft", "actions")) -> SplitArrays:
    """Concatenate arrays ``keys`` over the demos of mask ``split``; images only if ``"image"`` is asked.

    Returns :class:`SplitArrays`: per key an (N, ...) array, N the split's samples (``image``
    (N, S, S, 3) uint8; ``ft`` (N, 6) float32 N, N*m; ``ee`` and ``actions`` (N, 3) float32 m, base
    frame), plus each sample's ``episode`` and ``step`` (N,) and the demos' ``starts`` (E+1,)."""
    unknown = [k for k in keys if k not in ARRAY_KEYS]
    if unknown:
        raise PihError(f"unknown key(s) {', '.join(map(repr, unknown))}; use some of {', '.join(ARRAY_KEYS)}")
    with open_demos(path) as demos:
        names = demos.split(split)
        lengths = np.array([demos.num_samples(n) for n in names], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        arrays = {key: _concat(demos, names, key, starts) for key in keys}
    episode = np.repeat(np.array([demo_index(n) for n in names], dtype=np.int64), lengths)
    step = np.arange(int(starts[-1]), dtype=np.int64) - np.repeat(starts[:-1], lengths)
    return SplitArrays(arrays=arrays, episode=episode, step=step, starts=starts, demos=names)


def _concat(demos: DemoFile, names: list[str], key: str, starts: np.ndarray) -> np.ndarray:
    shape, dtype = step_dtypes(demos.env_config.scene.image_size)[key]
    out = np.empty((int(starts[-1]), *shape), dtype=dtype)
    for j, name in enumerate(names):
        out[starts[j]:starts[j + 1]] = demos.array(name, key)
    return out


# ------------------------------------------------------------------ validation
def _open_hdf5(path: Path) -> h5py.File:
    if not path.exists():
        raise PihError(f"dataset {path} does not exist; collect one with pih collect")
    if not path.is_file():
        raise PihError(f"dataset {path} is not a file")
    if not h5py.is_hdf5(path):
        raise PihError(f"dataset {path} is not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise PihError(f"dataset {path} is truncated or corrupt (HDF5: {_first_line(exc)}); recollect it") from exc


def _validate(path: Path, f: h5py.File) -> None:
    if "pih_format" not in f.attrs or _text(f.attrs["pih_format"]) != FORMAT:
        raise PihError(f"{path} is an HDF5 file but not a pih demonstration file (no pih_format={FORMAT!r} attribute)")
    version = f.attrs.get("format_version")
    if version is None or int(version) != FORMAT_VERSION:
        raise PihError(f"dataset {path} has format_version {version}; this pih reads version {FORMAT_VERSION} "
                       "(recollect it with this pih, or use the pih version that wrote it)")
    _require(path, [f"attribute /{a}" for a in ROOT_ATTRS if a not in f.attrs])
    _require(path, [k for k in ("data", *(f"mask/{s}" for s in SPLITS)) if k not in f])
    _require(path, [f"attribute /data/{a}" for a in ("total", "env_args") if a not in f["data"].attrs])
    image_size = _env_config(path, _text(f.attrs["env_config"])).scene.image_size
    names = set()
    for name, group in f["data"].items():
        _validate_demo(path, name, group, image_size)
        names.add(name)
    seen: dict[str, str] = {}
    for split in SPLITS:
        listed = [n.decode() for n in f[f"mask/{split}"][()]]
        _require(path, [f"data/{n} (listed in mask/{split})" for n in listed if n not in names])
        for n in listed:  # a demo in two splits would be trained on and then tested on
            if n in seen:
                raise PihError(f"dataset {path}: {n} is listed in mask/{seen[n]} and mask/{split}; the splits must "
                               "not share a demo")
            seen[n] = split


def _validate_demo(path: Path, name: str, group: Any, image_size: int) -> None:
    if not _DEMO_RE.match(name) or not isinstance(group, h5py.Group):
        raise PihError(f"dataset {path} has an unexpected entry data/{name}; it is not a pih demonstration file")
    _require(path, [f"attribute data/{name}/{a}" for a in DEMO_ATTRS if a not in group.attrs])
    t = int(group.attrs["num_samples"])
    for key, (shape, dtype) in step_dtypes(image_size).items():
        full = f"data/{name}/{dataset_path(key)}"
        _require(path, [full] if dataset_path(key) not in group else [])
        ds = group[dataset_path(key)]
        if ds.shape != (t, *shape) or ds.dtype != dtype:
            raise PihError(f"dataset {path}: {full} has shape {ds.shape} {ds.dtype}, expected {(t, *shape)} {dtype}")
    shape, dtype = step_dtypes(image_size)["actions"]
    for key in OPTIONAL_KEYS:
        ds = group.get(key)
        if ds is not None and (ds.shape != (t, *shape) or ds.dtype != dtype):
            raise PihError(f"dataset {path}: data/{name}/{key} has shape {ds.shape} {ds.dtype}, "
                           f"expected {(t, *shape)} {dtype}")


def _require(path: Path, missing: list[str]) -> None:
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise PihError(f"dataset {path} misses key {missing[0]}{more}; it is incomplete, recollect it with pih collect")


def _env_config(path: Path, value: Any) -> EnvConfig:
    try:
        d = value if isinstance(value, dict) else json.loads(value)
        return EnvConfig.from_dict(d)
    except (ValueError, TypeError) as exc:
        raise PihError(f"dataset {path} has an unreadable env_config attribute ({_first_line(exc)})") from exc


def _decoded_attrs(path: Path, attrs: h5py.AttributeManager) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in attrs.items():
        value = _text(value) if isinstance(value, (str, bytes)) else value
        if key in ("env_config", "expert_config", "phase_names", "noise"):
            try:
                value = json.loads(value)
            except ValueError as exc:
                raise PihError(f"dataset {path} has an unreadable {key} attribute ({_first_line(exc)})") from exc
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


# ---------------------------------------------------------------- content hash
HASH_EXCLUDED_ATTRS: frozenset[str] = frozenset({
    "pih_version", "mujoco_version", "torch_version", "git_commit", "python", "machine", "created_at",
    "imported_from",
})
"""Root attributes :func:`content_hash` leaves out: the provenance of the writing process (package
versions, source commit, interpreter, host, time of writing, the dataset folder a file was imported
from), which differs between two writes of the same content (another checkout, a resumed run on an
upgraded install, an export imported back) without changing it."""
_JSON_ATTRS = frozenset({"env_config", "expert_config", "phase_names", "env_args"})
"""Attributes holding JSON text: hashed by their decoded value (key order and spacing do not count)."""


def content_hash(path: str | Path) -> str:
    """SHA-256 of a demonstration file's content: every dataset (path, dtype, shape, values) and
    every attribute of every group and dataset (path, name, value), in path and name order.

    Attributes are content: the root's ``seed``, ``episodes``, ``hole``, ``env_config``,
    ``expert_config``, ``phase_names``, format; ``/data``'s ``total`` and ``env_args``; each demo's
    ``seed``, ``hole_position``, ``outcome``, ``peak_force`` and ``num_samples``; any attribute a
    later writer adds. Only :data:`HASH_EXCLUDED_ATTRS` at the root (``pih_version``,
    ``mujoco_version``, ``torch_version``, ``git_commit``, ``python``, ``machine``,
    ``created_at``, ``imported_from``) are left out. Values are hashed, not bytes: compression,
    chunking, HDF5 layout, string storage (fixed or variable length) and the key order of JSON
    attributes do not count.
    Two collections with the same settings hash equal at any worker count and after a resume;
    used to check determinism and resume.
    """
    h = hashlib.sha256()
    with open_demos(path) as demos:
        for name, obj in _objects(demos._f):
            for key in sorted(obj.attrs):
                if name == "/" and key in HASH_EXCLUDED_ATTRS:
                    continue
                _feed(h, f"@{name}|{key}".encode())
                _feed(h, _attr_bytes(key, obj.attrs[key]))
            if isinstance(obj, h5py.Dataset):
                array = np.ascontiguousarray(obj[()])
                _feed(h, f"{name}|{array.dtype.str}|{array.shape}".encode())
                _feed(h, array.tobytes())
    return h.hexdigest()


def _feed(h: Any, payload: bytes) -> None:
    """Length-prefixed, so no two sequences of fields hash alike."""
    h.update(f"{len(payload)}:".encode())
    h.update(payload)


def _attr_bytes(key: str, value: Any) -> bytes:
    """A canonical encoding of an attribute value: text (JSON decoded and re-encoded sorted),
    numbers by type and value, arrays by dtype, shape and bytes."""
    if isinstance(value, (str, bytes)):
        text = _text(value)
        if key in _JSON_ATTRS:
            try:
                text = json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"))
            except ValueError:
                pass
        return b"s" + text.encode()
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SUO":
            return b"l" + json.dumps([_text(v) for v in value.ravel().tolist()]).encode()
        array = np.ascontiguousarray(value)
        return f"a{array.dtype.str}{array.shape}".encode() + array.tobytes()
    item = value.item() if isinstance(value, np.generic) else value
    if isinstance(item, bool):
        return f"b{item}".encode()
    if isinstance(item, int):
        return f"i{item}".encode()
    if isinstance(item, float):
        return f"f{item.hex()}".encode()
    return f"r{item!r}".encode()


def _objects(f: h5py.File) -> list[tuple[str, h5py.HLObject]]:
    """The root (as ``/``) and every group and dataset below it, in path order."""
    found: list[tuple[str, h5py.HLObject]] = []
    f.visititems(lambda name, obj: found.append((name, obj)))
    return [("/", f), *sorted(found, key=lambda item: item[0])]
