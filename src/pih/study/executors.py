"""Run a :class:`~pih.study.tasks.Plan`: a local process pool (default) or a Ray cluster.

Both executors run the same function, :func:`pih.study.tasks.execute`, on the same
:class:`~pih.study.tasks.TaskRun` values (named with the executor, which each task's done marker
records with the node that ran it: ``executor``, ``node``), and the scheduling is shared (:func:`run_plan`): a task
starts once its deps are done; an *exclusive* task (collection, pre-training, features: they use
every core) starts when nothing else runs and nothing else starts beside it; other tasks (a
training, an evaluation) take one core each, ``workers`` at a time. Every task sets its own
thread count, so results do not depend on which executor or worker ran it.

- :class:`LocalExecutor`: ``workers`` spawned processes (OpenGL contexts do not survive
  ``fork``), reused across tasks so torch is imported once per worker; each dies with the main
  process (``PR_SET_PDEATHSIG``), so a killed ``pih reproduce`` leaves no orphan writing files.
- :class:`RayExecutor`: ``ray.init(address)`` (a local Ray instance when no address is given); the
  parallel width is the cluster's CPUs (unless ``--workers`` sets it), an exclusive task asks for
  at most the largest node's CPUs, others for one; a task no live node can run fails at once,
  naming the resource, and a task lost with its node or worker fails with one line (finished
  tasks are kept; the rerun resumes). The study folder must be on a file system every Ray node sees.

On a failed task no new task starts, the running ones finish (their work is kept), and the error
is raised: a :class:`PihError` names the task; anything else keeps its traceback.
"""

from __future__ import annotations

import os
import signal
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Protocol

from pih.errors import PihError
from pih.study.tasks import Plan, TaskRun, execute, task_run
from pih.threads import SMALL_NETWORK_THREADS, exit_with_parent, limit_threads, task_cores

EXECUTORS = ("local", "ray")


class Backend(Protocol):
    """Starts task runs and reports finished ones."""

    def width(self, requested: int | None, default: int) -> int:
        """How many tasks run at once: ``requested`` (``--workers``) when given, else what the
        backend has (a Ray cluster: its CPUs; a local pool: ``default``, this machine's cores)."""

    def submit(self, run: TaskRun) -> Any:
        """Start ``run``; returns a handle."""

    def wait_any(self, handles: list[Any]) -> list[tuple[Any, dict | None, BaseException | None]]:
        """Block until at least one handle finishes; ``(handle, marker, error)`` for each finished."""

    def close(self, abort: bool = False) -> None:
        """Release workers; ``abort`` stops running tasks (they are crash-safe) instead of waiting."""


@dataclass
class Progress:
    """Callbacks of :func:`run_plan`: ``started(name)``, ``finished(name, marker)``."""

    started: Callable[[str], None] = lambda name: None
    finished: Callable[[str, dict], None] = lambda name, marker: None


def run_plan(root: Path, plan: Plan, backend: Backend, workers: int, force: bool = False,
             progress: Progress | None = None) -> dict[str, dict]:
    """Run every task of ``plan.todo`` on ``backend``; returns their done markers by name."""
    progress = progress or Progress()
    graph, finished = plan.graph, set(plan.done)
    pending = [n for n in graph.tasks if n in plan.todo]
    running: dict[Any, str] = {}
    markers: dict[str, dict] = {}
    failure: BaseException | None = None
    while (pending and failure is None) or running:
        if failure is None:
            for name in _startable(plan, pending, finished, running, workers):
                cores = task_cores(graph.tasks[name].exclusive, workers)
                running[backend.submit(task_run(root, plan, name, cores, force))] = name
                pending.remove(name)
                progress.started(name)
        if not running:
            raise RuntimeError(f"tasks {pending} can never start (a dependency is missing)")
        for handle, marker, error in backend.wait_any(list(running)):
            name = running.pop(handle)
            if error is not None:
                failure = failure or _named(name, error)
                continue
            finished.add(name)
            markers[name] = marker or {}
            progress.finished(name, markers[name])
    if failure is not None:
        raise failure
    return markers


def _startable(plan: Plan, pending: list[str], finished: set[str], running: dict[Any, str],
               workers: int) -> list[str]:
    """Tasks to start now: deps done, free cores, exclusive ones alone."""
    tasks = plan.graph.tasks
    if any(tasks[n].exclusive for n in running.values()):
        return []
    ready = [n for n in pending if all(d in finished for d in tasks[n].deps)]
    out: list[str] = []
    free = workers - len(running)
    for name in ready:
        if tasks[name].exclusive:
            if not running and not out:
                return [name]
            continue
        if len(out) < free:
            out.append(name)
    return out


def _named(name: str, error: BaseException) -> BaseException:
    if isinstance(error, PihError):
        return PihError(f"task {name} failed: {str(error).splitlines()[0] if str(error) else type(error).__name__}")
    return error


# ---------------------------------------------------------------------------------------- local
def _init_local_worker(parent: int) -> None:
    exit_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    limit_threads(SMALL_NETWORK_THREADS)


class LocalExecutor:
    """``workers`` spawned processes on this machine."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        self.workers = workers
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                         initializer=_init_local_worker, initargs=(os.getpid(),))

    def width(self, requested: int | None, default: int) -> int:
        """Tasks run at once: the pool's size."""
        return self.workers

    def submit(self, run: TaskRun) -> Future:
        """Start ``run`` in the process pool; its future."""
        return self._pool.submit(execute, replace(run, executor="local"))

    def wait_any(self, handles: list[Future]) -> list[tuple[Future, dict | None, BaseException | None]]:
        """Wait until at least one of ``handles`` finishes; per finished one (handle, result or None,
        error or None)."""
        done, _ = wait(handles, return_when=FIRST_COMPLETED)
        return [(f, None if f.exception() else f.result(), _explain(f.exception())) for f in done]

    def close(self, abort: bool = False) -> None:
        """Shut the pool down: wait for running tasks, or (``abort``) kill the workers."""
        if abort:
            processes = list(getattr(self._pool, "_processes", {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                process.kill()
        else:
            self._pool.shutdown(wait=True, cancel_futures=True)


def _explain(error: BaseException | None) -> BaseException | None:
    from concurrent.futures.process import BrokenProcessPool

    if isinstance(error, BrokenProcessPool):
        return RuntimeError("a worker process died while running this task (a crash or out of memory); "
                            "finished tasks are kept: rerun to continue")
    return error


# ---------------------------------------------------------------------------------------- ray
class RayExecutor:
    """Tasks as Ray remote calls; a local Ray instance with ``workers`` CPUs when ``address`` is None."""

    def __init__(self, workers: int, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as exc:
            raise PihError("--executor ray needs Ray: pip install 'pih[ray]' (or 'ray>=2.9')") from exc
        self.workers = workers
        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            ray.init(**_ray_init_args(workers, address))
        self._remote = ray.remote(max_retries=0)(execute)
        self.cluster_cpus = sum(node_cpus(n) for n in ray.nodes() if n.get("Alive", True))
        """CPUs of every live node together: the study's parallel width unless ``--workers`` sets it."""

    def width(self, requested: int | None, default: int) -> int:
        """Tasks run at once: ``requested``, else the cluster's CPUs (a local instance: ``default``)."""
        return requested or self.cluster_cpus or default

    @property
    def node_cpus(self) -> int:
        """CPUs of the cluster's largest live node now: an exclusive task asks for at most that many
        (asking for more than any node has leaves a Ray task pending forever, without an error).
        Read at each submit, so a large node that has left since the start no longer counts."""
        return largest_node_cpus(self._ray.nodes())

    def submit(self, run: TaskRun) -> Any:
        """Start ``run`` as a Ray task asking for its cores (at most the largest live node's); its object ref."""
        nodes = self._ray.nodes()
        cores = max(1, min(run.cores, largest_node_cpus(nodes) or run.cores))
        check_schedulable(run.task.name, {"CPU": cores}, nodes)
        return self._remote.options(num_cpus=cores).remote(replace(run, executor="ray", cores=cores))

    def wait_any(self, handles: list[Any]) -> list[tuple[Any, dict | None, BaseException | None]]:
        """Wait until one of ``handles`` finishes; per finished one (handle, result or None, error or None)."""
        done, _ = self._ray.wait(handles, num_returns=1)
        out = []
        for ref in done:
            try:
                out.append((ref, self._ray.get(ref), None))
            except Exception as exc:  # noqa: BLE001 - Ray wraps the task's exception
                out.append((ref, None, _explain_ray_error(exc)))
        return out

    def close(self, abort: bool = False) -> None:
        """Shut Ray down if this executor started it."""
        if self._started:
            self._ray.shutdown()


def node_cpus(node: dict) -> int:
    """The CPU count one entry of ``ray.nodes()`` reports."""
    return int(node.get("Resources", {}).get("CPU", 0))


def largest_node_cpus(nodes: list[dict]) -> int:
    """The CPU count of the largest live node in ``ray.nodes()`` (0 when none reports CPUs)."""
    return max((node_cpus(n) for n in nodes if n.get("Alive", True)), default=0)


def check_schedulable(task: str, request: dict[str, float], nodes: list[dict]) -> None:
    """:class:`PihError` naming the resource when no live node of ``nodes`` (``ray.nodes()``)
    has ``request`` (resource -> amount) whole: Ray would keep such a task pending forever."""
    live = [n.get("Resources", {}) for n in nodes if n.get("Alive", True)]
    if any(all(res.get(k, 0) >= v for k, v in request.items()) for res in live):
        return
    short = next(k for k, v in request.items() if not any(res.get(k, 0) >= v for res in live))
    have = max((res.get(short, 0) for res in live), default=0)
    raise PihError(f"task {task} needs {short}={request[short]:g} on one node, but no live node of the Ray cluster "
                   f"has it (largest: {have:g} {short}, {len(live)} live node(s)); add such a node or use --executor local")


LOST = ("NodeDiedError", "WorkerCrashedError", "LocalRayletDiedError", "ObjectLostError", "OwnerDiedError",
        "TaskUnschedulableError", "RaySystemError")
"""Ray errors that mean the task's node or worker went away, not that the task failed."""


def _ray_init_args(workers: int, address: str | None) -> dict:
    env = {k: os.environ[k] for k in ("PIH_CACHE_DIR", "MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
    args: dict[str, Any] = {"address": address, "include_dashboard": False, "log_to_driver": False,
                            "logging_level": "ERROR", "runtime_env": {"env_vars": env}}
    if address is None:
        args.update(num_cpus=workers, object_store_memory=200 * 1024 * 1024)
    return args


def _explain_ray_error(exc: BaseException) -> BaseException:
    """The task's own exception out of Ray's wrapper; a lost node or worker as one line that says
    the finished work is kept."""
    if type(exc).__name__ in LOST:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return PihError(f"lost on the Ray cluster ({type(exc).__name__}: {first[:160]}); finished tasks are kept, "
                        "rerun the same command to resume")
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc


def check_executor(name: str, address: str | None = None) -> None:
    """:class:`PihError` for an unknown executor name or an address without Ray."""
    if name not in EXECUTORS:
        raise PihError(f"unknown executor {name!r}; choose one of: {', '.join(EXECUTORS)}")
    if address and name != "ray":
        raise PihError("--ray-address needs --executor ray")


def make_executor(name: str, workers: int, address: str | None = None) -> LocalExecutor | RayExecutor:
    """``local`` (``workers`` processes) or ``ray``; :class:`PihError` for another name."""
    check_executor(name, address)
    return LocalExecutor(workers) if name == "local" else RayExecutor(workers, address)
