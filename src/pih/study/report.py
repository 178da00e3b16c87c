"""The study's report: Table 2 beside ours (markdown, CSV), comparisons, figures.

Statistics. A row pools every training seed's insertions under one protocol; the full-insertion
rate is reported with its Wilson 95 % score interval (:func:`wilson_interval`), which stays
inside [0, 100] and is honest at 0 % and 100 % with 20 trials, unlike the normal approximation.
With several seeds the spread of the per-seed rates (sample standard deviation) is given too.

Protocols. ``random``: the hole is drawn over the workspace (the paper's protocol for the
goal-independent controllers). ``fixed``: the hole at the training location (the paper's
protocol for the ee-based ones, which cannot know where a moved hole is); those rows also carry
their ``random`` result, beyond the paper, so the loss of goal independence is measured.

Classes. The comparison with the paper uses the paper's grades (:func:`pih.envs.outcomes.paper_grade`):
full; partial for a peg that entered the hole and stopped short, whether it stuck or tripped the
protective stop; touch for one that touched the platform without entering. The protective stop
is its own column; our five outcomes stay in theirs, and the failure classes read from the traces
(:mod:`pih.study.failures`) say why each failure happened.

Paired effects, intervals and verdicts on the paper's questions: :mod:`pih.study.questions`.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pih.envs.outcomes import OUTCOMES, PAPER_GRADES
from pih.io import atomic_path
from pih.study.failures import FAILURE_MODES, count_modes
from pih.study.paper_table import CONTROLLER_ORDER, EEF_NOTE, HORIZONS, TABLE2, PaperRow
from pih.study.questions import Answer
from pih.study.stats import Z95, seed_mean_std, wilson_interval  # noqa: F401  (Z95, wilson_interval: re-exported)

PAPER_COLOURS = {1: "tab:blue", 2: "tab:green", 3: "m"}
"""The trajectory figure's colours: blue, green, magenta for K = 1, 2, 3, as in the paper."""


# ---------------------------------------------------------------------------------------- rows
@dataclass(frozen=True)
class Pooled:
    """Outcome counts pooled over evaluation records (one per training seed)."""

    counts: Mapping[str, int]
    n: int
    per_seed_full: tuple[float, ...] = ()
    """Full-insertion percentage of each record."""
    paper_counts: Mapping[str, int] = field(default_factory=dict)
    """Counts of the paper's grades (:data:`pih.envs.outcomes.PAPER_GRADES`)."""
    stops: int = 0
    """Episodes the protective stop ended."""
    modes: Mapping[str, int] = field(default_factory=dict)
    """Failure classes read from the traces (:mod:`pih.study.failures`)."""
    peak_force_mean: float | None = None
    """Mean over episodes of each episode's peak contact force (N, the stop's 10 ms window mean)."""
    peak_force_max: float | None = None
    """The largest peak contact force of any episode (N)."""
    steps_to_insert: float | None = None
    """Mean control steps of the full insertions."""

    @classmethod
    def of(cls, records: Sequence[Mapping[str, Any]]) -> "Pooled":
        """Counts are recomputed from the episodes themselves, never read from the summaries."""
        episodes = [e for r in records for e in r["episodes"]]
        counts = {o: sum(1 for e in episodes if e["outcome"] == o) for o in OUTCOMES}
        paper = {g: sum(1 for e in episodes if e.get("paper_outcome") == g) for g in PAPER_GRADES}
        stops = sum(1 for e in episodes if e.get("protective_stop"))
        per_seed = tuple(100.0 * sum(e["outcome"] == "full" for e in r["episodes"]) / max(1, len(r["episodes"]))
                         for r in records)
        modes = count_modes(episodes) if any("trace" in e for e in episodes) else {}
        forces = [float(e["peak_force"]) for e in episodes if e.get("peak_force") is not None]
        steps = [int(e["steps"]) for e in episodes if e["outcome"] == "full" and "steps" in e]
        return cls(counts, len(episodes), per_seed, paper, stops, modes,
                   float(np.mean(forces)) if forces else None, float(np.max(forces)) if forces else None,
                   float(np.mean(steps)) if steps else None)

    def paper_percent(self, grade: str) -> float:
        """Percent of episodes with the paper's grade ``grade``."""
        return 100.0 * self.paper_counts.get(grade, 0) / self.n if self.n else 0.0

    def stop_percent(self) -> float:
        """Percent of episodes the protective stop ended."""
        return 100.0 * self.stops / self.n if self.n else 0.0

    def percent(self, outcome: str) -> float:
        """Percent of episodes with our outcome ``outcome``."""
        return 100.0 * self.counts[outcome] / self.n if self.n else 0.0

    def full_ci(self) -> tuple[float, float]:
        """Wilson 95 % interval of the full-insertion rate, percent."""
        lo, hi = wilson_interval(self.counts["full"], self.n)
        return 100.0 * lo, 100.0 * hi

    def seed_std(self) -> float | None:
        """Sample standard deviation of the per-seed full-insertion rates (points); None below two seeds."""
        k = len(self.per_seed_full)
        if k < 2:
            return None
        mean = sum(self.per_seed_full) / k
        return math.sqrt(sum((x - mean) ** 2 for x in self.per_seed_full) / (k - 1))

    def to_dict(self) -> dict:
        """JSON-ready dict (results.json rows' ``ours`` / ``random_hole``); rates in percent, forces in N."""
        lo, hi = self.full_ci()
        mean, _ = seed_mean_std(list(self.per_seed_full))
        return {"n": self.n, "counts": dict(self.counts), "percent": {o: self.percent(o) for o in OUTCOMES},
                "full_ci95": [lo, hi], "seeds": len(self.per_seed_full), "full_per_seed": list(self.per_seed_full),
                "full_seed_mean": mean, "full_seed_std": self.seed_std(),
                "paper_grades": {"counts": dict(self.paper_counts),
                                 "percent": {g: self.paper_percent(g) for g in PAPER_GRADES}},
                "protective_stop": {"count": self.stops, "percent": self.stop_percent()},
                "failure_modes": dict(self.modes), "peak_force_mean_n": self.peak_force_mean,
                "peak_force_max_n": self.peak_force_max, "steps_to_insert_mean": self.steps_to_insert}


@dataclass(frozen=True)
class Row:
    """One line of the table: a network (pooled over seeds) under the paper's protocol."""

    network_id: str
    description: str
    controller: str
    horizon: int | None
    goal_independent: bool | None
    protocol: str
    ours: Pooled
    random: Pooled | None = None
    """The randomised-hole result of an ee-based network (beyond the paper)."""
    paper: PaperRow | None = None
    note: str = ""
    test_loss_1step: tuple[float, ...] = ()
    """Each seed's 1-step test-split loss (mm^2) of the trained network (comparable across K)."""

    def to_dict(self) -> dict:
        """JSON-ready dict (one entry of results.json ``rows``)."""
        return {
            "network_id": self.network_id, "description": self.description, "controller": self.controller,
            "horizon": self.horizon, "goal_independent": self.goal_independent, "protocol": self.protocol,
            "ours": self.ours.to_dict(), "random_hole": None if self.random is None else self.random.to_dict(),
            "paper": None if self.paper is None else {"full": self.paper.full, "partial": self.paper.partial,
                                                      "touch": self.paper.touch},
            "note": self.note, "test_loss_1step": list(self.test_loss_1step),
        }


@dataclass
class Evals:
    """Evaluation records of the study by network ID and protocol (one record per seed)."""

    by_network: dict[str, dict[str, list[dict]]] = field(default_factory=dict)
    seeds: dict[tuple[str, str], list[int]] = field(default_factory=dict)
    """Training seed of each record, in the order of ``by_network``."""

    def add(self, network: str, protocol: str, record: dict, seed: int | None = None) -> None:
        """Add ``record`` under ``network`` and ``protocol``, with its training seed (default: its position)."""
        records = self.by_network.setdefault(network, {}).setdefault(protocol, [])
        seeds = self.seeds.setdefault((network, protocol), [])
        records.append(record)
        seeds.append(len(records) - 1 if seed is None else int(seed))

    def get(self, network: str, protocol: str) -> list[dict]:
        """The records of ``network`` under ``protocol`` (empty when there are none)."""
        return self.by_network.get(network, {}).get(protocol, [])

    def outcomes(self, network: str, protocol: str) -> dict[int, np.ndarray]:
        """``{training seed: (N,) 0/1 full insertion by episode index}`` (the pairing unit of
        :mod:`pih.study.questions`)."""
        out = {}
        for seed, record in zip(self.seeds.get((network, protocol), []), self.get(network, protocol)):
            episodes = sorted(record["episodes"], key=lambda e: e["episode"])
            out[seed] = np.array([e["outcome"] == "full" for e in episodes], dtype=float)
        return out


VARIANT_LABELS = {"enc-random": "encoder: random init", "enc-ssl": "encoder: self-supervised",
                  "enc-sim": "encoder: sim pretext", "enc-imagenet": "encoder: ImageNet",
                  "select-1step": "checkpoint by 1-step valid loss"}


def variant_label(variant: str) -> str:
    """What a row variant means, for the table (a remedy's description for ``remedy-<name>``)."""
    if variant.startswith("remedy-"):
        from pih.study.remedies import REMEDIES

        name = variant.removeprefix("remedy-")
        return f"remedy: {REMEDIES[name].description}" if name in REMEDIES else variant
    return VARIANT_LABELS.get(variant, variant)


def build_rows(evals: Evals, test_losses: Mapping[str, Sequence[float]] | None = None) -> list[Row]:
    """Rows for every network of Table 2 present in ``evals``, the confounder rows, then EEf and
    the expert reference; ``test_losses``: row ID -> each seed's 1-step test loss (mm^2)."""
    rows = _rows(evals)
    losses = test_losses or {}
    return [dataclasses.replace(r, test_loss_1step=tuple(losses.get(r.network_id, ()))) for r in rows]


def _rows(evals: Evals) -> list[Row]:
    rows = []
    for paper in TABLE2:
        protocol = "random" if paper.goal_independent else "fixed"
        records = evals.get(paper.network_id, protocol)
        if not records:
            continue
        extra = None if paper.goal_independent else _pooled_or_none(evals.get(paper.network_id, "random"))
        rows.append(Row(paper.network_id, paper.description, paper.controller, paper.horizon, paper.goal_independent,
                        protocol, Pooled.of(records), extra, paper))
    for row_id in sorted(n for n in evals.by_network if "@" in n):
        base, variant = row_id.split("@", 1)
        paper = next(p for p in TABLE2 if p.network_id == base)
        records = evals.get(row_id, "random")
        if records:
            remedy = variant.startswith("remedy-")
            rows.append(Row(row_id, f"{paper.description} [{variant_label(variant)}]", paper.controller,
                            paper.horizon, paper.goal_independent, "random", Pooled.of(records),
                            note="remedy row, beyond the paper" if remedy else "confounder row, beyond the paper"))
    if evals.get("eef", "fixed"):
        rows.append(Row("eef", "EEf (ee only; the multi-step loss's rollout model)", "eef", 1, False, "fixed",
                        Pooled.of(evals.get("eef", "fixed")), note=f"paper: {EEF_NOTE}"))
    if evals.get("expert", "random"):
        rows.append(Row("expert", "Scripted expert (told the hole position; reference)", "expert", None, None,
                        "random", Pooled.of(evals.get("expert", "random")), note="privileged reference, not in the paper"))
    return rows


def _pooled_or_none(records: list[dict]) -> Pooled | None:
    return Pooled.of(records) if records else None


# ---------------------------------------------------------------------------------------- comparisons
@dataclass(frozen=True)
class Comparison:
    """A group of networks pooled: our full-insertion rate beside the paper's mean."""

    question: str
    group: str
    ids: tuple[str, ...]
    ours: Pooled
    paper_full: float | None


COMPARISON_GROUPS: tuple[tuple[str, str, tuple[int, ...] | None, tuple[int, ...] | None], ...] = (
    ("horizon", "K = 1 (1-step loss)", (1,), None),
    ("horizon", "K = 2", (2,), None),
    ("horizon", "K = 3", (3,), None),
    ("modality", "vision only (x.1)", None, (1,)),
    ("modality", "vision + FT (x.4, x.7)", None, (4, 7)),
    ("modality", "vision + ee (x.3, x.6)", None, (3, 6)),
    ("modality", "vision + ee + FT (x.2, x.5)", None, (2, 5)),
    ("raw vs features", "raw (x.2, x.3, x.4)", None, (2, 3, 4)),
    ("raw vs features", "features (x.5, x.6, x.7)", None, (5, 6, 7)),
)
"""(question, group label, horizons or None for all, sub-IDs or None for all)."""


def comparisons(rows: Sequence[Row]) -> list[Comparison]:
    """The paper's questions as pooled groups of rows (paper protocol), plus goal independence."""
    table = {r.network_id: r for r in rows if r.paper is not None}
    out = []
    for question, label, horizons, subs in COMPARISON_GROUPS:
        ids = tuple(p.network_id for p in TABLE2 if p.network_id in table
                    and (horizons is None or p.horizon in horizons)
                    and (subs is None or int(p.network_id.split(".")[1]) in subs))
        if ids:
            pooled = _pool([table[i].ours for i in ids])
            out.append(Comparison(question, label, ids, pooled, sum(table[i].paper.full for i in ids) / len(ids)))
    ee_rows = [r for r in table.values() if r.random is not None]
    if ee_rows:
        ids = tuple(r.network_id for r in ee_rows)
        out.append(Comparison("goal independence", "ee-based, hole fixed", ids, _pool([r.ours for r in ee_rows]),
                              sum(r.paper.full for r in ee_rows) / len(ee_rows)))
        out.append(Comparison("goal independence", "ee-based, hole random", ids, _pool([r.random for r in ee_rows]), None))
    return out


def _pool(parts: Sequence[Pooled]) -> Pooled:
    counts = {o: sum(p.counts[o] for p in parts) for o in OUTCOMES}
    paper = {g: sum(p.paper_counts.get(g, 0) for p in parts) for g in PAPER_GRADES}
    return Pooled(counts, sum(p.n for p in parts), paper_counts=paper, stops=sum(p.stops for p in parts))


# ---------------------------------------------------------------------------------------- tables
CSV_COLUMNS = (
    "network_id", "description", "controller", "horizon", "goal_independent", "protocol", "seeds", "episodes",
    "full_pct", "full_ci95_low", "full_ci95_high", "full_seed_mean", "full_seed_std", "full_per_seed",
    "paper_grade_partial_pct", "paper_grade_touch_pct", "paper_grade_no_contact_pct", "protective_stop_pct",
    "partial_pct", "touch_pct", "force_abort_pct", "no_contact_pct",
    *(f"mode_{m}" for m in FAILURE_MODES), "paper_full_pct", "paper_partial_pct", "paper_touch_pct",
    "random_hole_full_pct", "random_hole_full_ci95_low", "random_hole_full_ci95_high", "random_hole_episodes",
    "test_loss_1step_mean",
)


def _fmt(x: float | None, digits: int = 1) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def csv_row(row: Row) -> dict[str, str]:
    """``row`` as strings keyed by :data:`CSV_COLUMNS`."""
    p = row.ours
    lo, hi = p.full_ci()
    mean, std = seed_mean_std(list(p.per_seed_full))
    d = {
        "network_id": row.network_id, "description": row.description, "controller": row.controller,
        "horizon": "" if row.horizon is None else str(row.horizon),
        "goal_independent": "" if row.goal_independent is None else ("yes" if row.goal_independent else "no"),
        "protocol": row.protocol, "seeds": str(len(p.per_seed_full)), "episodes": str(p.n),
        "full_pct": _fmt(p.percent("full")), "full_ci95_low": _fmt(lo), "full_ci95_high": _fmt(hi),
        "full_seed_mean": _fmt(mean), "full_seed_std": _fmt(std),
        "full_per_seed": " ".join(_fmt(x) for x in p.per_seed_full),
        **{f"paper_grade_{g}_pct": _fmt(p.paper_percent(g)) for g in PAPER_GRADES if g != "full"},
        "protective_stop_pct": _fmt(p.stop_percent()),
        **{f"{o}_pct": _fmt(p.percent(o)) for o in OUTCOMES if o != "full"},
        **{f"mode_{m}": str(p.modes[m]) if p.modes else "" for m in FAILURE_MODES},
        "paper_full_pct": "" if row.paper is None else str(row.paper.full),
        "paper_partial_pct": "" if row.paper is None else str(row.paper.partial),
        "paper_touch_pct": "" if row.paper is None else str(row.paper.touch),
    }
    rnd = row.random
    rlo, rhi = rnd.full_ci() if rnd else (None, None)
    d.update({"random_hole_full_pct": _fmt(rnd.percent("full")) if rnd else "", "random_hole_full_ci95_low": _fmt(rlo),
              "random_hole_full_ci95_high": _fmt(rhi), "random_hole_episodes": str(rnd.n) if rnd else ""})
    d["test_loss_1step_mean"] = (_fmt(sum(row.test_loss_1step) / len(row.test_loss_1step), 4)
                                 if row.test_loss_1step else "")
    return d


def table_csv(rows: Sequence[Row]) -> str:
    """The table as CSV text (one line per row, :data:`CSV_COLUMNS`)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(csv_row(row))
    return buffer.getvalue()


def full_cell(p: Pooled) -> str:
    """The table's full-insertion cell: ``**rate**`` % with its Wilson 95 % interval."""
    lo, hi = p.full_ci()
    return f"**{p.percent('full'):.0f}** [{lo:.0f}, {hi:.0f}]"


def seeds_cell(p: Pooled) -> str:
    """Each seed's full %, then mean ± sample std across seeds (blank for one seed)."""
    if len(p.per_seed_full) < 2:
        return ""
    mean, std = seed_mean_std(list(p.per_seed_full))
    return f"{' / '.join(f'{x:.0f}' for x in p.per_seed_full)} ({mean:.0f} ± {std:.0f})"


MODE_ABBREVIATIONS = {"landing_impact": "landing", "jammed": "jammed", "partial": "stuck", "drifted": "drifted",
                      "pushed_misaligned": "pushed", "stalled": "stalled"}


def _modes_cell(p: Pooled) -> str:
    if not p.modes:
        return ""
    parts = [f"{MODE_ABBREVIATIONS[m]} {p.modes[m]}" for m in FAILURE_MODES if p.modes.get(m)]
    if p.modes.get("untraced"):
        parts.append(f"untraced {p.modes['untraced']}")
    return ", ".join(parts)


def _md_row(row: Row) -> str:
    p = row.ours
    paper = (f"{row.paper.full} / {row.paper.partial} / {row.paper.touch}" if row.paper else row.note or "")
    gi = "" if row.goal_independent is None else ("**yes**" if row.goal_independent else "no")
    rnd = full_cell(row.random) if row.random else ("= protocol" if row.goal_independent else "")
    grades = f"{p.paper_percent('partial'):.0f} / {p.paper_percent('touch') + p.paper_percent('no_contact'):.0f}"
    ours = " / ".join(f"{p.percent(o):.0f}" for o in OUTCOMES if o != "full")
    loss = f"{sum(row.test_loss_1step) / len(row.test_loss_1step):.3g}" if row.test_loss_1step else ""
    cells = [row.network_id, row.description, gi, row.protocol, str(p.n), full_cell(p), seeds_cell(p), grades,
             f"{p.stop_percent():.0f}", paper, ours, _modes_cell(p), rnd, loss]
    return "| " + " | ".join(cells) + " |"


MD_HEADER = (
    "| ID | Model | Goal indep. | Hole | n | Full % [95% CI] | Full % per seed (mean ± sd) "
    "| Partial / touch % (paper's grades) | Stop % | Paper full / partial / touch % "
    "| Ours: partial / touch / force abort / no contact % | Failure modes (from traces) | Full %, hole random "
    "| Test 1-step loss (mm²) |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def answers_markdown(answers: Sequence[Answer]) -> list[str]:
    """The paired comparisons as markdown lines (a table)."""
    if not answers:
        return []
    lines = ["", "## The paper's questions, paired (difference in full-insertion points, a - b)", ""]
    return lines + answers_table(answers)


def answers_table(answers: Sequence[Answer]) -> list[str]:
    """Paired answers as a markdown table: question, comparison, claim, scope, effect, verdict."""
    lines = ["| Question | Comparison (a vs b) | Claim | Scope | n pairs | a % | b % | Effect [95% CI] "
             "| a only / b only | McNemar p | Verdict |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in answers:
        e = a.effect
        lines.append(f"| {a.question.question} | {a.question.label} | {a.question.claim} | {a.question.scope} "
                     f"| {e.n} | {e.a_full:.0f} | {e.b_full:.0f} | **{e.effect:+.1f}** [{e.low:+.1f}, {e.high:+.1f}] "
                     f"| {e.a_only} / {e.b_only} | {e.p_exact:.2g} | **{a.verdict}** |")
    return lines


def table_markdown(rows: Sequence[Row], comps: Sequence[Comparison], title: str, notes: Sequence[str],
                   answers: Sequence[Answer] = ()) -> str:
    """The table, the paired answers, the pooled comparisons and the notes as a markdown document."""
    from pih.study.remedy_report import is_remedy_row, remedies_markdown

    lines = [f"# {title}", "", MD_HEADER]
    lines += [_md_row(r) for r in rows if not is_remedy_row(r)]
    lines += answers_markdown([a for a in answers if not a.question.scope.startswith("remedy")])
    lines += remedies_markdown(rows, answers)
    if comps:
        lines += ["", "## The paper's questions, pooled rates (full insertion %, 95% Wilson CI)", "",
                  "| Question | Group | Networks | n | Ours | Paper (mean of rows) |", "|---|---|---|---|---|---|"]
        for c in comps:
            paper = "" if c.paper_full is None else f"{c.paper_full:.0f}"
            lines.append(f"| {c.question} | {c.group} | {', '.join(c.ids)} | {c.ours.n} | {full_cell(c.ours)} | {paper} |")
    lines += ["", *[f"- {n}" for n in notes], ""]
    return "\n".join(lines)


def default_notes(episodes: int, seeds: int) -> list[str]:
    """The notes under the table: how rows pool seeds and insertions, what the brackets are."""
    return [
        f"Each row pools {seeds} training seed(s) x {episodes} insertions; brackets: Wilson 95% interval"
        + ("; per seed: each training seed's full %, then their mean ± sample standard deviation." if seeds > 1 else "."),
        "Hole: the paper's protocol for the row: `random` over the workspace for goal-independent controllers, "
        "`fixed` at the training location for ee-based ones. The last column re-tests ee-based controllers with "
        "the hole randomised (beyond the paper).",
        "The paper's grades count where the peg got: partial = entered the hole (deeper than 1 mm) and stopped "
        "short of 12 mm, whether it stuck or tripped the protective stop; touch = touched the platform without "
        "entering (no contact, never touching, is added to it: the paper had none). Stop % = episodes ended by "
        "the protective stop (50 N), whatever their grade. Our own five outcomes are in their own column.",
        "Failure modes: read from each failed episode's trace (pih.study.failures): landing impact, jammed against "
        "the wall inside the hole, stuck inside (partial), drifted away in contact, pushed while misaligned on the "
        "surface, stalled.",
        "Every network faces the same initial conditions relative to the hole, in every protocol (one evaluation "
        "seed; the start and the hole come from separate streams), so rows are paired comparisons: the paired "
        "table gives the effects with a two-way cluster bootstrap interval over training seeds and the "
        "initial conditions they share, and McNemar's exact test (cells as if independent); verdict: supported / contradicted when the interval excludes 0.",
    ]


# ---------------------------------------------------------------------------------------- figures
def new_figure(width: float, height: float) -> Any:
    """A matplotlib Figure of ``width`` x ``height`` inches at 110 dpi on the Agg canvas (no pyplot
    state: safe in worker processes); the study's figures, the remedies' and the sweep's share it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, path: Path, tight: bool = True) -> Path:
    """Write ``fig`` to ``path`` as PNG atomically (tight layout first unless ``tight`` is off); returns ``path``."""
    if tight:
        fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def figure_success(rows: Sequence[Row], path: Path) -> Path:
    """Full-insertion % by controller (groups) and horizon (bars), with Wilson 95 % whiskers:
    (left) under the paper's protocol, the paper's numbers as black crosses; (right) hole random."""
    import numpy as np

    table = {r.network_id: r for r in rows if r.paper is not None}
    fig = new_figure(12, 4.2)
    x = np.arange(len(CONTROLLER_ORDER))
    for panel, (title, pick) in enumerate((("paper's protocol (ee-based: hole fixed)", lambda r: r.ours),
                                           ("hole randomised over the workspace", lambda r: r.random or r.ours))):
        ax = fig.add_subplot(1, 2, panel + 1)
        for j, k in enumerate(HORIZONS):
            ids = [f"{k}.{i + 1}" for i in range(len(CONTROLLER_ORDER))]
            present = [(i, table[n]) for i, n in enumerate(ids) if n in table]
            if not present:
                continue
            xs = np.array([x[i] + (j - 1) * 0.27 for i, _ in present])
            vals = [pick(r).percent("full") for _, r in present]
            cis = [pick(r).full_ci() for _, r in present]
            err = np.array([[v - lo for v, (lo, _) in zip(vals, cis)], [hi - v for v, (_, hi) in zip(vals, cis)]])
            err = np.clip(err, 0.0, None)  # at 0 % or 100 % the bound equals the rate up to rounding
            ax.bar(xs, vals, width=0.25, yerr=err, capsize=2, color=PAPER_COLOURS[k], alpha=0.8, label=f"K={k}")
            if panel == 0:
                ax.scatter(xs, [r.paper.full for _, r in present], marker="x", color="black", zorder=3,
                           label="paper" if j == 0 else None)
        ax.set_xticks(x, [c.replace("resnet", "R") for c in CONTROLLER_ORDER], rotation=30, ha="right")
        ax.set(ylim=(0, 122), ylabel="full insertion %", title=title)
        ax.set_yticks(range(0, 101, 20))
        ax.legend(fontsize=8, loc="upper center", ncol=4)
    return save_figure(fig, path)


def figure_trajectories(records: Mapping[int, Mapping[str, Any]], path: Path) -> Path:
    """The paper's trajectory figure: the ResNet controller with K = 1, 2, 3 from one start,
    (left) top view of the tip relative to the hole centre, mm; (right) tip height over the rim."""
    import numpy as np

    fig = new_figure(10, 4.2)
    top, side = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for k, record in sorted(records.items()):
        episode = record["episodes"][0]
        ee = np.asarray(episode["ee"], dtype=float)
        hole = np.asarray(episode["hole_position"], dtype=float)
        rel = (ee - hole) * 1000.0
        label = f"K={k}: {episode['outcome']} ({episode['steps']} steps)"
        top.plot(rel[:, 0], rel[:, 1], color=PAPER_COLOURS.get(k, "grey"), label=label)
        top.scatter(rel[:1, 0], rel[:1, 1], color=PAPER_COLOURS.get(k, "grey"), marker="o")
        top.scatter(rel[-1:, 0], rel[-1:, 1], color=PAPER_COLOURS.get(k, "grey"), marker="s")
        side.plot(np.arange(len(rel)), rel[:, 2], color=PAPER_COLOURS.get(k, "grey"), label=f"K={k}")
    top.add_patch(_hole_circle())
    top.set(xlabel="x - hole (mm)", ylabel="y - hole (mm)", title="ResNet, top view (o start, s end)", aspect="equal")
    top.legend(fontsize=8)
    side.axhline(0.0, color="grey", linestyle=":", label="rim")
    side.set(xlabel="step (0.05 s)", ylabel="tip height over the rim (mm)", title="ResNet, height")
    side.legend(fontsize=8)
    return save_figure(fig, path)


def _hole_circle() -> Any:
    from matplotlib.patches import Circle

    from pih.sim.scene import SceneConfig

    return Circle((0.0, 0.0), SceneConfig().hole_radius * 1000.0, fill=False, color="black", linestyle="--")


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    """A run's ``metrics.csv`` as rows of floats (empty when missing)."""
    path = Path(run_dir) / "metrics.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def figure_loss_curves(runs: Mapping[str, tuple[str, int, Path]], path: Path) -> Path:
    """Validation loss per epoch (mm^2, log) of every network, one panel per horizon K.

    ``runs``: label -> (controller, horizon, run folder); EEf is drawn dashed in the K = 1 panel.
    """
    fig = new_figure(13, 4)
    axes = {k: fig.add_subplot(1, len(HORIZONS), i + 1) for i, k in enumerate(HORIZONS)}
    for label, (controller, horizon, run_dir) in runs.items():
        metrics = read_metrics(run_dir)
        if not metrics or horizon not in axes:
            continue
        style = {"linestyle": "--", "color": "black"} if controller == "eef" else {}
        axes[horizon].plot([m["epoch"] for m in metrics], [m["valid_loss"] for m in metrics], label=label, **style)
    for k, ax in axes.items():
        ax.set(yscale="log", xlabel="epoch", ylabel="valid loss (mm^2)", title=f"K = {k}")
        if ax.lines:
            ax.legend(fontsize=7)
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------- failure figures
FT_FED: tuple[int, ...] = (2, 4, 5, 7)
"""Sub-IDs of the controllers that read F/T (x.2, x.4, x.5, x.7)."""


def has_traces(evals: Evals) -> bool:
    """Whether any record of the study kept a trace."""
    return any("trace" in e for nets in evals.by_network.values() for recs in nets.values()
               for r in recs for e in r["episodes"])


def _traced(evals: Evals, network: str, protocol: str, failed: bool) -> list[dict]:
    return [e for r in evals.get(network, protocol) for e in r["episodes"]
            if "trace" in e and (e["outcome"] != "full") == failed]


def figure_failure_traces(evals: Evals, path: Path, per_panel: int = 12) -> Path:
    """Contact force (N, top of each pair) and lateral error to the hole axis (mm, bottom) against
    step for the failed episodes of every F/T-fed row under its protocol (up to ``per_panel``
    each, thin red), the expert's traced episodes beside them (black)."""
    expert = _traced(evals, "expert", "random", failed=False)[:per_panel]
    fig = new_figure(16, 9)
    grid = fig.add_gridspec(2 * len(HORIZONS), len(FT_FED), hspace=0.5)
    for j, sub in enumerate(FT_FED):
        for i, k in enumerate(HORIZONS):
            nid = f"{k}.{sub}"
            paper = next(p for p in TABLE2 if p.network_id == nid)
            failed = _traced(evals, nid, "random" if paper.goal_independent else "fixed", failed=True)
            force, lateral = fig.add_subplot(grid[2 * i, j]), fig.add_subplot(grid[2 * i + 1, j])
            for e in expert:
                force.plot(e["trace"]["contact_force"], color="black", lw=0.8)
                lateral.plot(e["trace"]["lateral_error"], color="black", lw=0.8)
            for e in failed[:per_panel]:
                force.plot(e["trace"]["contact_force"], color="tab:red", lw=0.6, alpha=0.6)
                lateral.plot(e["trace"]["lateral_error"], color="tab:red", lw=0.6, alpha=0.6)
            force.set_title(f"{nid} {paper.controller}: {len(failed)} failures traced", fontsize=8)
            force.set_ylabel("force N", fontsize=7)
            lateral.set(yscale="symlog", ylim=(0, 40))
            lateral.axhline(0.35, color="grey", ls=":", lw=0.8)
            lateral.set_ylabel("lateral mm", fontsize=7)
            for ax in (force, lateral):
                ax.tick_params(labelsize=6)
    fig.suptitle("F/T-fed controllers' failures (red) beside the expert (black); dotted: half the clearance", fontsize=9)
    fig.subplots_adjust(left=0.05, right=0.98, top=0.93, bottom=0.04, wspace=0.3)
    return save_figure(fig, path, tight=False)


def _closed_loop_ft(evals: Evals) -> np.ndarray:
    """Every F/T reading (M, 6) in the traces of the F/T-fed rows."""
    parts = []
    for network, protocols in evals.by_network.items():
        base = network.split("@")[0]
        if "." not in base or int(base.split(".")[1]) not in FT_FED:
            continue
        for records in protocols.values():
            parts += [np.asarray(e["trace"]["ft"], dtype=float) for r in records for e in r["episodes"] if "trace" in e]
    return np.concatenate(parts) if parts else np.zeros((0, 6))


def _train_ft(data: Path | None) -> np.ndarray | None:
    if data is None:
        return None
    from pih.data.hdf5 import load_split

    return np.asarray(load_split(data, "train", ("ft",)).arrays["ft"], dtype=float)


def figure_ft_range(evals: Evals, data: Path | None, path: Path) -> Path:
    """Histograms of fx, fy, fz (N) that the F/T-fed controllers met in closed loop (traced
    episodes), beside the training split's, with the training range shaded."""
    seen, train = _closed_loop_ft(evals), _train_ft(data)
    fig = new_figure(12, 3.6)
    for axis, name in enumerate(("fx", "fy", "fz")):
        ax = fig.add_subplot(1, 3, axis + 1)
        values = [v for v in (seen[:, axis] if len(seen) else None, None if train is None else train[:, axis])
                  if v is not None]
        if not values:
            continue
        lo, hi = min(v.min() for v in values), max(v.max() for v in values)
        bins = np.linspace(lo, hi + 1e-9, 60)
        if train is not None:
            ax.axvspan(train[:, axis].min(), train[:, axis].max(), color="tab:green", alpha=0.15, label="train range")
            ax.hist(train[:, axis], bins=bins, density=True, color="tab:green", alpha=0.6, label="train split")
        if len(seen):
            ax.hist(seen[:, axis], bins=bins, density=True, histtype="step", color="tab:red", label="closed loop")
        ax.set(yscale="log", xlabel=f"{name} (N)", title=f"{name}: closed loop vs demonstrations")
        ax.legend(fontsize=7)
    return save_figure(fig, path)
