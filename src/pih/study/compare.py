"""Two finished studies side by side, paired: did a change move the results? (``pih compare A B``)

A study evaluates every network from the same initial conditions (:mod:`pih.evaluate` seeds
episode ``i`` from the evaluation seed), so two studies with the same evaluation settings pair up
cell by cell: (network, protocol, training seed, episode). A change of training (``--epochs``,
another optimiser, reduced precision) or of the code in between then shows as a paired
difference ``B - A`` in full-insertion points with the two-way bootstrap interval and McNemar's
exact test of :mod:`pih.study.stats`, per row and pooled, beside each study's verdicts on the
paper's questions and how they moved (:func:`pih.study.sweep.movement`).

The pairing is checked, not assumed: a cell is compared only when both studies ran the same
episodes from the same reset seeds (every episode's ``seed`` equal); a study pair with no such
cell is refused. Reads only the two ``results.json`` files (the evaluation records are inside).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pih.errors import PihError
from pih.io import read_json
from pih.study import stats

Cell = tuple[str, str]
"""(row ID, protocol): ``("2.4", "random")``, ``("1.7@enc-ssl", "random")``, ``("expert", "random")``."""


@dataclass(frozen=True)
class StudyResults:
    """What :func:`compare_studies` reads of one finished study."""

    folder: Path
    settings: dict[str, Any]
    episodes: dict[Cell, dict[int, list[dict]]]
    """Cell -> training seed -> the evaluation's episodes in episode order (``seed``, ``outcome``)."""
    test_loss: dict[str, dict[int, float]]
    """Row ID -> training seed -> 1-step test loss, mm^2."""
    verdicts: dict[tuple[str, str], dict[str, Any]]
    """(question, label) -> the study's answer (``verdict``, ``effect``, ``ci95``, ``scope``). The
    label alone is not a key: the confounder rows ask one label ("K = 2 vs K = 1, x.1, x.4, x.7")
    of each variant's networks, ``horizon [enc-random]``, ``horizon [enc-ssl]`` and so on."""
    wall_s: float | None


def load_study(folder: Path) -> StudyResults:
    """The finished study in ``folder`` (its ``results.json``); :class:`PihError` when there is none."""
    folder = Path(folder)
    doc = read_json(folder / "results.json", "study results")
    if not isinstance(doc, dict) or "networks" not in doc:
        raise PihError(f"{folder / 'results.json'} is not a pih study's results (no networks)")
    episodes: dict[Cell, dict[int, list[dict]]] = {}
    losses: dict[str, dict[int, float]] = {}
    for net in doc["networks"]:
        row, seed = str(net["row_id"]), int(net.get("seed") or 0)
        for protocol, record in (net.get("evals") or {}).items():
            if protocol != "trajectory":
                episodes.setdefault((row, protocol), {})[seed] = _episodes(record)
        loss = (net.get("train") or {}).get("test_loss_1step")
        if loss is not None:
            losses.setdefault(row, {})[seed] = float(loss)
    for row, record in (doc.get("reference") or {}).items():
        episodes.setdefault((str(row), str(record.get("hole", "random"))), {})[0] = _episodes(record)
    verdicts = {(str(a.get("question", "")), str(a["label"])): a for a in doc.get("answers") or []}
    return StudyResults(folder, dict(doc.get("settings") or {}), episodes, losses, verdicts,
                        (doc.get("timing") or {}).get("wall_s"))


def _episodes(record: Mapping[str, Any]) -> list[dict]:
    return sorted(({"episode": int(e["episode"]), "seed": e.get("seed"), "outcome": e["outcome"]}
                   for e in record.get("episodes") or []), key=lambda e: e["episode"])


@dataclass(frozen=True)
class CellChange:
    """One cell's paired change ``B - A`` over the training seeds both studies evaluated."""

    cell: Cell
    effect: stats.PairedEffect
    """``a`` of the effect is study B, ``b`` study A: ``effect.effect`` is B - A in points."""
    loss_a: float | None
    """Mean 1-step test loss (mm^2) of the row's networks over the paired seeds, study A."""
    loss_b: float | None

    @property
    def paper_protocol(self) -> bool:
        """Whether the cell is its row's own protocol in the paper's table (the main column)."""
        return self.cell[1] == protocol_of(self.cell[0])


def protocol_of(row: str) -> str:
    """The paper's protocol of a row: ``random`` for goal-independent networks and the expert,
    ``fixed`` for ee-based ones (remedy and confounder rows follow their base network)."""
    from pih.study.questions import Side

    try:
        return Side(row).resolved()[1]
    except KeyError:  # not a row of Table 2: the expert (hole random) or the EEf (fixed)
        return "random" if row.split("@", 1)[0] == "expert" else "fixed"


@dataclass(frozen=True)
class VerdictMove:
    """One question's verdict in each study and how it moved from A to B."""

    question: str
    """The topic and, for a confounder's rows, whose networks (``horizon [enc-random]``)."""
    label: str
    scope: str
    a: str
    b: str
    move: str


@dataclass(frozen=True)
class StudyComparison:
    """Everything ``pih compare`` reports."""

    a: StudyResults
    b: StudyResults
    settings_changed: dict[str, tuple[Any, Any]]
    cells: list[CellChange]
    unpaired: list[str]
    """Cells in both studies that could not be paired (other episodes or reset seeds), with why."""
    pooled: stats.PairedEffect | None
    """Every network row under its paper protocol (the expert left out), pooled: B - A."""
    pooled_rows: tuple[str, ...]
    verdicts: list[VerdictMove]
    only_in: dict[str, dict[str, list[str]]] = dataclasses.field(default_factory=dict)
    """What one study has and the other does not, so nothing is compared: ``only_in["a"]["cells"]``
    (``row (protocol)``) and ``["verdicts"]`` (``topic: question``), likewise for ``"b"``; sides with
    nothing of their own are left out."""

    def line(self) -> str:
        """One summary line."""
        moved = sum(v.move not in ("holds", "undecided in both") for v in self.verdicts)
        if self.pooled is None:
            return f"{len(self.cells)} cells paired; nothing to pool"
        p = self.pooled
        alone = "".join(f"; only {side.upper()} has {len(d.get('cells', []))} cell(s) and "
                        f"{len(d.get('verdicts', []))} verdict(s) (not compared)" for side, d in self.only_in.items())
        return (f"B - A {p.effect:+.1f} points [{p.low:+.1f}, {p.high:+.1f}] over {p.n} paired insertions "
                f"({len(self.pooled_rows)} rows, paper protocol); {moved} of {len(self.verdicts)} verdicts moved{alone}")


def _paired(xa: Mapping[int, list[dict]], xb: Mapping[int, list[dict]]) -> tuple[list[int], str | None]:
    seeds = sorted(set(xa) & set(xb))
    if not seeds:
        return [], "no training seed in both"
    for s in seeds:
        ea, eb = xa[s], xb[s]
        if len(ea) != len(eb):
            return [], f"seed {s}: {len(ea)} against {len(eb)} episodes"
        bad = next((e["episode"] for e, f in zip(ea, eb) if (e["episode"], e["seed"]) != (f["episode"], f["seed"])),
                   None)
        if bad is not None:
            return [], f"seed {s}: episode {bad} starts from another initial condition"
    return seeds, None


def _full(episodes: Sequence[dict]) -> np.ndarray:
    return np.array([e["outcome"] == "full" for e in episodes], dtype=float)


def _mean_loss(losses: Mapping[int, float] | None, seeds: Sequence[int]) -> float | None:
    values = [losses[s] for s in seeds if losses and s in losses]
    return float(np.mean(values)) if values else None


def compare_studies(a: StudyResults, b: StudyResults, resamples: int = stats.RESAMPLES) -> StudyComparison:
    """Pair every cell the two studies share and pool the rows under their paper protocol;
    :class:`PihError` when no cell pairs (the studies did not share initial conditions)."""
    from pih.study.sweep import movement

    keys = sorted(set(a.settings) | set(b.settings))
    changed = {k: (a.settings.get(k), b.settings.get(k)) for k in keys if a.settings.get(k) != b.settings.get(k)}
    cells, unpaired, arrays = [], [], {}
    for cell in sorted(set(a.episodes) & set(b.episodes)):
        seeds, why = _paired(a.episodes[cell], b.episodes[cell])
        if why is not None:
            unpaired.append(f"{cell[0]} ({cell[1]}): {why}")
            continue
        xa = np.stack([_full(a.episodes[cell][s]) for s in seeds])
        xb = np.stack([_full(b.episodes[cell][s]) for s in seeds])
        arrays[cell] = (xb, xa)
        cells.append(CellChange(cell, stats.paired_effect(xb, xa, resamples), _mean_loss(a.test_loss.get(cell[0]), seeds),
                                _mean_loss(b.test_loss.get(cell[0]), seeds)))
    if not cells:
        detail = f" ({unpaired[0]})" if unpaired else ""
        raise PihError(f"{a.folder} and {b.folder} share no paired evaluation{detail}: compare studies "
                       "run with the same evaluation seed, episodes and batch")
    main = [c.cell for c in cells if c.paper_protocol and c.cell[0] != "expert"]
    shape = Counter(arrays[c][0].shape for c in main).most_common(1)
    pooled_cells = [c for c in main if shape and arrays[c][0].shape == shape[0][0]]
    pooled = None
    if pooled_cells:
        pooled = stats.paired_effect(np.stack([arrays[c][0] for c in pooled_cells]),
                                     np.stack([arrays[c][1] for c in pooled_cells]), resamples)
    moves = [VerdictMove(key[0], key[1], str(va.get("scope", "")), str(va["verdict"]), str(b.verdicts[key]["verdict"]),
                         movement(str(va["verdict"]), str(b.verdicts[key]["verdict"])))
             for key, va in a.verdicts.items() if key in b.verdicts]
    only_in = {}
    for side, mine, theirs in (("a", a, b), ("b", b, a)):
        d = {"cells": [f"{row} ({protocol})" for row, protocol in sorted(set(mine.episodes) - set(theirs.episodes))],
             "verdicts": [f"{topic}: {label}" if topic else label for topic, label in mine.verdicts
                          if (topic, label) not in theirs.verdicts]}
        d = {k: v for k, v in d.items() if v}
        if d:
            only_in[side] = d
    return StudyComparison(a, b, changed, cells, unpaired, pooled, tuple(c[0] for c in pooled_cells), moves, only_in)


def _loss_cell(c: CellChange) -> str:
    if c.loss_a is None or c.loss_b is None:
        return ""
    return f"{c.loss_a:.3g} -> {c.loss_b:.3g} ({c.loss_b / c.loss_a:.2f}x)" if c.loss_a > 0 else ""


def _wall(s: float | None) -> str:
    """A study's wall time as its ``results.json`` has it: the run that wrote the file, so a rerun
    that reused the cache counts only its own work."""
    return "?" if s is None else f"{s / 60:.1f} min"


def comparison_markdown(c: StudyComparison) -> str:
    """The comparison as Markdown: settings changed, the pooled change, each cell, the verdicts."""
    out = ["# Study B against study A (B - A, paired)", "",
           f"- A: `{c.a.folder}` (its last run: {_wall(c.a.wall_s)} wall)",
           f"- B: `{c.b.folder}` (its last run: {_wall(c.b.wall_s)} wall)",
           "- Settings that differ: " + (", ".join(f"{k} {va!r} -> {vb!r}" for k, (va, vb) in c.settings_changed.items())
                                          or "none"), ""]
    if c.pooled is not None:
        p = c.pooled
        out += [f"Pooled over {len(c.pooled_rows)} rows under their paper protocol ({p.n} paired insertions, "
                f"{p.seeds} seed(s) x {p.initial_conditions} initial conditions each): A {p.b_full:.1f} %, "
                f"B {p.a_full:.1f} %, **B - A {p.effect:+.1f}** [{p.low:+.1f}, {p.high:+.1f}] points "
                f"(B only {p.a_only}, A only {p.b_only}; McNemar p = {p.p_exact:.2g}).", ""]
    out += ["| Row | Protocol | Seeds | n | A full % | B full % | B - A [95% CI] | B only / A only | McNemar p | "
            "Test 1-step loss A -> B (mm^2) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for x in c.cells:
        e = x.effect
        out.append(f"| {x.cell[0]} | {x.cell[1]}{'' if x.paper_protocol else ' (re-test)'} | {e.seeds} | {e.n} | "
                   f"{e.b_full:.0f} | {e.a_full:.0f} | {e.effect:+.1f} [{e.low:+.1f}, {e.high:+.1f}] | "
                   f"{e.a_only} / {e.b_only} | {e.p_exact:.2g} | {_loss_cell(x)} |")
    if c.verdicts:
        out += ["", "| Topic | Question | Scope | Verdict in A | Verdict in B | Move |", "|---|---|---|---|---|---|"]
        out += [f"| {v.question} | {v.label} | {v.scope} | {v.a} | {v.b} | {v.move} |" for v in c.verdicts]
    if c.unpaired:
        out += ["", "Not paired (left out): " + "; ".join(c.unpaired)]
    for side, d in c.only_in.items():
        for what, names in d.items():
            out += ["", f"Only in {side.upper()}, not compared ({len(names)} {what[:-1]}{'s' if len(names) > 1 else ''}): "
                    + "; ".join(names)]
    return "\n".join(out) + "\n"


def comparison_json(c: StudyComparison) -> dict:
    """The comparison as a JSON-able dict (``pih compare --json``)."""
    return {
        "format": "pih-compare", "format_version": 1, "a": str(c.a.folder), "b": str(c.b.folder),
        "wall_s": {"a": c.a.wall_s, "b": c.b.wall_s},
        "settings_changed": {k: list(v) for k, v in c.settings_changed.items()},
        "pooled": None if c.pooled is None else {"rows": list(c.pooled_rows), "b_minus_a": c.pooled.to_dict()},
        "cells": [{"row": x.cell[0], "protocol": x.cell[1], "paper_protocol": x.paper_protocol,
                   "b_minus_a": x.effect.to_dict(), "test_loss_1step": {"a": x.loss_a, "b": x.loss_b}}
                  for x in c.cells],
        "verdicts": [dataclasses.asdict(v) for v in c.verdicts], "unpaired": c.unpaired, "only_in": c.only_in,
    }
