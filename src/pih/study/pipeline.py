"""``pih reproduce``: build the task graph, run what is not cached, write the report.

Layout of a study folder (``--out``, ``results/`` by default)::

    study.json            the resolved settings of the last run
    results.json          every network: training summary and every episode of every evaluation
    table.md, table.csv   Table 2 beside ours (see :mod:`pih.study.report`)
    report.html           one self-contained page: the table, the answers, the figures, and per row
                          a success and a failure played back (:mod:`pih.study.report_html`)
    figures/              success_by_controller.png, trajectories.png, loss_curves.png, ...
    data/demos.hdf5       the demonstrations
    runs/<ID>_<name>/     one run folder per network (``pih eval --checkpoint`` loads it), runs/eef
    evals/<run>.<hole>.json  the evaluation records
    .tasks/               the cache's markers and log (:mod:`pih.study.tasks`)

``results.json`` keeps everything that depends on the settings under its other keys and all
wall-clock facts under ``timing``: two runs with the same settings agree once ``timing`` is
dropped.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

from pih.errors import PihError
from pih.io import atomic_path, read_json, write_json
from pih.study import report, report_html
from pih.study.executors import Progress, check_executor, make_executor, run_plan
from pih.study.paper_table import TABLE2
from pih.study.presets import StudySettings
from pih.study.tasks import Graph, Plan, Store, build_graph, clean_stale, plan, read_study_dir, stale_code

RESULTS_FORMAT = "pih-study-results"
RESULTS_VERSION = 1


@dataclass(frozen=True)
class Options:
    """How to run a study (none of this changes its results)."""

    root: Path
    executor: str = "local"
    address: str | None = None
    workers: int = 0
    """Parallel tasks (and cores of an exclusive task); 0: every core."""
    selection: tuple[str, ...] | None = None
    """Paper IDs to run (``2.4``, ...); None: all 21."""
    force: bool = False
    """Recompute every task, ignoring the cache."""
    progress: bool = True
    imagenet_weights: Path | None = None
    """The ImageNet ResNet18 weights file whose SHA-256 is ``settings.imagenet_sha256``."""


@dataclass(frozen=True)
class StudyRun:
    """What a call of :func:`reproduce` did."""

    root: Path
    ran: tuple[str, ...]
    reused: tuple[str, ...]
    rows: tuple[report.Row, ...]
    seconds: float

    def line(self) -> str:
        """One line: table rows and where, tasks run and reused, seconds."""
        return (f"{len(self.rows)} table rows in {self.root / 'table.md'}; ran {len(self.ran)} task(s), "
                f"reused {len(self.reused)} from the cache, {self.seconds:.0f} s")


def check_selection(selection: Sequence[str] | None) -> tuple[str, ...] | None:
    """Validate paper IDs; :class:`PihError` naming the valid ones."""
    if selection is None:
        return None
    valid = [r.network_id for r in TABLE2]
    unknown = [s for s in selection if s not in valid]
    if unknown or not selection:
        raise PihError(f"unknown network ID(s) {', '.join(unknown) or '(none given)'}; use IDs of Table 2: {valid[0]} ... {valid[-1]}")
    return tuple(selection)


def _prepare_root(root: Path, force: bool) -> None:
    state = read_study_dir(root)
    if state == "other" and not force:
        raise PihError(f"--out {root} is a non-empty folder that is not a pih study; choose another --out (or --force)")
    (root / ".tasks").mkdir(parents=True, exist_ok=True)


def reproduce(settings: StudySettings, options: Options) -> StudyRun:
    """Run (or resume) the study described by ``settings`` in ``options.root``; write its report."""
    start, started_at = time.perf_counter(), datetime.now(timezone.utc)
    from pih.io import check_folder

    check_folder(options.root, "--out")  # before resolve(), which a symbolic link loop stops
    root = Path(options.root).resolve()
    selection = check_selection(options.selection)
    check_executor(options.executor, options.address)
    from pih.threads import parallel_workers

    workers = parallel_workers(options.workers)
    _prepare_root(root, options.force)
    store = Store(root)
    with store.lock("study", blocking=False) as free:
        if not free:
            raise PihError(f"another pih reproduce is running in {root}; wait for it or choose another --out")
        clean_stale(root)
        files = {"imagenet": Path(options.imagenet_weights)} if options.imagenet_weights else None
        graph = build_graph(settings, selection, weights_files=files)
        p = plan(root, graph, options.force)
        write_json(root / "study.json", {"settings": settings.to_dict(), "selection": selection,
                                         "tasks": len(graph.tasks)})
        _announce(root, p, options.progress)
        if p.todo:
            workers = _run(root, p, options, workers)
        rows = write_report(root, settings, graph, p, {
            "started_at": started_at.isoformat(timespec="seconds"), "wall_s": round(time.perf_counter() - start, 3),
            "executor": options.executor, "workers": workers,
        })
    return StudyRun(root, p.todo, p.done, tuple(rows), time.perf_counter() - start)


def _announce(root: Path, p: Plan, progress: bool) -> None:
    """One line on stderr: tasks cached and to run; a note when cached ones came from other code."""
    if not progress:
        return
    print(f"reproduce: {len(p.graph.tasks)} tasks, {len(p.done)} cached, {len(p.todo)} to run", file=sys.stderr)
    stale = stale_code(root, p)
    if stale:
        print(f"reproduce: note: {len(stale)} cached task(s) were computed by another code version "
              f"(git commit differs); --force recomputes them", file=sys.stderr)


def _run(root: Path, p: Plan, options: Options, workers: int) -> int:
    """Run the plan's tasks; returns the parallel width used (a Ray cluster's CPUs unless --workers)."""
    from tqdm import tqdm

    backend = make_executor(options.executor, workers, options.address)
    workers = backend.width(options.workers or None, workers)
    bar = tqdm(total=len(p.todo), desc="reproduce", unit="task", file=sys.stderr, disable=not options.progress,
               dynamic_ncols=True)
    active: set[str] = set()

    def started(name: str) -> None:
        active.add(name)
        bar.set_postfix_str(", ".join(sorted(active))[:60])

    def finished(name: str, marker: dict) -> None:
        active.discard(name)
        bar.update(1)

    try:
        with bar:
            run_plan(root, p, backend, workers, options.force, Progress(started, finished))
    except BaseException:
        backend.close(abort=True)
        raise
    backend.close()
    return workers


# ---------------------------------------------------------------------------------------- report
def _record_for_results(record: Mapping[str, Any], root: Path) -> dict:
    """An evaluation record without its timing, provenance and env config, checkpoint relative to root."""
    out = {k: v for k, v in record.items() if k not in ("timing", "provenance", "env_config")}
    checkpoint = Path(str(record.get("checkpoint", "")))
    if checkpoint.is_absolute():
        try:
            out["checkpoint"] = str(checkpoint.relative_to(root))
        except ValueError:
            pass
    return out


TRAINED_KINDS = ("train", "dagger")
"""Task kinds whose output is a trained network (a ``dagger`` task's is its last round)."""


def collect_evals(root: Path, graph: Graph) -> tuple[report.Evals, dict[str, dict], dict[int, dict]]:
    """Evaluation records of the graph: pooled by network and protocol, by task name, and the
    trajectory episodes of ResNet by horizon."""
    evals, by_task, trajectories = report.Evals(), {}, {}
    for name, task in graph.tasks.items():
        if task.kind != "eval" or not (root / task.output).is_file():
            continue
        record = read_json(root / task.output, "evaluation record")
        by_task[name] = record
        if task.meta.get("protocol") == "trajectory":
            trajectories[int(task.meta["horizon"])] = record
        else:
            evals.add(task.meta.get("row_id", task.meta["network_id"]), task.meta["protocol"], record,
                      seed=task.meta.get("seed"))
    return evals, by_task, trajectories


def test_losses(graph: Graph, markers: Mapping[str, dict]) -> dict[str, list[float]]:
    """Row ID -> the 1-step test loss (mm^2) of each seed's trained network (from the markers)."""
    out: dict[str, list[float]] = {}
    for name, task in graph.tasks.items():
        result = (markers.get(name) or {}).get("result") or {}
        if task.kind in TRAINED_KINDS and "test_loss_1step" in result:
            out.setdefault(task.meta.get("row_id", task.meta["network_id"]), []).append(float(result["test_loss_1step"]))
    return out


def time_by_kind(graph: Graph, markers: Mapping[str, dict]) -> dict[str, dict]:
    """Where a study's task time went: per task kind (collect, pretrain, features, train, eval),
    the number of finished tasks and the sum of their durations (s; tasks ran in parallel, so the
    sums add to more than the wall time)."""
    out: dict[str, dict] = {}
    for name, task in graph.tasks.items():
        seconds = (markers.get(name) or {}).get("duration_s")
        if seconds is None:
            continue
        entry = out.setdefault(task.kind, {"tasks": 0, "seconds": 0.0})
        entry["tasks"] += 1
        entry["seconds"] = round(entry["seconds"] + float(seconds), 3)
    return out


def study_answers(evals: report.Evals, settings: StudySettings) -> list:
    """The paper's questions (paired), with confounder rows the confounder comparisons, and the
    questions of the settings' remedies."""
    from pih.study.presets import CONFOUNDER_CONTROLLERS
    from pih.study.questions import answers, confounder_questions, paper_questions

    from pih.study.questions import remedy_questions

    variants = sorted({n.split("@", 1)[1] for n in evals.by_network if "@" in n and "@remedy-" not in n})
    qs = paper_questions() + (confounder_questions(variants, CONFOUNDER_CONTROLLERS) if variants else [])
    qs += remedy_questions(settings.remedies, CONFOUNDER_CONTROLLERS)
    return answers(evals.outcomes, qs)


def write_report(root: Path, settings: StudySettings, graph: Graph, p: Plan, timing: dict) -> list[report.Row]:
    """results.json, table.md, table.csv, the figures and report.html, from what the tasks wrote."""
    evals, by_task, trajectories = collect_evals(root, graph)
    store = Store(root)
    markers = {n: store.read_marker(n) or {} for n in graph.tasks}
    rows = report.build_rows(evals, test_losses(graph, markers))
    comps = report.comparisons(rows)
    answered = study_answers(evals, settings)
    _write_tables(root, settings, rows, comps, answered)
    _write_figures(root, graph, rows, trajectories, evals)
    provenance = _provenance()
    page = _write_page(root, settings, rows, comps, answered, evals, provenance)
    results = {
        "format": RESULTS_FORMAT, "format_version": RESULTS_VERSION, "settings": settings.to_dict(),
        "data": markers.get("collect", {}).get("result"),
        "networks": _networks(root, graph, markers, by_task),
        "reference": {t.meta["network_id"]: _record_for_results(by_task[n], root)
                      for n, t in graph.tasks.items() if n in by_task and t.meta.get("run") is None},
        "rows": [r.to_dict() for r in rows],
        "comparisons": [{"question": c.question, "group": c.group, "networks": list(c.ids), "ours": c.ours.to_dict(),
                         "paper_full_mean": c.paper_full} for c in comps],
        "answers": [a.to_dict() for a in answered],
        "keys": p.keys,
        "provenance": provenance,
        "timing": {**timing, "tasks": {n: m.get("duration_s") for n, m in markers.items() if m},
                   "by_kind": time_by_kind(graph, markers), "ran": list(p.todo), "cached": list(p.done),
                   "report_html": page},
    }
    write_json(root / "results.json", results, compact=True)
    return rows


def _provenance() -> dict:
    """Versions and commit (torch's version found without importing it: this process need not)."""
    from pih.provenance import provenance

    return provenance()


def _networks(root: Path, graph: Graph, markers: Mapping[str, dict], by_task: Mapping[str, dict]) -> list[dict]:
    out = []
    for name, task in graph.tasks.items():
        if task.kind not in TRAINED_KINDS:
            continue
        evals = {t.meta["protocol"]: _record_for_results(by_task[n], root) for n, t in graph.tasks.items()
                 if n in by_task and t.deps == (name,)}
        out.append({**task.meta, "train": (markers.get(name) or {}).get("result"), "evals": evals})
    return out


def _write_page(root: Path, settings: StudySettings, rows: Sequence[report.Row], comps: Sequence[report.Comparison],
                answered: Sequence[Any], evals: report.Evals, provenance: Mapping[str, Any]) -> dict:
    """report.html; its seconds, or the error that stopped it (the page must never cost the study
    its results.json, written after it)."""
    try:
        return report_html.write_study_page(root, _title(settings), rows, comps, answered, evals,
                                            report.default_notes(settings.episodes, settings.seeds),
                                            settings.to_dict(), provenance)
    except Exception as exc:  # noqa: BLE001  (reported on stderr and in results.json, never hidden)
        message = f"{type(exc).__name__}: {exc}"
        print(f"reproduce: warning: report.html not written ({message})", file=sys.stderr)
        return {"error": message}


def _title(settings: StudySettings) -> str:
    """table.md's and report.html's title; it names a condition set other than ``ideal`` and an
    epoch count other than the preset's (``--epochs``), so the preset's own study keeps the title
    it always had."""
    from pih.study.presets import PRESETS

    preset = PRESETS.get(settings.preset)
    epochs = "" if preset is not None and settings.epochs == preset.epochs else f", {settings.epochs} epochs"
    conditions = "" if settings.conditions == "ideal" else f", conditions {settings.conditions}"
    return (f"Table 2 of the paper beside ours (preset {settings.preset}: {settings.demos} demos, "
            f"{settings.episodes} insertions x {settings.seeds} seed(s) per network, encoder {settings.encoder_weights}"
            f"{epochs}{conditions})")


def _write_tables(root: Path, settings: StudySettings, rows: Sequence[report.Row],
                  comps: Sequence[report.Comparison], answered: Sequence[Any] = ()) -> None:
    with atomic_path(root / "table.md") as tmp:
        tmp.write_text(report.table_markdown(rows, comps, _title(settings),
                                             report.default_notes(settings.episodes, settings.seeds), answered))
    with atomic_path(root / "table.csv") as tmp:
        tmp.write_text(report.table_csv(rows))


def _write_figures(root: Path, graph: Graph, rows: Sequence[report.Row], trajectories: Mapping[int, dict],
                   evals: report.Evals | None = None) -> None:
    figures = root / "figures"
    if evals is not None and report.has_traces(evals):
        report.figure_failure_traces(evals, figures / "failure_traces.png")
        data = root / "data" / "demos.hdf5"
        report.figure_ft_range(evals, data if data.is_file() else None, figures / "ft_range.png")
    if any(r.paper is not None for r in rows):
        report.figure_success(rows, figures / "success_by_controller.png")
    from pih.study.remedy_report import figure_remedies, is_remedy_row

    if any(is_remedy_row(r) for r in rows):
        figure_remedies(rows, figures / "remedies.png")
    if trajectories:
        report.figure_trajectories(trajectories, figures / "trajectories.png")
    runs = {t.meta["network_id"]: (t.meta["controller"], int(t.meta["horizon"]), root / t.output)
            for t in graph.tasks.values() if t.kind == "train" and t.meta.get("seed") == 0 and not t.meta.get("variant")}
    if runs:
        report.figure_loss_curves(runs, figures / "loss_curves.png")
