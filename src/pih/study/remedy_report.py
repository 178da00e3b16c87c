"""The remedies group of the report: its table (beside the paper's recipe on the same network
IDs) and its figure. Rows and paired answers come from :mod:`pih.study.report` and
:mod:`pih.study.questions`; this module only lays them out."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from pih.envs.outcomes import OUTCOMES
from pih.study.questions import Answer
from pih.study.report import Pooled, Row, answers_table, full_cell, new_figure, save_figure, seeds_cell

REMEDY_TAG = "@remedy-"


def is_remedy_row(row: Row) -> bool:
    """Whether ``row`` is a remedy row (ID ``<id>@remedy-<name>``)."""
    return REMEDY_TAG in row.network_id


def remedy_name(row: Row) -> str:
    """The remedy name of a remedy row's ID."""
    return row.network_id.split(REMEDY_TAG, 1)[1]


def remedy_rows(rows: Sequence[Row]) -> list[Row]:
    """The remedy rows, and the paper's-recipe rows of the same network IDs (their baselines)."""
    remedied = [r for r in rows if is_remedy_row(r)]
    bases = {r.network_id.split("@", 1)[0] for r in remedied}
    return [r for r in rows if r.network_id in bases] + remedied


def _cells(row: Row) -> list[str]:
    p: Pooled = row.ours
    outcomes = " / ".join(f"{p.percent(o):.0f}" for o in OUTCOMES if o != "full")
    force = "" if p.peak_force_mean is None else f"{p.peak_force_mean:.1f} / {p.peak_force_max:.1f}"
    steps = "" if p.steps_to_insert is None else f"{p.steps_to_insert:.1f}"
    remedy = remedy_name(row) if is_remedy_row(row) else "paper's recipe"
    return [row.network_id, row.controller, remedy, str(p.n), full_cell(p), seeds_cell(p), outcomes,
            f"{p.counts.get('force_abort', 0)} ({p.percent('force_abort'):.0f} %)", force, steps]


def remedies_markdown(rows: Sequence[Row], answers: Sequence[Answer]) -> list[str]:
    """The remedies section of ``table.md`` (empty without remedy rows)."""
    table = remedy_rows(rows)
    if not any(is_remedy_row(r) for r in table):
        return []
    lines = ["", "## Remedies for compounding error, beyond the paper (hole random, same starts)", "",
             "| ID | Controller | Remedy | n | Full % [95% CI] | Full % per seed (mean ± sd) "
             "| Partial / touch / force abort / no contact % | Force aborts | Peak contact force N, mean / max "
             "| Steps to insert (full) |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in sorted(table, key=_order)]
    paired = [a for a in answers if a.question.scope.startswith("remedy")]
    if paired:
        lines += ["", "Each remedy against the paper's recipe on the same network, paired over (training seed, "
                      "initial condition): difference in full-insertion points.", "", *answers_table(paired)]
    return lines


def _order(row: Row) -> tuple[str, int, str]:
    base = row.network_id.split("@", 1)[0]
    return base, int(is_remedy_row(row)), row.network_id


def figure_remedies(rows: Sequence[Row], path: Path) -> Path:
    """Full insertion % (Wilson 95% bars) per remedy, grouped by network (controller and K), hole
    random; the paper's recipe first in each group; the title names the horizons drawn."""
    import numpy as np

    table = remedy_rows(rows)
    bases = sorted({r.network_id.split("@", 1)[0] for r in table})
    names = ["paper's recipe"] + sorted({remedy_name(r) for r in table if is_remedy_row(r)})
    fig = new_figure(max(8, 1.2 * len(names) * len(bases) / 2), 4.4)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(names)
    colours = [f"C{i}" for i in range(len(names))]
    for j, name in enumerate(names):
        xs, vals, lo, hi = [], [], [], []
        for i, base in enumerate(bases):
            rid = base if name == "paper's recipe" else f"{base}{REMEDY_TAG}{name}"
            row = next((r for r in table if r.network_id == rid), None)
            if row is None:
                continue
            v = row.ours.percent("full")
            a, b = row.ours.full_ci()
            xs.append(i + (j - (len(names) - 1) / 2) * width)
            vals.append(v)
            lo.append(max(0.0, v - a))
            hi.append(max(0.0, b - v))
        if xs:
            ax.bar(xs, vals, width=width * 0.95, yerr=np.array([lo, hi]), capsize=2, color=colours[j], label=name)
    labels = [next(r.controller for r in table if r.network_id == b) for b in bases]
    ax.set_xticks(range(len(bases)), [f"{b} {c}" for b, c in zip(bases, labels)])
    ax.axhline(98, color="black", lw=0.8, ls="--", label="98 % goal")
    horizons = sorted({r.horizon for r in table if r.horizon is not None})
    ax.set(ylim=(0, 115), ylabel="full insertion %, hole random",
           title=f"remedies for compounding error (K = {', '.join(map(str, horizons))})")
    ax.set_yticks(range(0, 101, 20))
    ax.legend(fontsize=7, ncol=min(4, len(names) + 1), loc="upper center")
    return save_figure(fig, path)
