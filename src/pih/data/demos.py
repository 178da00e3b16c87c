"""Demonstrations: collect expert episodes into the HDF5 file, resume, validate and read it.

:func:`collect` is ``pih collect``. It runs episode ``i`` with an env seed derived from
``(seed, i)`` only, on as many spawned workers as there are cores; each finished episode is a
shard in ``<out>.partial/`` (written atomically); when all exist, the HDF5 file is written to a
temporary name, renamed onto ``out`` and the shards are deleted. An interrupted collection
loses at most the episodes in flight, and ``resume=True`` finishes it to the same content an
uninterrupted run writes, whatever the number of workers.

The reader API (:func:`open_demos`, :func:`load_split`, :func:`content_hash`) and the episode
recorder (:func:`run_expert_episode`) are re-exported here; see :mod:`pih.data.hdf5` for the layout.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from tqdm import tqdm

from pih.data.episodes import episode_seed, run_expert_episode
from pih.data.hdf5 import DemoFile, SplitArrays, content_hash, load_split, open_demos, root_attrs, write_demos
from pih.data.noise import NoiseInjection
from pih.data.schema import SPLITS, Episode
from pih.data.shards import (
    MANIFEST, ShardInfo, clear_partial, locked, make_manifest, partial_dir, read_manifest, read_shard,
    SETTINGS, remove_partial, scan_shards, settings_mismatch, shard_path, write_manifest,
)
from pih.data.workers import Job, default_workers, run_episodes
from pih.envs.outcomes import OUTCOMES
from pih.envs.peg_in_hole import EnvConfig
from pih.errors import PihError, is_integer
from pih.expert import ExpertConfig
from pih.io import atomic_path

__all__ = [
    "CollectSummary", "DemoFile", "Episode", "SplitArrays", "collect", "content_hash", "episode_seed",
    "load_split", "open_demos", "run_expert_episode",
]

HOLE_MODES: tuple[str, ...] = ("fixed", "random")


@dataclass(frozen=True)
class CollectSummary:
    """What :func:`collect` produced."""

    out: Path
    episodes: int
    outcomes: dict[str, int]
    """Number of demos per outcome, every outcome of :data:`~pih.envs.outcomes.OUTCOMES` listed."""
    samples: int
    """Recorded steps over all demos."""
    splits: dict[str, int]
    """Demos per mask (successful demos only)."""
    collected: int
    """Episodes run by this call (the rest came from shards of an interrupted run)."""
    reused: int
    discarded: int
    """Corrupt or partial shard files found and deleted (their episodes were run again)."""
    seconds: float
    """Wall time of the call, s."""
    file_bytes: int

    @property
    def demos_per_minute(self) -> float:
        """Episodes run by this call per minute of its wall time."""
        return 60.0 * self.collected / self.seconds if self.seconds > 0 else 0.0

    @property
    def bytes_per_demo(self) -> float:
        """File size per episode of the file, bytes."""
        return self.file_bytes / max(1, self.episodes)

    def line(self) -> str:
        """One human-readable line: episodes, outcome counts, samples, time, speed, size, splits."""
        counts = ", ".join(f"{k} {v}" for k, v in self.outcomes.items() if v)
        splits = "/".join(str(self.splits[s]) for s in SPLITS)
        resumed = f" ({self.reused} resumed, {self.discarded} discarded)" if self.reused or self.discarded else ""
        return (f"{self.episodes} episodes ({counts}), {self.samples} samples; collected {self.collected}{resumed} "
                f"in {self.seconds:.1f} s ({self.demos_per_minute:.0f} demos/min); {self.out} "
                f"{self.file_bytes / 1e6:.1f} MB ({self.bytes_per_demo / 1e3:.1f} kB/demo); "
                f"train/valid/test {splits}")


def collect(
    out: Path,
    episodes: int,
    seed: int = 0,
    hole: str = "fixed",
    workers: int | None = None,
    resume: bool = False,
    force: bool = False,
    env_config: EnvConfig | None = None,
    expert_config: ExpertConfig | None = None,
    progress: bool = True,
    noise: NoiseInjection | None = None,
) -> CollectSummary:
    """Collect ``episodes`` expert demonstrations into the HDF5 file ``out``.

    ``hole``: ``"fixed"`` (the training location, the paper's setting) or ``"random"``.
    ``noise``: inject noise into the executed actions (DART, :mod:`pih.data.noise`); the labels
    stay the expert's clean actions.
    ``workers``: processes (default: all cores). An existing ``out`` or ``<out>.partial`` is
    refused unless ``resume`` (finish it; settings must match) or ``force`` (start over and
    replace ``out`` at the end). Bad settings raise :class:`PihError` before anything is written.
    """
    start = time.perf_counter()
    out = Path(out)
    env_config = env_config or EnvConfig()
    expert_config = expert_config or ExpertConfig()
    workers = _check_settings(episodes, seed, hole, workers, resume, force, env_config)
    episodes, seed = int(episodes), int(seed)  # a numpy integer as a plain one: the manifest is JSON
    noise_dict = noise.to_dict() if noise is not None and noise.active else None
    manifest = make_manifest({"episodes": episodes, "seed": seed, "hole": hole, "env_config": env_config.to_dict(),
                              "expert_config": dataclasses.asdict(expert_config), "noise": noise_dict})
    folder = partial_dir(out)
    mode = _prepare(out, folder, manifest, resume, force)
    if mode == "complete":
        return _summary_of_file(out, start)
    job = Job(folder=folder, seed=seed, hole=hole, env_config=env_config, expert_config=expert_config,
              noise=noise if noise_dict else None)
    seeds = {i: episode_seed(seed, i) for i in range(episodes)}
    with locked(folder):
        _start_or_check(folder, manifest, mode)
        shards, discarded = scan_shards(folder, seeds)
        todo = [i for i in range(episodes) if i not in shards]
        with _drop_if_empty(folder):
            shards.update(_collect_missing(job, todo, workers, len(shards), episodes, progress))
        _assemble(out, folder, seeds, root_attrs(seed, episodes, hole, env_config, manifest["expert_config"], noise_dict))
        remove_partial(folder)
    return _summary(out, shards, len(todo), episodes - len(todo), len(discarded), start)


# ------------------------------------------------------------------ settings
def _check_settings(episodes: Any, seed: Any, hole: Any, workers: Any, resume: bool, force: bool,
                    env_config: EnvConfig) -> int:
    """Validate the settings; returns the number of workers to use."""
    if not is_integer(episodes) or episodes < 1:
        raise PihError(f"invalid setting: episodes must be a positive integer, got {episodes!r}")
    if not is_integer(seed) or seed < 0:
        raise PihError(f"invalid setting: seed must be an integer >= 0, got {seed!r}")
    if hole not in HOLE_MODES:
        raise PihError(f"invalid setting: unknown hole mode {hole!r}; use one of {', '.join(HOLE_MODES)}")
    if workers is not None and (not is_integer(workers) or workers < 1):
        raise PihError(f"invalid setting: workers must be an integer >= 1, got {workers!r}")
    if resume and force:
        raise PihError("use either --resume (finish a collection) or --force (start over), not both")
    if not env_config.observe_image:
        raise PihError("invalid setting: demonstrations record the wrist image; use an env config with observe_image=True")
    return default_workers() if workers is None else int(workers)


# ------------------------------------------------------ existing outputs
def _prepare(out: Path, folder: Path, manifest: dict[str, Any], resume: bool, force: bool) -> str:
    """Decide what to do with existing outputs, refusing what the flags do not allow; writes nothing.

    Returns ``"fresh"`` (nothing there), ``"force"`` (start over), ``"resume"`` (shards to finish)
    or ``"complete"`` (``out`` is already the requested dataset).
    """
    if out.exists() and not out.is_file():
        raise PihError(f"{out} exists and is not a file; choose another --out")
    if force:
        return "force"
    if folder.exists():
        _check_resumable(folder, manifest, resume)
        return "resume"
    if out.exists():
        _check_complete(out, manifest, resume)
        return "complete"
    return "fresh"


def _start_or_check(folder: Path, manifest: dict[str, Any], mode: str) -> None:
    """With the folder locked: write a new manifest, or check the one being resumed is still there."""
    if mode == "resume":
        if not (folder / MANIFEST).is_file():
            raise PihError(f"the collection in {folder} finished or was removed meanwhile; rerun the command")
        return
    clear_partial(folder)
    write_manifest(folder, manifest)


def _check_resumable(folder: Path, manifest: dict[str, Any], resume: bool) -> None:
    if not resume:
        raise PihError(f"{folder} holds an unfinished collection; rerun with --resume to finish it "
                       "or --force to start over")
    found = read_manifest(folder)
    differ = settings_mismatch(found, manifest)
    if differ:
        was = ", ".join(f"{k}={found.get(k)!r}" for k in differ if k not in ("env_config", "expert_config"))
        raise PihError(f"cannot resume {folder}: its {', '.join(differ)} differ from this run's"
                       f"{f' (it has {was})' if was else ''}; rerun with its settings or use --force to start over")


def _check_complete(out: Path, manifest: dict[str, Any], resume: bool) -> None:
    """Refuse an existing ``out`` unless it is a complete pih dataset of the same settings and ``resume``."""
    try:
        with open_demos(out) as demos:
            found = _settings_of(demos)
    except PihError as exc:
        raise PihError(f"refusing to overwrite {out}: {exc}; use --force to replace it") from exc
    if not resume:
        raise PihError(f"{out} already exists; use --force to replace it")
    differ = settings_mismatch(found, manifest)
    if differ:
        raise PihError(f"{out} is a finished collection with other {', '.join(differ)}; use --force to replace it")


def _settings_of(demos: DemoFile) -> dict[str, Any]:
    attrs = demos.attrs
    found = {key: attrs.get(key) for key in SETTINGS}
    return json.loads(json.dumps(found))


# ------------------------------------------------------------- collecting
def _collect_missing(job: Job, todo: list[int], workers: int, done: int, total: int,
                     progress: bool) -> dict[int, ShardInfo]:
    """Run the episodes in ``todo`` with a progress bar on stderr; returns their shard infos."""
    found: dict[int, ShardInfo] = {}
    with tqdm(total=total, initial=done, desc="collect", unit="demo", file=sys.stderr, disable=not progress,
              dynamic_ncols=True) as bar:
        for info in run_episodes(job, todo, workers):
            found[info.index] = info
            bar.update(1)
    return found


@contextlib.contextmanager
def _drop_if_empty(folder: Path) -> Iterator[None]:
    """If collecting fails before any episode is finished, remove the shard folder again, so the
    next run starts afresh instead of asking for --resume."""
    try:
        yield
    except BaseException:
        if not any(folder.glob("episode_*.npz")):
            with contextlib.suppress(OSError, PihError):
                remove_partial(folder)
        raise


def _assemble(out: Path, folder: Path, seeds: dict[int, int], attrs: dict[str, Any]) -> None:
    """Write the HDF5 file from the shards, in index order, to a temporary file renamed onto ``out``."""
    for stale in out.parent.glob(f".tmp-{out.name}.*"):  # left by a run killed while assembling
        stale.unlink(missing_ok=True)
    with atomic_path(out) as tmp:
        write_demos(tmp, _shard_episodes(folder, seeds), attrs)
        tmp.chmod(_default_file_mode())  # the temporary file is private (0600); the dataset is not


def _default_file_mode() -> int:
    """0666 less the umask: the mode ``open()`` would give a new file."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _shard_episodes(folder: Path, seeds: dict[int, int]) -> Iterator[tuple[int, Episode]]:
    for index in range(len(seeds)):
        episode = read_shard(shard_path(folder, index), index, seeds[index])
        if episode is None:
            raise PihError(f"shard {shard_path(folder, index)} vanished or was corrupted while collecting; "
                           "rerun with --resume")
        yield index, episode


# --------------------------------------------------------------- summary
def _summary(out: Path, shards: dict[int, ShardInfo], collected: int, reused: int, discarded: int,
             start: float) -> CollectSummary:
    with open_demos(out) as demos:
        splits = {s: len(demos.split(s)) for s in SPLITS}
    outcomes = {o: sum(1 for s in shards.values() if s.outcome == o) for o in OUTCOMES}
    return CollectSummary(
        out=out, episodes=len(shards), outcomes=outcomes, samples=sum(s.num_samples for s in shards.values()),
        splits=splits, collected=collected, reused=reused, discarded=discarded,
        seconds=time.perf_counter() - start, file_bytes=out.stat().st_size,
    )


def _summary_of_file(out: Path, start: float) -> CollectSummary:
    """The summary of an already complete file (a resume with nothing left to do)."""
    with open_demos(out) as demos:
        shards = {i: ShardInfo(i, demos.outcome(n), demos.num_samples(n)) for i, n in enumerate(demos.demos)}
    return _summary(out, shards, 0, len(shards), 0, start)
