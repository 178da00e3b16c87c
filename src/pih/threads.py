"""How many threads each kind of work gets (one place for the project's thread policy).

- Small networks (frozen-encoder training, rollouts in parallel workers): one torch thread; on a
  2-core machine with anything else running, 2 threads made small MLPs 5-40x slower.
- Large convolutions (feature extraction, a deployed policy waiting in a control loop): every
  core this process may run on (:func:`available_cores`).

Every thread count of the project comes from here: :data:`SMALL_NETWORK_THREADS` (frozen-encoder
training, evaluation workers, the study's ordinary tasks), :func:`parallel_workers` (processes
of ``pih eval`` and ``pih reproduce``), :func:`task_cores` (an exclusive study task gets every
worker's core), :func:`deployment_threads` (a deployed policy). Two functions apply a count to
torch and to the BLAS/OpenMP pools a process starts later: :func:`limit_threads` for the rest
of a process that does only that work (a pool worker's initialiser), :func:`thread_limit` for one
block of work in a process that goes on to other work (an in-process evaluation, a study task, a
CLI command called as a function), which puts torch's count and the environment back after it.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Iterator

SMALL_NETWORK_THREADS = 1
"""Torch threads of small-network work: frozen-encoder training, rollouts, ordinary study tasks."""


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (None: leave them as they are), then restore."""
    if n is None:
        yield
        return
    import torch

    saved = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(saved)


def parallel_workers(requested: int | None = None) -> int:
    """Worker processes for parallel evaluation chunks or study tasks: ``requested`` when given
    (>= 1), else every core this process may use."""
    return requested if requested else available_cores()


def task_cores(exclusive: bool, workers: int) -> int:
    """Cores a study task may use: an exclusive one (collection, pre-training, features) runs alone
    on every worker's core; the others one each."""
    return max(1, workers) if exclusive else SMALL_NETWORK_THREADS


def deployment_threads() -> int:
    """Intra-op threads of a deployed policy: every core this process may run on (a control loop
    waits for its action, so the policy may use the whole machine while it runs)."""
    return available_cores()


def training_threads(finetune: bool) -> int | None:
    """Torch threads of ``pih train``: :data:`SMALL_NETWORK_THREADS` with the frozen encoder (a
    small MLP on cached features); None (torch's default, every core) when fine-tuning the encoder."""
    return None if finetune else SMALL_NETWORK_THREADS


THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
"""The environment variables that size the BLAS/OpenMP pools a process (or its children) starts."""


def limit_threads(n: int) -> None:
    """Use ``n`` threads for torch (if imported) and for BLAS/OpenMP pools started later, for the
    rest of this process and in the processes it starts (the variables stay set)."""
    for var in THREAD_ENV:
        os.environ[var] = str(n)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)


def exit_with_parent(parent: int) -> None:
    """In a worker process: ask Linux to SIGKILL it when its parent dies (``PR_SET_PDEATHSIG``;
    no-op elsewhere), and exit now if ``parent`` (the pid that started it) is already gone. A
    pool's idle worker otherwise waits on its queue forever once a signal killed the parent."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
        except OSError:
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


@contextlib.contextmanager
def environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the block (and the processes it starts), then put each back
    as it was: its old value, or absent."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@contextlib.contextmanager
def thread_limit(n: int | None) -> Iterator[None]:
    """Run the block as :func:`limit_threads` would (None: leave everything as it is), then put the
    environment variables (set, or absent) and torch's thread count back as they were.

    When the block is what imports torch, torch is left with the count it would have taken at
    import from the restored environment (``OMP_NUM_THREADS`` when set, else every core this
    process may use), not the block's ``n``.
    """
    if n is None:
        yield
        return
    omp = os.environ.get("OMP_NUM_THREADS")
    saved_torch = sys.modules["torch"].get_num_threads() if "torch" in sys.modules else None
    try:
        with environment({var: str(n) for var in THREAD_ENV}):
            if "torch" in sys.modules:
                sys.modules["torch"].set_num_threads(n)
            yield
    finally:
        if "torch" in sys.modules:
            if saved_torch is None:
                saved_torch = int(omp) if omp and omp.isdigit() and int(omp) > 0 else available_cores()
            sys.modules["torch"].set_num_threads(saved_torch)
