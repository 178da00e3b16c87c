"""The study as a graph of cached tasks: collect, pretrain, features, train X, eval X.

Keys. A task's key is the SHA-256 of its kind, its settings (``params``), the keys of the tasks
it reads (``deps``) and :data:`TASK_VERSION`; paths never enter it, so a moved results folder keeps
its cache. A changed setting changes the key of that task and of everything downstream of it, and
of nothing else.

Store (under the study root, ``results/`` by default)::

    .tasks/<task>.json           done marker: key, deps' keys, the task's result; written last
    .tasks/<task>.started.json   key and node of an attempt in progress (a crash leaves it behind)
    .tasks/<task>.lock           flock held while the task runs (released by the kernel on death)
    .tasks/log.jsonl             one JSON line per event (start, done, skip, fail)
    data/ runs/ evals/           the outputs, at fixed names the report reads

A task is done when its marker holds the current key and its output exists. Outputs are written
by the task kinds' own crash-safe writers (``collect`` and ``train`` resume exactly from where a
killed run stopped; evaluation records are one atomic file), and the marker only after them, so a
SIGKILL at any point loses at most the work in flight and a rerun skips everything finished. A
rerun whose key differs from an interrupted attempt's starts that output over (``force``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from pih.errors import PihError
from pih.io import atomic_path, locked, read_json, remove_stale_in, write_json
from pih.policies.encoder_store import ENCODER_DIR
from pih.policies.registry import get_controller
from pih.provenance import git_commit
from pih.study.paper_table import CONTROLLER_ORDER, HORIZONS, network_id, paper_row
from pih.study.presets import CONFOUNDER_CONTROLLERS, StudySettings

TASK_VERSION = 2
"""Bump when a task kind's computation changes in a way its params do not show."""
EPISODES_PER_COLLECT_WORKER = 25
"""A collection spawns a worker per this many episodes (at most one per core): a spawned worker
costs about as much to start as 25 expert episodes take; the data do not depend on it."""
STORE = ".tasks"
LOG = "log.jsonl"


# ---------------------------------------------------------------------------------------- graph
@dataclass(frozen=True)
class Task:
    """One unit of cached work. ``output`` is relative to the study root ('' for tasks whose
    output is a global cache file, named in their result's ``path``)."""

    name: str
    kind: str
    params: Mapping[str, Any]
    deps: tuple[str, ...] = ()
    output: str = ""
    exclusive: bool = False
    """Uses every core (collection workers, torch threads): runs alone."""
    meta: Mapping[str, Any] = field(default_factory=dict)
    """Labels for the report (network ID, protocol, ...); not part of the key."""


@dataclass(frozen=True)
class Network:
    """A trained controller of the study: paper ID (``2.4``, or ``eef``), controller, horizon, seed,
    and for the confounder rows beyond the paper an ``encoder`` other than the study's or a
    checkpoint ``select`` other than ``horizon`` (see :mod:`pih.study.presets`)."""

    network_id: str
    controller: str
    horizon: int
    seed: int
    encoder: str | None = None
    """Frozen encoder weights of a confounder row (None: the study's ``encoder_weights``)."""
    select: str = "horizon"
    """Checkpoint selection (:data:`pih.train.SELECTIONS`)."""
    remedy: str | None = None
    """A remedy row's :class:`pih.study.remedies.Remedy` name (None: the paper's recipe)."""

    @property
    def variant(self) -> str:
        """``''`` for the paper's networks, ``enc-<weights>`` or ``select-1step`` for confounder rows,
        ``remedy-<name>`` for remedy rows."""
        if self.remedy is not None:
            return f"remedy-{self.remedy}"
        if self.encoder is not None:
            return f"enc-{self.encoder}"
        return "select-1step" if self.select == "one_step" else ""

    @property
    def row_id(self) -> str:
        """The report's row ID: the paper ID, with ``@<variant>`` for a confounder row."""
        return f"{self.network_id}@{self.variant}" if self.variant else self.network_id

    @property
    def run_name(self) -> str:
        """Folder under ``runs/``: ``2.4_resnet+ft`` (``_seed1`` ... for further seeds, ``_enc-random``
        ... for confounder rows), ``eef``."""
        base = "eef" if self.controller == "eef" else f"{self.network_id}_{self.controller}"
        base = f"{base}_{self.variant}" if self.variant else base
        return base if self.seed == 0 else f"{base}_seed{self.seed}"

    @property
    def goal_independent(self) -> bool:
        """Whether the controller works without the absolute position ``ee`` (Table 2's column,
        which a test checks against the controller registry; EEf reads ee)."""
        return self.controller != "eef" and paper_row(self.network_id).goal_independent


@dataclass
class Graph:
    """Tasks by name, in a topological order (every task after its deps)."""

    tasks: dict[str, Task] = field(default_factory=dict)

    def add(self, task: Task) -> Task:
        """Add ``task`` after its deps (which must be in the graph already); returns it. ``ValueError`` otherwise."""
        missing = [d for d in task.deps if d not in self.tasks]
        if missing or task.name in self.tasks:
            raise ValueError(f"task {task.name}: duplicate or unknown deps {missing}")
        self.tasks[task.name] = task
        return task

    def keys(self) -> dict[str, str]:
        """Every task's key (deps first, so theirs are known)."""
        keys: dict[str, str] = {}
        for task in self.tasks.values():
            keys[task.name] = task_key(task, {d: keys[d] for d in task.deps})
        return keys


def task_key(task: Task, dep_keys: Mapping[str, str]) -> str:
    """SHA-256 (hex) of the task's kind, params, its deps' keys and :data:`TASK_VERSION`."""
    blob = {"kind": task.kind, "params": task.params, "deps": dict(sorted(dep_keys.items())),
            "version": TASK_VERSION}
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()


def networks(settings: StudySettings, selection: Sequence[str] | None = None) -> list[Network]:
    """The 21 networks of Table 2 (x ``settings.seeds``), restricted to paper IDs in ``selection``."""
    out = []
    for seed in range(settings.seeds):
        for k in HORIZONS:
            for controller in CONTROLLER_ORDER:
                nid = network_id(controller, k)
                if selection is None or nid in selection:
                    out.append(Network(nid, controller, k, seed))
    return out


def confounder_networks(settings: StudySettings, selection: Sequence[str] | None = None) -> list[Network]:
    """Rows beyond the paper that measure the study's confounders (empty unless
    ``settings.confounders``): each goal-independent controller of ``CONFOUNDER_CONTROLLERS`` at
    every K and seed with each encoder of ``confounder_encoders``, and at K > 1 with checkpoints
    selected by the 1-step valid loss."""
    if not settings.confounders:
        return []
    out = []
    for seed in range(settings.seeds):
        for k in HORIZONS:
            for controller in CONFOUNDER_CONTROLLERS:
                nid = network_id(controller, k)
                if selection is not None and nid not in selection:
                    continue
                out += [Network(nid, controller, k, seed, encoder=e) for e in settings.confounder_encoder_list]
                if k > 1:
                    out.append(Network(nid, controller, k, seed, select="one_step"))
    return out


def remedy_networks(settings: StudySettings, selection: Sequence[str] | None = None) -> list[Network]:
    """The remedy rows (:mod:`pih.study.remedies`): each remedy of ``settings.remedies`` for each
    goal-independent controller of ``CONFOUNDER_CONTROLLERS`` at each horizon of
    the remedy's horizons and every seed."""
    from pih.study.remedies import get_remedy

    out = []
    for seed in range(settings.seeds):
        for k in sorted({k for r in settings.remedies for k in get_remedy(r).horizons}):
            for controller in CONFOUNDER_CONTROLLERS:
                nid = network_id(controller, k)
                if selection is None or nid in selection:
                    out += [Network(nid, controller, k, seed, remedy=r) for r in settings.remedies
                            if k in get_remedy(r).horizons]
    return out


def _train_params(s: StudySettings, net: Network) -> dict:
    image = get_controller(net.controller).image
    params = {"controller": net.controller, "horizon": net.horizon, "seed": net.seed,
              "encoder_weights": (net.encoder or s.encoder_weights) if image else None,
              "epochs": s.eef_epochs if not image else s.epochs, "patience": s.patience,
              "batch_size": s.batch_size, "lr": s.lr, "hidden": s.hidden}
    if net.select != "horizon":  # only then: the paper's networks keep their keys
        params["select"] = net.select
    if net.remedy is not None:
        from pih.study.remedies import get_remedy

        params.update(get_remedy(net.remedy).train)
    return params


def eval_params(s: StudySettings, hole: Any, episodes: int | None = None, peg_offset: Any = None,
                batch: int | None = None, trace: str | None = None) -> dict:
    """The :class:`pih.evaluate.EvalSettings` of a study evaluation, as a dict (plus the
    study's condition set when it is not ideal)."""
    return {"episodes": episodes or s.episodes, "hole": hole, "seed": s.eval_seed,
            "batch": batch or s.eval_batch, "max_steps": s.max_steps,
            "peg_offset": None if peg_offset is None else list(peg_offset), "trace": trace or s.trace,
            **conditions_params(s)}


def conditions_params(s: StudySettings) -> dict:
    """``{"conditions": name, "condition_set": its definition}`` for a non-ideal condition set,
    else nothing: the ideal study's collection and evaluation keys stay what they were before
    condition sets existed, and a set whose definition changes (``real`` gaining ``tilt``) gets new
    keys instead of reusing results made under the old one."""
    if s.conditions == "ideal":
        return {}
    from pih.envs.conditions import get_conditions

    definition = {k: v for k, v in get_conditions(s.conditions).to_dict().items() if k not in ("name", "description")}
    return {"conditions": s.conditions, "condition_set": definition}


def pretrain_conditions(s: StudySettings) -> dict:
    """The study's condition set (:func:`conditions_params`) for its ``sim`` pre-training when the
    set randomises the look (``visual``, ``real``): the encoder is then pre-trained on images
    rendered under that condition, each with its own drawn look, as a study in that world would
    do; otherwise nothing (the ideal encoder, shared, keys unchanged: the other sets change what
    the F/T sensor reads or how the peg moves, not what the pretext images show, bar a tilted
    peg's lean of at most 2 degrees)."""
    from pih.envs.conditions import pretext_env_config

    return conditions_params(s) if pretext_env_config(s.conditions) is not None else {}


def build_graph(s: StudySettings, selection: Sequence[str] | None = None,
                weights_files: Mapping[str, Path] | None = None) -> Graph:
    """The study's tasks: data, encoder, EEf, the selected networks, their evaluations.
    ``weights_files``: encoder weights given as files (``{"imagenet": path}`` for
    ``s.imagenet_sha256``), which a ``weights`` task copies into the study folder."""
    g = Graph()
    collect_params = {"episodes": s.demos, "seed": s.collect_seed, "hole": "fixed", **conditions_params(s)}
    g.add(Task("collect", "collect", collect_params,
               output="data/demos.hdf5", exclusive=True))
    if s.imagenet_sha256:
        source = (weights_files or {}).get("imagenet")
        sha = s.imagenet_sha256
        g.add(Task("weights-imagenet", "weights", {"spec": "imagenet", "sha256": sha},
                   output=f"{ENCODER_DIR}/imagenet-{sha[:16]}.pth", meta={"source": str(source) if source else None}))
    enc_deps = {s.encoder_weights: _encoder_tasks(g, s, s.encoder_weights)}
    nets = networks(s, selection)
    extra = confounder_networks(s, selection)
    remedied = remedy_networks(s, selection)
    for seed in sorted({n.seed for n in nets + extra + remedied}):
        eef = Network("eef", "eef", 1, seed)
        _train_task(g, s, eef, ())
        _eval_task(g, s, eef, "fixed")
    for net in nets + extra:
        encoder = net.encoder or s.encoder_weights
        if encoder not in enc_deps:
            enc_deps[encoder] = _encoder_tasks(g, s, encoder)
        eef_dep = (f"train/{Network('eef', 'eef', 1, net.seed).run_name}",) if net.horizon > 1 else ()
        _train_task(g, s, net, enc_deps[encoder] + eef_dep)
        if not net.goal_independent:
            _eval_task(g, s, net, "fixed")
        _eval_task(g, s, net, "random")
        if net.controller == "resnet" and net.seed == 0 and not net.variant:
            _eval_task(g, s, net, "trajectory")
    for net in remedied:
        _remedy_tasks(g, s, net, enc_deps[s.encoder_weights])
    if s.reference:
        g.add(Task("eval/expert/random", "eval", {**eval_params(s, "random", trace="all"), "policy": "expert"},
                   output="evals/expert.random.json",
                   meta={"network_id": "expert", "row_id": "expert", "variant": "", "controller": "expert",
                         "horizon": None, "seed": 0, "run": None, "protocol": "random"}))
    return g


PRETRAINED: tuple[str, ...] = ("sim", "ssl")
"""Encoder weights the study pre-trains itself (a ``pretrain`` task: ``sim`` or ``ssl`` objective)."""


def _encoder_tasks(g: Graph, s: StudySettings, encoder: str) -> tuple[str, ...]:
    """The pretrain (when the study builds the weights) and features tasks of ``encoder``; the
    study's own encoder keeps the plain names ``pretrain`` and ``features``."""
    suffix = "" if encoder == s.encoder_weights else f"-{encoder}"
    deps: tuple[str, ...] = ("collect",)
    if f"weights-{encoder}" in g.tasks:
        deps += (f"weights-{encoder}",)
    elif encoder in PRETRAINED:
        params = {"seed": 0, **pretrain_conditions(s)} if encoder == "sim" else {"seed": 0, "objective": encoder}
        g.add(Task(f"pretrain{suffix}", "pretrain", params, exclusive=True))
        deps += (f"pretrain{suffix}",)
    g.add(Task(f"features{suffix}", "features", {"encoder_weights": encoder}, deps, exclusive=True))
    return deps + (f"features{suffix}",)


COLLECT_KEYS: frozenset[str] = frozenset({"episodes", "seed", "hole", "noise", "expert", "conditions", "condition_set"})
"""The parameters a ``collect`` task reads (:func:`_collect`)."""


def check_collect_settings(settings: Mapping[str, Any], what: str) -> None:
    """:class:`PihError` naming ``what`` unless a ``collect`` task reads every key of ``settings``
    (a remedy's ``collect``) and knows its expert: anything else would be dropped silently, the
    demonstrations collected without it."""
    from pih.force_expert import FORCE_AWARE

    unknown = sorted(set(settings) - COLLECT_KEYS)
    if unknown:
        raise PihError(f"{what}: unknown collection setting {unknown[0]!r}; known: {', '.join(sorted(COLLECT_KEYS))}")
    if settings.get("expert", "scripted") not in ("scripted", FORCE_AWARE):
        raise PihError(f"{what}: unknown expert {settings['expert']!r}; choose scripted or {FORCE_AWARE}")


def _remedy_tasks(g: Graph, s: StudySettings, net: Network, study_encoder: tuple[str, ...]) -> None:
    """A remedy row's data (its own collection and features when it changes the demonstrations),
    its training (a ``train`` task, or a ``dagger`` task whose round 0 is the study's own network
    when nothing else changes) and its randomised-hole evaluation."""
    from pih.study.remedies import get_remedy

    remedy = get_remedy(net.remedy or "")
    deps = study_encoder
    if remedy.data_name is not None:
        check_collect_settings(remedy.collect, f"remedy {remedy.name!r}")
        data = f"collect-{remedy.data_name}"
        if data not in g.tasks:
            g.add(Task(data, "collect", {"episodes": s.demos, "seed": s.collect_seed, "hole": "fixed", **remedy.collect,
                                         **conditions_params(s)},
                       output=f"data/demos-{remedy.data_name}.hdf5", exclusive=True))
            pre = tuple(d for d in study_encoder if d.startswith(("pretrain", "weights-")))
            g.add(Task(f"features@{remedy.data_name}", "features", {"encoder_weights": s.encoder_weights},
                       (data, *pre), exclusive=True))
        deps = (data, *(d for d in study_encoder if d.startswith(("pretrain", "weights-"))),
                f"features@{remedy.data_name}")
    eef = (f"train/{Network('eef', 'eef', 1, net.seed).run_name}",) if net.horizon > 1 else ()
    if not remedy.dagger:
        _train_task(g, s, net, deps + eef, data=deps[0])
    else:
        base = Network(net.network_id, net.controller, net.horizon, net.seed)
        round0 = (f"train/{base.run_name}",) if not remedy.collect and not remedy.train and \
            f"train/{base.run_name}" in g.tasks else ()
        from pih.study.remedies import dagger_settings

        g.add(Task(f"train/{net.run_name}", "dagger",
                   {**_train_params(s, net), "dagger": dagger_settings(remedy, s.demos, s.max_steps)},
                   deps + eef + round0, output=f"runs/{net.run_name}", meta=_meta(net)))
    _eval_task(g, s, net, "random")


def _meta(net: Network, **extra: Any) -> dict:
    return {"network_id": net.network_id, "row_id": net.row_id, "variant": net.variant,
            "controller": net.controller, "horizon": net.horizon, "seed": net.seed, "encoder": net.encoder,
            "select": net.select, "run": f"runs/{net.run_name}", **extra}


def _train_task(g: Graph, s: StudySettings, net: Network, deps: tuple[str, ...], data: str = "collect") -> None:
    deps = (data,) + tuple(d for d in deps if d != data)
    g.add(Task(f"train/{net.run_name}", "train", _train_params(s, net), deps, output=f"runs/{net.run_name}",
               meta=_meta(net)))


def data_input(ctx: "Context") -> Path:
    """The demonstration file a task reads: its first ``collect`` dependency's output."""
    name = next(d for d in ctx.run.task.deps if d.startswith("collect"))
    return ctx.input(name)


def _eval_task(g: Graph, s: StudySettings, net: Network, protocol: str) -> None:
    if protocol == "trajectory":
        params = eval_params(s, "fixed", episodes=1, peg_offset=s.trajectory_offset, batch=1, trace="all")
    else:
        params = eval_params(s, protocol)
    g.add(Task(f"eval/{net.run_name}/{protocol}", "eval", {**params, "policy": "checkpoint"},
               (f"train/{net.run_name}",), output=f"evals/{net.run_name}.{protocol}.json",
               meta=_meta(net, protocol=protocol)))


# ---------------------------------------------------------------------------------------- store
def safe_name(name: str) -> str:
    """A task name as a file name (``/`` -> ``__``)."""
    return name.replace("/", "__")


@dataclass(frozen=True)
class Store:
    """The ``.tasks`` folder of a study root."""

    root: Path

    @property
    def folder(self) -> Path:
        """The store's folder, ``<root>/.tasks``."""
        return self.root / STORE

    def marker(self, name: str) -> Path:
        """The done marker file of task ``name``."""
        return self.folder / f"{safe_name(name)}.json"

    def started(self, name: str) -> Path:
        """The started marker file of task ``name``."""
        return self.folder / f"{safe_name(name)}.started.json"

    def read_marker(self, name: str) -> dict | None:
        """The done marker of ``name``, or None when there is none (or it is unreadable, or not a JSON object)."""
        path = self.marker(name)
        try:
            marker = json.loads(path.read_text()) if path.is_file() else None
        except (OSError, json.JSONDecodeError):
            return None
        return marker if isinstance(marker, dict) else None

    def is_done(self, task: Task, key: str) -> bool:
        """Finished with this key, and its output still there."""
        marker = self.read_marker(task.name)
        if marker is None or marker.get("key") != key:
            return False
        return self.output_exists(task, marker)

    def output_exists(self, task: Task, marker: Mapping[str, Any]) -> bool:
        """Whether the task's output (its folder, or the path its result names) is still there; an
        output named ``*.json`` (an evaluation record) must also hold a JSON object, so a damaged
        one (truncated, emptied, edited) makes its task run again instead of stopping the report."""
        if task.output:
            path = self.root / task.output
            if path.suffix == ".json" and path.is_file():
                try:
                    return isinstance(json.loads(path.read_bytes()), dict)
                except (OSError, ValueError):
                    return False
            return path.exists()
        path = (marker.get("result") or {}).get("path")
        return path is None or Path(path).exists()

    def started_key(self, name: str) -> str | None:
        """The key recorded in ``name``'s started marker, or None."""
        try:
            return json.loads(self.started(name).read_text()).get("key")
        except (OSError, json.JSONDecodeError, AttributeError):
            return None

    def log(self, event: str, task: str, key: str, **extra: Any) -> None:
        """Append one event line to ``log.jsonl`` (one ``write`` call; a reader skips a torn last line)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        line = json.dumps({"time": _now(), "event": event, "task": task, "key": key, "pid": os.getpid(), **extra})
        fd = os.open(self.folder / LOG, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, (line + "\n").encode())
        finally:
            os.close(fd)

    def events(self) -> list[dict]:
        """Every complete line of the log, oldest first."""
        path = self.folder / LOG
        if not path.is_file():
            return []
        out = []
        for line in path.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    def lock(self, name: str, blocking: bool = True) -> contextlib.AbstractContextManager[bool]:
        """Hold the flock of ``name`` (yields False when ``blocking`` is off and it is taken)."""
        return locked(self.folder / f"{safe_name(name)}.lock", blocking)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


# ---------------------------------------------------------------------------------------- running
@dataclass(frozen=True)
class TaskRun:
    """What a worker needs to run one task: the task, its key, its deps' outputs and keys."""

    root: Path
    task: Task
    key: str
    dep_keys: Mapping[str, str]
    inputs: Mapping[str, Path]
    """Absolute output path of every dep (the cache file's path for cache tasks)."""
    cores: int = 1
    force: bool = False
    executor: str = "inline"
    """The executor that submitted the run (``local``, ``ray``; ``inline`` when called directly);
    the done marker records it beside the node that ran the task."""


@dataclass(frozen=True)
class Context:
    """Handed to a task kind: where to write (``out``), what to read, how many cores."""

    run: TaskRun
    out: Path
    resume: bool

    @property
    def params(self) -> Mapping[str, Any]:
        """The task's parameters."""
        return self.run.task.params

    @property
    def cores(self) -> int:
        """Cores the task may use."""
        return self.run.cores

    def input(self, name: str) -> Path:
        """The output path of dependency ``name``."""
        return self.run.inputs[name]


KINDS: dict[str, Callable[[Context], dict]] = {}
"""Task kinds by name; each returns a JSON-able result stored in the done marker."""


def kind(name: str) -> Callable[[Callable[[Context], dict]], Callable[[Context], dict]]:
    """Decorator: register the function as the task kind ``name`` in :data:`KINDS`."""
    def register(fn: Callable[[Context], dict]) -> Callable[[Context], dict]:
        KINDS[name] = fn
        return fn
    return register


def execute(run: TaskRun) -> dict:
    """Run one task unless it is already done; returns its done marker. Safe to call from any
    process (local pool, Ray): concurrent calls for one task serialise on its lock."""
    from pih.threads import thread_limit

    store, task = Store(run.root), run.task
    with store.lock(task.name):
        if not run.force and store.is_done(task, run.key):
            store.log("skip", task.name, run.key)
            return store.read_marker(task.name) or {}
        resume = not run.force and store.started_key(task.name) == run.key
        write_json(store.started(task.name), {"key": run.key, "time": _now(), "node": _node()})
        store.marker(task.name).unlink(missing_ok=True)  # the output is about to change under it
        store.log("start", task.name, run.key, resume=resume, cores=run.cores)
        start = time.perf_counter()
        try:
            with thread_limit(run.cores):
                result = KINDS[task.kind](Context(run, run.root / task.output if task.output else run.root, resume))
        except BaseException as exc:
            store.log("fail", task.name, run.key, error=f"{type(exc).__name__}: {exc}".splitlines()[0])
            raise
        marker = {"task": task.name, "kind": task.kind, "key": run.key, "params": dict(task.params),
                  "deps": dict(run.dep_keys), "output": task.output, "result": result,
                  "git_commit": git_commit(), "finished_at": _now(),
                  "duration_s": round(time.perf_counter() - start, 3),
                  "executor": run.executor, "node": _node()}
        write_json(store.marker(task.name), marker)
        store.started(task.name).unlink(missing_ok=True)
        store.log("done", task.name, run.key, duration_s=marker["duration_s"])
        return marker


def _node() -> str:
    """Where this process runs, found from the process itself (not from what the executor says):
    ``ray:<node id>/<pid>`` inside a Ray task (Ray's runtime context has a task id only in a worker
    Ray started), else ``<hostname>/<pid>``. Ray is never imported or started here."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        context = ray.get_runtime_context()
        if context.get_task_id() is not None:
            return f"ray:{context.get_node_id()}/{os.getpid()}"
    return f"{socket.gethostname()}/{os.getpid()}"


# ---------------------------------------------------------------------------------------- kinds
def resume_or_restart(ctx: Context, run: Callable[[bool], Any]) -> Any:
    """``run(resume)``: resume an interrupted attempt of this key, and start over when the
    partial output cannot be resumed (a kill can leave an output its writer refuses to resume)."""
    if not ctx.resume:
        return run(False)
    try:
        return run(True)
    except PihError as exc:
        Store(ctx.run.root).log("restart", ctx.run.task.name, ctx.run.key, reason=str(exc).splitlines()[0])
        return run(False)


@kind("collect")
def _collect(ctx: Context) -> dict:
    from pih.data.demos import collect

    from pih.data.noise import NoiseInjection
    from pih.envs.conditions import env_config_for
    from pih.force_expert import FORCE_AWARE, ForceAwareConfig

    p = ctx.params
    workers = max(1, min(ctx.cores, p["episodes"] // EPISODES_PER_COLLECT_WORKER))
    noise = NoiseInjection.from_dict(p["noise"]) if p.get("noise") else None
    expert = ForceAwareConfig() if p.get("expert") == FORCE_AWARE else None
    env = env_config_for(p["conditions"]) if "conditions" in p else None
    summary = resume_or_restart(ctx, lambda resume: collect(
        ctx.out, episodes=p["episodes"], seed=p["seed"], hole=p["hole"], workers=workers, resume=resume,
        force=not resume, progress=False, noise=noise, expert_config=expert, env_config=env))
    return {"episodes": summary.episodes, "outcomes": summary.outcomes, "samples": summary.samples,
            "splits": summary.splits}


@kind("pretrain")
def _pretrain(ctx: Context) -> dict:
    objective = ctx.params.get("objective", "sim")
    if objective == "ssl":
        from pih.policies.pretrain_ssl import ensure_ssl_encoder

        return {"path": str(ensure_ssl_encoder(seed=ctx.params["seed"], progress=False))}
    from pih.envs.conditions import env_config_for
    from pih.policies.pretrain import ensure_sim_encoder

    env = env_config_for(ctx.params["conditions"]) if "conditions" in ctx.params else None
    return {"path": str(ensure_sim_encoder(seed=ctx.params["seed"], progress=False, env_config=env))}


def _weights_spec(ctx: Context, spec: str) -> str:
    """The encoder weights a task uses: its ``pretrain`` task's file when it has one (so every task
    of a study uses exactly those weights, even if the code's cache key has changed since), else
    ``spec`` as configured."""
    pretrained = [path for name, path in ctx.run.inputs.items() if name.startswith(("pretrain", "weights-"))]
    return str(pretrained[0]) if pretrained else spec


@kind("weights")
def _weights(ctx: Context) -> dict:
    """Copy a given weights file into the study folder, checked against the SHA-256 the settings name."""
    from pih.policies.encoders import file_sha256

    source, want = ctx.run.task.meta.get("source"), ctx.params["sha256"]
    if ctx.out.is_file() and file_sha256(ctx.out) == want:
        return {"path": str(ctx.out), "sha256": want}
    if not source or not Path(source).is_file():
        raise PihError(f"the study needs its {ctx.params['spec']} weights (sha256 {want[:12]}...) again; pass the file "
                       f"with --{ctx.params['spec']}-weights")
    with atomic_path(ctx.out) as tmp:
        shutil.copyfile(source, tmp)
        got = file_sha256(tmp)
        if got != want:
            raise PihError(f"{source} changed since the study started (sha256 {got[:12]}..., expected {want[:12]}...)")
    return {"path": str(ctx.out), "sha256": want}


@kind("features")
def _features(ctx: Context) -> dict:
    from pih.data import features as feats
    from pih.policies.encoders import resolve_encoder_weights

    weights = resolve_encoder_weights(_weights_spec(ctx, ctx.params["encoder_weights"]), progress=False)
    data = data_input(ctx)
    fingerprint = feats.dataset_fingerprint(data)
    feats.image_features(data, weights, fingerprint=fingerprint, progress=False)
    return {"path": str(feats.feature_cache_path(fingerprint, weights)), "weights_id": weights.weights_id}


@kind("train")
def _train(ctx: Context) -> dict:
    from pih.train import TrainConfig, train

    p = dict(ctx.params)
    eef = next((path for name, path in ctx.run.inputs.items() if name.startswith("train/eef")), None)
    weights = _weights_spec(ctx, p.pop("encoder_weights") or "random")

    def run(resume: bool) -> Path:
        cfg = TrainConfig(data=data_input(ctx), out=ctx.out, eef=eef, resume=resume, force=not resume,
                          encoder_weights=weights, encoder_store=ctx.run.root / ENCODER_DIR, **p)
        return train(cfg, progress=False)

    run_dir = resume_or_restart(ctx, run)
    summary = read_json(run_dir / "summary.json", "training summary")
    return {k: v for k, v in summary.items() if not k.endswith("seconds")}


@kind("dagger")
def _dagger(ctx: Context) -> dict:
    """A remedy row trained by DAgger (:mod:`pih.dagger`); round 0 is the study's own network of
    that ID and seed when the task depends on it, else trained here."""
    from pih.dagger import DaggerConfig, run_dagger
    from pih.train import TrainConfig

    p = dict(ctx.params)
    d = p.pop("dagger")
    weights = _weights_spec(ctx, p.pop("encoder_weights") or "random")
    eef = next((path for name, path in ctx.run.inputs.items() if name.startswith("train/eef")), None)
    round0 = next((path for name, path in ctx.run.inputs.items()
                   if name.startswith("train/") and not name.startswith("train/eef")), None)
    if not ctx.resume and ctx.out.exists():
        shutil.rmtree(ctx.out)
    tc = TrainConfig(data=data_input(ctx), out=ctx.out / "round_0", eef=eef, encoder_weights=weights,
                     encoder_store=ctx.run.root / ENCODER_DIR, **p)
    cfg = DaggerConfig(train=tc, out=ctx.out, round0=round0, **d)
    record = run_dagger(cfg, workers=1, progress=False)
    summary = read_json(ctx.out / f"round_{cfg.rounds}" / "summary.json", "training summary")
    return {**{k: v for k, v in summary.items() if not k.endswith("seconds")}, "dagger": record["rounds"]}


def trained_run(path: Path) -> Path:
    """The run folder a ``train`` or ``dagger`` task's output holds (DAgger's last round, which
    always lies inside ``path``; found relative to it, so a moved study folder still resolves)."""
    from pih.dagger import DAGGER_FILE

    marker = Path(path) / DAGGER_FILE
    if marker.is_file():
        rounds = read_json(marker, "DAgger record")["rounds"]
        return Path(path) / f"round_{int(rounds[-1]['round'])}"
    return Path(path)


@kind("eval")
def _eval(ctx: Context) -> dict:
    from pih.envs.conditions import env_config_for
    from pih.evaluate import CheckpointSource, EvalSettings, ExpertSource, evaluate

    p = dict(ctx.params)
    policy = p.pop("policy")
    settings = _eval_settings(p)
    conditions = p.pop("conditions", None)
    p.pop("condition_set", None)  # in the key only: env_config_for(conditions) is that definition
    if policy == "expert":
        source: Any = ExpertSource(env=None if conditions is None else env_config_for(conditions))
    else:
        (dep,) = ctx.run.task.deps
        source = CheckpointSource(trained_run(ctx.input(dep)))
    env = None if conditions is None else env_config_for(conditions, source.env_config())
    record = evaluate(source, settings, workers=1, env_config=env)
    write_json(ctx.out, record, compact=True)
    return {"summary": record["summary"]}


def _eval_settings(p: Mapping[str, Any]) -> "Any":
    from pih.evaluate import EvalSettings

    hole = p["hole"] if isinstance(p["hole"], str) else tuple(p["hole"])
    offset = None if p.get("peg_offset") is None else tuple(p["peg_offset"])
    return EvalSettings(episodes=p["episodes"], hole=hole, seed=p["seed"], batch=p["batch"],
                        max_steps=p["max_steps"], peg_offset=offset, trace=p.get("trace", "off"))


# ---------------------------------------------------------------------------------------- planning
@dataclass(frozen=True)
class Plan:
    """Which tasks run and which are reused, with every key."""

    graph: Graph
    keys: dict[str, str]
    done: tuple[str, ...]
    todo: tuple[str, ...]


def plan(root: Path, graph: Graph, force: bool = False) -> Plan:
    """Split ``graph`` into finished tasks (marker with the current key, output present) and the rest."""
    store, keys = Store(root), graph.keys()
    done = () if force else tuple(n for n, t in graph.tasks.items() if store.is_done(t, keys[n]))
    todo = tuple(n for n in graph.tasks if n not in done)
    return Plan(graph, keys, done, todo)


def stale_code(root: Path, p: Plan) -> list[str]:
    """Cached tasks that another version of the code computed (their marker's git commit differs).

    Keys cover settings, not code; a study rerun after a code change reuses these unless forced.
    """
    store, now = Store(root), git_commit()
    return [n for n in p.done if (store.read_marker(n) or {}).get("git_commit") != now]


def task_run(root: Path, p: Plan, name: str, cores: int, force: bool = False) -> TaskRun:
    """The :class:`TaskRun` of ``name`` (its deps must be done)."""
    store, task = Store(root), p.graph.tasks[name]
    inputs = {}
    for dep in task.deps:
        dep_task = p.graph.tasks[dep]
        if dep_task.output:
            inputs[dep] = root / dep_task.output
        else:
            inputs[dep] = Path((store.read_marker(dep) or {}).get("result", {}).get("path", root))
    return TaskRun(root=root, task=task, key=p.keys[name], dep_keys={d: p.keys[d] for d in task.deps},
                   inputs=inputs, cores=cores, force=force)


def clean_stale(root: Path) -> None:
    """Delete the ``.tmp-*`` files of :func:`pih.io.atomic_path` that a killed run left in the
    study's output folders (call it only while holding the study lock: nothing else writes)."""
    runs = sorted((root / "runs").glob("*/")) if (root / "runs").is_dir() else []
    for folder in (root / "data", root / "evals", root / STORE, root / "figures", root, *runs):
        remove_stale_in(folder)


def read_study_dir(root: Path) -> str:
    """``'new'``, ``'study'`` (a pih study folder) or ``'other'`` (non-empty, not ours)."""
    if not root.exists():
        return "new"
    if not root.is_dir():
        raise PihError(f"--out {root} is a file; choose a folder")
    if (root / STORE).is_dir():
        return "study"
    return "other" if any(root.iterdir()) else "new"


__all__ = [
    "Graph", "KINDS", "Network", "Plan", "Store", "Task", "TaskRun", "build_graph", "clean_stale", "execute",
    "networks", "plan", "task_key", "task_run",
]
