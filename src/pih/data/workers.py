"""Run expert episodes and write their shards, in this process or in spawned worker processes.

Each worker builds its own environment (and with it its own OpenGL context, which would not
survive ``fork``), runs the episodes it is handed and writes each one as a shard, so only a small
:class:`~pih.data.shards.ShardInfo` travels back to the parent. This module imports neither
torch nor h5py, so spawned workers start quickly.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

from pih.data.episodes import episode_seed, make_env, make_expert, run_expert_episode
from pih.data.noise import EpisodeNoise, NoiseInjection
from pih.data.shards import ShardInfo, write_shard
from pih.envs.peg_in_hole import EnvConfig, SimulationError
from pih.expert import ExpertConfig
from pih.threads import environment

START_METHOD = "spawn"
"""Worker start method: OpenGL contexts do not survive ``fork``."""
SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1",
}
"""Environment of worker processes: one thread each, the pool provides the parallelism. llvmpipe's
raster threads come from the parent's ``LP_NUM_THREADS`` (the user's, else
:data:`pih.sim.gl.RASTER_THREADS`, set at ``import pih``)."""


@dataclass(frozen=True)
class Job:
    """What every episode of a collection shares; episode ``i`` adds only its index."""

    folder: Path
    seed: int
    hole: str
    env_config: EnvConfig
    expert_config: ExpertConfig
    noise: NoiseInjection | None = None
    """Noise injected into the executed actions (DART); None: the expert's actions as they are."""


class EpisodeRunner:
    """An env and an expert that run episode ``index`` of a :class:`Job` and write its shard."""

    def __init__(self, job: Job) -> None:
        self.job = job
        self.env = make_env(job.env_config)
        self.expert = make_expert(self.env, job.expert_config)

    def __call__(self, index: int) -> ShardInfo:
        """Run episode ``index`` (its env seed from :func:`episode_seed`) and write its shard; the
        shard's summary. ``RuntimeError`` when the simulation became unstable."""
        seed = episode_seed(self.job.seed, index)
        try:
            noise = EpisodeNoise(self.job.noise, self.job.seed, index) if self.job.noise is not None else None
            episode = run_expert_episode(self.env, self.expert, seed, self.job.hole, noise)
        except SimulationError as exc:
            raise RuntimeError(f"episode {index} (env seed {seed}) became unstable: {exc}") from exc
        write_shard(self.job.folder, index, episode)
        return ShardInfo(index, episode.outcome, episode.num_samples)

    def close(self) -> None:
        """Close the env."""
        self.env.close()


def run_episodes(job: Job, indices: Sequence[int], workers: int) -> Iterator[ShardInfo]:
    """Run episodes ``indices`` and yield their :class:`ShardInfo` as they finish (any order).

    With one worker the episodes run in this process; with more, in a pool of spawned processes.
    Stopping the iteration early (an exception, Ctrl-C) terminates the pool; finished shards stay.
    """
    if not indices:
        return iter(())
    workers = min(workers, len(indices))
    return _run_inline(job, indices) if workers == 1 else _run_pool(job, indices, workers)


def _run_inline(job: Job, indices: Sequence[int]) -> Iterator[ShardInfo]:
    runner = EpisodeRunner(job)
    try:
        for index in indices:
            yield runner(index)
    finally:
        runner.close()


def _run_pool(job: Job, indices: Sequence[int], workers: int) -> Iterator[ShardInfo]:
    with environment(SINGLE_THREAD_ENV):  # while the workers start
        pool = mp.get_context(START_METHOD).Pool(workers, initializer=_init_worker, initargs=(job,))
    try:
        yield from pool.imap_unordered(_run_in_worker, indices, chunksize=1)
    except BaseException:
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()


# --------------------------------------------------------- inside a worker
_JOB: Job | None = None
_RUNNER: EpisodeRunner | None = None
"""The worker process's job and runner (unset in the parent)."""


def _init_worker(job: Job) -> None:
    global _JOB
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _JOB = job


def _run_in_worker(index: int) -> ShardInfo:
    """Run one episode; the runner is built on the first task, so a failure to build it (no
    OpenGL, say) reaches the parent as that task's error instead of respawning workers forever."""
    global _RUNNER
    if _RUNNER is None:
        assert _JOB is not None, "worker not initialised"
        _RUNNER = EpisodeRunner(_JOB)
    return _RUNNER(index)


def default_workers() -> int:
    """The cores this process may use (:func:`pih.threads.parallel_workers`)."""
    from pih.threads import parallel_workers

    return parallel_workers()
