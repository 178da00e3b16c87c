"""Findings under conditions: the paper's goal-independent controllers and its pooled questions,
re-run under each named condition set (:mod:`pih.envs.conditions`), side by side (``pih sweep``).

One study per condition, each a plain :func:`pih.study.pipeline.reproduce` in ``OUT/<condition>/``
(its own collection under that condition, training and evaluations, cached and resumable like any
study, its own ``table.md`` and ``report.html``), restricted to :data:`SWEEP_NETWORKS` (x.1 vision
only, x.4 raw F/T, x.7 F/T features at K = 1, 2, 3, with the EEf and the expert reference) and
without confounder or remedy rows. Every condition uses the preset's evaluation seed, so episode
``i`` starts from the same peg offset relative to the hole in every condition (the start stream
is its own, :meth:`pih.envs.peg_in_hole.PegInHoleEnv.reset`); only the realism differs.

The sweep's own files, in ``OUT``:

- ``sweep.json`` (format ``pih-sweep``): per condition its settings, per network the pooled row
  (:meth:`pih.study.report.Pooled.to_dict`: full % with its Wilson interval, per-seed rates,
  outcomes, force figures), and the answers of :func:`sweep_questions`; per question the verdict
  under each condition and how it moved against the first condition (:func:`movement`).
- ``sweep.md``: the same as two tables.
- ``figures/conditions.png``: full insertion against condition, one line per controller, one
  panel per K, Wilson 95 % bars.

An ``ideal`` study's task keys are those of the ideal preset's own study, so an existing
``pih reproduce --preset thorough`` folder hard-linked to ``OUT/ideal`` (``cp -al``) is reused.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from pih.errors import PihError
from pih.io import atomic_path, remove_stale_in, write_json
from pih.study.paper_table import HORIZONS
from pih.study.presets import StudySettings, resolve
from pih.study.questions import Answer, Question, Side, answers
from pih.study.report import Pooled, new_figure, save_figure

SWEEP_NETWORKS: tuple[str, ...] = tuple(f"{k}.{i}" for k in HORIZONS for i in (1, 4, 7))
"""The goal-independent controllers of Table 2 (vision only, raw F/T, F/T features) at every K."""
CONTROLLER_NAMES: dict[int, str] = {1: "x.1 vision only", 4: "x.4 raw F/T", 7: "x.7 F/T features"}
FORMAT = "pih-sweep"
MOVES = ("holds", "undecided in both", "appears", "vanishes", "flips")
"""How a verdict moved against the first condition (see :func:`movement`)."""


def sweep_questions() -> list[Question]:
    """The paper's pooled questions that the goal-independent controllers can answer (hole random,
    paired over training seed and initial condition): K = 2 and K = 3 against K = 1 over x.1, x.4,
    x.7; F/T (x.4, x.7) against vision only (x.1) over K = 1, 2, 3; raw F/T (x.4) against F/T
    features (x.7) over K = 1, 2, 3 (the paper's claim: raw beats features)."""
    random = "random"
    qs = [Question("horizon", f"K = {k} vs K = 1, x.1, x.4, x.7", f"the {k}-step-ahead loss beats the 1-step loss",
                   tuple((Side(f"{k}.{i}", random), Side(f"1.{i}", random)) for i in (1, 4, 7)))
          for k in (2, 3)]
    qs.append(Question("modality", "vision + FT (x.4, x.7) vs vision only (x.1), K = 1, 2, 3",
                       "adding F/T to vision improves full insertion",
                       tuple((Side(f"{k}.{i}", random), Side(f"{k}.1", random)) for k in HORIZONS for i in (4, 7))))
    qs.append(Question("raw vs features", "raw F/T (x.4) vs F/T features (x.7), K = 1, 2, 3",
                       "raw sensor inputs beat learned sensor features",
                       tuple((Side(f"{k}.4", random), Side(f"{k}.7", random)) for k in HORIZONS)))
    return qs


def movement(base: str, now: str) -> str:
    """How a verdict moved from ``base`` (the first condition's) to ``now``: ``holds`` (the same
    decided verdict), ``undecided in both``, ``appears`` (undecided, then decided), ``vanishes``
    (decided, then undecided) or ``flips`` (supported <-> contradicted)."""
    decided = {"supported", "contradicted"}
    if base == now:
        return "holds" if base in decided else "undecided in both"
    if base not in decided:
        return "appears"
    return "vanishes" if now not in decided else "flips"


def condition_settings(preset: str, condition: str, seeds: int | None = None,
                       episodes: int | None = None, epochs: int | None = None) -> StudySettings:
    """The study of one condition: ``preset`` with the overrides, under ``condition``, without
    confounder or remedy rows."""
    s = resolve(preset, seeds=seeds, episodes=episodes, conditions=condition, epochs=epochs)
    return dataclasses.replace(s, confounders=False, remedies=())


def parse_conditions(text: str) -> tuple[str, ...]:
    """``ideal,noise,...`` as names of :data:`pih.envs.conditions.CONDITIONS` (order kept, at least
    two, no repeats); :class:`PihError` naming the valid ones otherwise."""
    from pih.envs.conditions import get_conditions

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    for n in names:
        get_conditions(n)
    if len(names) < 2 or len(set(names)) != len(names):
        raise PihError(f"--conditions needs at least two different condition sets, got {text!r}")
    return names


@dataclass(frozen=True)
class ConditionResult:
    """One condition's study, as the sweep reads it."""

    name: str
    settings: StudySettings
    rows: dict[str, Pooled]
    """Network ID (and ``expert``) -> pooled result, hole random."""
    answers: list[Answer]
    seconds: float | None = None


@dataclass(frozen=True)
class SweepRun:
    root: Path
    conditions: tuple[ConditionResult, ...]
    seconds: float

    def line(self) -> str:
        """One summary line: per condition the pooled full % of the goal-independent controllers."""
        parts = []
        for c in self.conditions:
            pooled = [p for nid, p in c.rows.items() if nid != "expert"]
            n = sum(p.n for p in pooled)
            full = sum(p.counts.get("full", 0) for p in pooled)
            parts.append(f"{c.name} {100 * full / max(n, 1):.0f} %")
        return (f"sweep of {len(self.conditions)} conditions ({', '.join(parts)} full, goal-independent controllers) "
                f"-> {self.root / 'sweep.md'}; {self.seconds / 60:.1f} min")


def run_sweep(preset: str, conditions: Sequence[str], root: Path, seeds: int | None = None,
              episodes: int | None = None, options: Callable[[Path], Any] | None = None,
              epochs: int | None = None) -> SweepRun:
    """Run (or resume) each condition's study in ``root/<condition>`` and write the sweep's files.
    ``options(folder)``: the :class:`pih.study.pipeline.Options` of one condition's study (executor,
    workers, progress; the selection is the sweep's)."""
    from pih.io import check_folder
    from pih.study.pipeline import Options, reproduce

    check_folder(root, "--out")  # before the first condition's study starts
    start = time.perf_counter()
    root = Path(root).resolve()
    for folder in (root, root / "figures"):  # a killed write of the sweep's own files leaves only these
        remove_stale_in(folder)
    results = []
    for name in conditions:
        s = condition_settings(preset, name, seeds, episodes, epochs)
        opts = dataclasses.replace(options(root / name) if options else Options(root=root / name),
                                   selection=SWEEP_NETWORKS)
        run = reproduce(s, opts)
        results.append(dataclasses.replace(load_condition(root / name, name, s), seconds=run.seconds))
    write_sweep(root, preset, results)
    return SweepRun(root, tuple(results), time.perf_counter() - start)


def load_condition(folder: Path, name: str, settings: StudySettings) -> ConditionResult:
    """Read one condition's finished study: pooled rows and the sweep's answers."""
    from pih.study.pipeline import collect_evals
    from pih.study.tasks import build_graph

    evals, _, _ = collect_evals(folder, build_graph(settings, SWEEP_NETWORKS))
    rows = {nid: Pooled.of(evals.get(nid, "random")) for nid in (*SWEEP_NETWORKS, "expert")
            if evals.get(nid, "random")}
    missing = [nid for nid in SWEEP_NETWORKS if nid not in rows]
    if missing:
        raise PihError(f"the {name} study in {folder} has no evaluation of {', '.join(missing)}; rerun pih sweep")
    return ConditionResult(name, settings, rows, answers(evals.outcomes, sweep_questions()))


def write_sweep(root: Path, preset: str, results: Sequence[ConditionResult]) -> dict:
    """``sweep.json``, ``sweep.md`` and ``figures/conditions.png`` of the conditions' results."""
    from pih.envs.conditions import get_conditions

    base = {a.question.label: a for a in results[0].answers}
    questions = []
    for q in sweep_questions():
        per = []
        for c in results:
            a = next((x for x in c.answers if x.question.label == q.label), None)
            if a is None:
                continue
            per.append({"condition": c.name, "verdict": a.verdict, "effect": a.effect.effect,
                        "ci95": [a.effect.low, a.effect.high], "n": a.effect.n,
                        "move": movement(base[q.label].verdict, a.verdict) if q.label in base else None})
        questions.append({"question": q.question, "label": q.label, "claim": q.claim, "by_condition": per})
    doc = {
        "format": FORMAT, "format_version": 1, "preset": preset, "networks": list(SWEEP_NETWORKS),
        "baseline": results[0].name,
        "conditions": [{"name": c.name, "description": get_conditions(c.name).description,
                        "settings": c.settings.to_dict(), "wall_s": c.seconds,
                        "rows": {nid: p.to_dict() for nid, p in c.rows.items()},
                        "answers": [a.to_dict() for a in c.answers]} for c in results],
        "questions": questions,
    }
    write_json(root / "sweep.json", doc)
    with atomic_path(root / "sweep.md") as tmp:
        tmp.write_text(sweep_markdown(results, questions))
    figure_conditions(results, root / "figures" / "conditions.png")
    return doc


def _cell(p: Pooled) -> str:
    lo, hi = p.full_ci()
    return f"{p.percent('full'):.0f} [{lo:.0f}, {hi:.0f}]"


def sweep_markdown(results: Sequence[ConditionResult], questions: Sequence[dict]) -> str:
    """The sweep as markdown: full % per network and condition, then each question's effect and
    verdict per condition with its move against the first."""
    names = [c.name for c in results]
    s = results[0].settings
    lines = [f"# Findings under conditions ({s.preset}: {s.seeds} training seeds x {s.episodes} insertions, "
             "hole random, "
             "same initial conditions in every condition)", "",
             "Full insertion % [Wilson 95 %] pooled over the training seeds.", "",
             "| ID | controller | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for nid in (*SWEEP_NETWORKS, "expert"):
        cells = [_cell(c.rows[nid]) if nid in c.rows else "" for c in results]
        who = "scripted expert (reference)" if nid == "expert" else CONTROLLER_NAMES[int(nid.split(".")[1])]
        lines.append(f"| {nid} | {who} | " + " | ".join(cells) + " |")
    lines += ["", f"The paper's pooled questions (a - b in full-insertion points, 95 % two-way bootstrap interval; "
                  f"verdict; move against {names[0]}).", "",
              "| question | claim | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for q in questions:
        by = {d["condition"]: d for d in q["by_condition"]}
        cells = []
        for n in names:
            d = by.get(n)
            if d is None:
                cells.append("")
                continue
            move = "" if n == names[0] else f", {d['move']}"
            cells.append(f"{d['effect']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}] **{d['verdict']}**{move}")
        lines.append(f"| {q['label']} | {q['claim']} | " + " | ".join(cells) + " |")
    lines += ["", "Moves: holds (same decided verdict), appears (undecided, then decided), vanishes (decided, then "
                  "undecided), flips (supported <-> contradicted).", ""]
    return "\n".join(lines)


def figure_conditions(results: Sequence[ConditionResult], path: Path) -> Path:
    """Full insertion % against condition, one line per controller (x.1, x.4, x.7), one panel per
    K, Wilson 95 % bars; the expert's rate as a grey line."""
    import numpy as np

    names = [c.name for c in results]
    fig = new_figure(4.0 * len(HORIZONS), 3.8)
    xs = np.arange(len(names))
    for j, k in enumerate(HORIZONS):
        ax = fig.add_subplot(1, len(HORIZONS), j + 1)
        for i, colour in zip((1, 4, 7), ("C0", "C1", "C2")):
            nid = f"{k}.{i}"
            vals = np.array([c.rows[nid].percent("full") for c in results])
            ci = np.array([c.rows[nid].full_ci() for c in results])
            err = np.array([np.maximum(0, vals - ci[:, 0]), np.maximum(0, ci[:, 1] - vals)])
            ax.errorbar(xs + (i - 4) * 0.03, vals, yerr=err, marker="o", capsize=3, color=colour,
                        label=f"{nid} {CONTROLLER_NAMES[i].split(' ', 1)[1]}")
        expert = [c.rows["expert"].percent("full") if "expert" in c.rows else np.nan for c in results]
        ax.plot(xs, expert, color="grey", ls="--", lw=1, label="expert")
        ax.set_xticks(xs, names, rotation=20)
        ax.set(ylim=(0, 105), title=f"K = {k}", ylabel="full insertion %, hole random" if j == 0 else "")
        if j == 0:
            ax.legend(fontsize=7, loc="lower left")
    return save_figure(fig, path)
