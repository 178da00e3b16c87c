"""``report.html``: the study on one self-contained page.

What is on it, all from what the study already produced (data flows one way, study -> page):
Table 2 beside the paper's (:func:`pih.study.report.build_rows`), the paper's questions with
their paired intervals and verdicts (:mod:`pih.study.questions`), the pooled rates, the figures
(``figures/*.png``), and per row one full insertion and one failure played back from their
traces (:mod:`pih.study.playback`): wrist view and outside view, the F/T trace under them. Every
table sorts by a click on a column's header.

Self-contained: the styles and the one script are inline, every image is a ``data:`` URI, and
nothing refers to another file or host, so the page opens from ``file://`` anywhere and loads
nothing (tests/test_report_html.py checks it in headless Chromium). Standard library only
(``html.escape``, ``base64``).
"""

from __future__ import annotations

import base64
import html
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pih.envs.outcomes import OUTCOMES
from pih.io import atomic_path
from pih.study.failures import FAILURE_MODES
from pih.study.playback import Clip, RowClips
from pih.study.report import MODE_ABBREVIATIONS, Comparison, Pooled, Row
from pih.study.stats import seed_mean_std

FIGURES: tuple[tuple[str, str], ...] = (
    ("success_by_controller", "Full insertion by controller and horizon K, with Wilson 95 % intervals; "
                              "crosses: the paper's numbers"),
    ("trajectories", "ResNet with K = 1, 2, 3 from the same start: top view and height of the tip"),
    ("failure_traces", "F/T-fed controllers' failures (red) beside the expert (black): contact force and "
                       "lateral error by step"),
    ("ft_range", "F/T readings met in closed loop against the training split's"),
    ("loss_curves", "Validation loss per epoch of every network"),
)
"""Known figures in page order, with captions; any other PNG in ``figures/`` follows them."""

MIN_FRAME_MS = 100
"""Playback never shows a frame for less than this (short episodes play at most at half speed)."""

WRIST_SCALE = 2
OUTSIDE_SCALE = 1.5
"""On-page magnification of the wrist (60 px) and outside (160 x 120 px) frames."""


@dataclass(frozen=True)
class Page:
    """Everything the page shows (plain values made by the study)."""

    title: str
    rows: Sequence[Row]
    comparisons: Sequence[Comparison] = ()
    answers: Sequence[Any] = ()
    """:class:`pih.study.questions.Answer` values."""
    figures: Mapping[str, Path] = field(default_factory=dict)
    """Figure name (file stem) -> PNG file."""
    clips: Mapping[str, RowClips] = field(default_factory=dict)
    """Row ID -> what it plays back."""
    playback_note: str = ""
    """Why nothing is played back (e.g. no OpenGL backend), else empty."""
    notes: Sequence[str] = ()
    settings: Mapping[str, Any] = field(default_factory=dict)
    provenance: Mapping[str, Any] = field(default_factory=dict)


def esc(x: Any) -> str:
    """``x`` as HTML-escaped text (quotes too)."""
    return html.escape(str(x), quote=True)


def data_uri(payload: bytes, mime: str) -> str:
    """``payload`` as a ``data:`` URI of type ``mime`` (base64)."""
    return f"data:{mime};base64,{base64.b64encode(payload).decode('ascii')}"


# ---------------------------------------------------------------------------------------- cells
def _cell(text: Any, sort: float | int | str | None = None, cls: str = "", raw: bool = False) -> str:
    """A ``<td>``; ``sort`` is the value the column sorts by (blank cells sort last; a cell without one
    is blank to sorting, so a text column passes its text)."""
    value = "" if sort is None or (isinstance(sort, float) and not math.isfinite(sort)) else sort
    attrs = f' data-v="{esc(value)}"' if value != "" else ""
    cls = cls or ("num" if isinstance(sort, (int, float)) and not isinstance(sort, bool) else "")
    attrs += f' class="{cls}"' if cls else ""
    return f"<td{attrs}>{text if raw else esc(text)}</td>"


def _pct(x: float) -> str:
    return f"{x:.0f}"


def _ci(p: Pooled) -> tuple[str, float]:
    lo, hi = p.full_ci()
    return f"[{lo:.0f}, {hi:.0f}]", lo


def _modes(p: Pooled) -> str:
    parts = [f"{MODE_ABBREVIATIONS[m]} {p.modes[m]}" for m in FAILURE_MODES if p.modes.get(m)]
    if p.modes.get("untraced"):
        parts.append(f"untraced {p.modes['untraced']}")
    return ", ".join(parts)


def _seeds(p: Pooled) -> tuple[str, float | None]:
    if len(p.per_seed_full) < 2:
        return "", None
    mean, std = seed_mean_std(list(p.per_seed_full))
    return f"{' / '.join(_pct(x) for x in p.per_seed_full)} ({mean:.0f} ± {std:.0f})", std


TABLE2_HEADER: tuple[tuple[str, str], ...] = (
    ("ID", "paper ID (K.controller); confounder rows carry @variant"),
    ("Model", "the paper's model description"),
    ("Goal indep.", "goal-independent controllers do not read ee"),
    ("Hole", "the paper's protocol for the row: random for goal-independent controllers, fixed for ee-based"),
    ("n", "insertions pooled over training seeds"),
    ("Full %", "our full insertions"),
    ("95% CI", "Wilson 95 % interval of our full %"),
    ("Per seed", "each training seed's full %, then mean ± sd; sorts by the sd across seeds"),
    ("Paper full %", "the paper's Table 2 (20 insertions on the real robot)"),
    ("Ours − paper", "full-insertion points, ours minus the paper's"),
    ("Partial %", "ours, the paper's grade: entered the hole and stopped short"),
    ("Paper partial %", "the paper's Table 2"),
    ("Touch %", "ours, the paper's grade: touched without entering (no contact added)"),
    ("Paper touch %", "the paper's Table 2"),
    ("Stop %", "episodes ended by the 50 N protective stop"),
    ("Ours p / t / fa / nc %", "our own outcomes: partial / touch / force abort / no contact"),
    ("Failure modes", "classes read from each failed episode's trace (pih.study.failures)"),
    ("Full %, hole random", "ee-based rows re-tested with the hole randomised (beyond the paper) [Wilson 95 %]"),
    ("Test loss (mm²)", "1-step test-split loss, mean over seeds"),
    ("Played back", "episodes replayed below"),
)


def table2_row(index: int, row: Row, clips: RowClips | None) -> str:
    """One ``<tr>`` of Table 2: our pooled result beside the paper's (the paper's grades)."""
    p, paper = row.ours, row.paper
    full = p.percent("full")
    ci, lo = _ci(p)
    seeds, std = _seeds(p)
    touch = p.paper_percent("touch") + p.paper_percent("no_contact")
    gi = "" if row.goal_independent is None else ("yes" if row.goal_independent else "no")
    if row.random is not None:
        rci, _ = _ci(row.random)
        random_cell = _cell(f"{_pct(row.random.percent('full'))} {rci}", row.random.percent("full"))
    else:
        random_cell = _cell("= protocol" if row.goal_independent else "")
    loss = sum(row.test_loss_1step) / len(row.test_loss_1step) if row.test_loss_1step else None
    played = _played(row.network_id, clips)
    model = row.description if not row.note else f"{row.description} ({row.note})"
    outcomes = [p.percent(o) for o in OUTCOMES if o != "full"]
    cells = [
        _cell(f'<a href="#play-{esc(_anchor(row.network_id))}">{esc(row.network_id)}</a>', index, raw=True),
        _cell(model, model), _cell(gi, gi), _cell(row.protocol, row.protocol), _cell(p.n, p.n),
        _cell(f"<b>{_pct(full)}</b>", full, raw=True), _cell(ci, lo), _cell(seeds, std),
        _cell("" if paper is None else paper.full, None if paper is None else paper.full),
        _cell("" if paper is None else f"{full - paper.full:+.0f}", None if paper is None else full - paper.full),
        _cell(_pct(p.paper_percent("partial")), p.paper_percent("partial")),
        _cell("" if paper is None else paper.partial, None if paper is None else paper.partial),
        _cell(_pct(touch), touch),
        _cell("" if paper is None else paper.touch, None if paper is None else paper.touch),
        _cell(_pct(p.stop_percent()), p.stop_percent()),
        # zero-padded, so that comparing the texts compares the percentages in order (partial first)
        _cell(" / ".join(_pct(x) for x in outcomes), "/".join(f"{x:05.1f}" for x in outcomes), cls="num"),
        _cell(_modes(p), sum(v for k, v in p.modes.items() if k != "untraced") if p.modes else None),
        random_cell,
        _cell("" if loss is None else f"{loss:.3g}", loss),
        _cell(played, " ".join(_played_kinds(clips)), raw=True),
    ]
    return f'<tr data-row="{esc(row.network_id)}">{"".join(cells)}</tr>'


def _played_kinds(clips: RowClips | None) -> list[str]:
    if clips is None:
        return []
    return [kind for kind, clip in (("success", clips.success), ("failure", clips.failure)) if clip is not None]


def _played(network_id: str, clips: RowClips | None) -> str:
    return " · ".join(f'<a href="#play-{esc(_anchor(network_id))}">{kind}</a>' for kind in _played_kinds(clips))


def _anchor(network_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in network_id)


def _header(names: Sequence[str | tuple[str, str]]) -> str:
    """A ``<thead>``; a name is a label or (label, what the column holds)."""
    ths = []
    for n in names:
        label, what = (n, n) if isinstance(n, str) else n
        ths.append(f'<th scope="col" title="{esc(what)}; click to sort">{esc(label)}</th>')
    return f"<thead><tr>{''.join(ths)}</tr></thead>"


def table2(rows: Sequence[Row], clips: Mapping[str, RowClips]) -> str:
    """The HTML of Table 2 beside ours, one row per network, with links to its playback."""
    body = "".join(table2_row(i, r, clips.get(r.network_id)) for i, r in enumerate(rows))
    return (f'<div class="scroll"><table id="table2" class="sortable">{_header(TABLE2_HEADER)}'
            f"<tbody>{body}</tbody></table></div>")


# ---------------------------------------------------------------------------------------- questions
ANSWER_HEADER = ("Question", "Scope", "Comparison (a vs b)", "Claim", "n pairs", "a %", "b %",
                 "Effect a − b (points)", "95% CI", "Interval", "a only / b only", "McNemar p", "Verdict")


def interval_span(answers: Sequence[Any]) -> float:
    """The interval column's common half-range, points: the widest bound, rounded up to 10."""
    widest = max((max(abs(a.effect.low), abs(a.effect.high)) for a in answers), default=0.0)
    return float(min(100, max(10, 10 * math.ceil(widest / 10))))


def interval_svg(effect: float, low: float, high: float, span: float = 100.0) -> str:
    """A small forest-plot mark on -``span`` .. +``span`` points: the interval as a bar, the
    effect as a dot, 0 as a dotted line."""
    w, h = 160, 18

    def x(v: float) -> float:
        return round(w / 2 + max(-span, min(span, v)) / span * (w / 2 - 4), 1)

    return (f'<svg class="ci" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" '
            f'aria-label="{effect:+.1f} [{low:+.1f}, {high:+.1f}]">'
            f'<line x1="{w / 2}" y1="1" x2="{w / 2}" y2="{h - 1}" class="zero"/>'
            f'<line x1="{x(low)}" y1="{h / 2}" x2="{x(high)}" y2="{h / 2}" class="bar"/>'
            f'<circle cx="{x(effect)}" cy="{h / 2}" r="3.5" class="dot"/></svg>')


def answers_table(answers: Sequence[Any]) -> str:
    """The HTML table of the paired answers: effect (points), interval drawing, verdict."""
    if not answers:
        return "<p>No question could be answered: its networks were not all evaluated.</p>"
    lines, span = [], interval_span(answers)
    for a in answers:
        q, e = a.question, a.effect
        lines.append(f'<tr class="{"pooled" if q.scope == "pooled" else "part"}">' + "".join([
            _cell(q.question, q.question), _cell(q.scope, q.scope), _cell(q.label, q.label),
            _cell(q.claim, q.claim), _cell(e.n, e.n),
            _cell(_pct(e.a_full), e.a_full), _cell(_pct(e.b_full), e.b_full),
            _cell(f"<b>{e.effect:+.1f}</b>", e.effect, raw=True), _cell(f"[{e.low:+.1f}, {e.high:+.1f}]", e.low),
            _cell(interval_svg(e.effect, e.low, e.high, span), e.effect, raw=True),
            _cell(f"{e.a_only} / {e.b_only}", e.a_only - e.b_only), _cell(f"{e.p_exact:.2g}", e.p_exact),
            _cell(f'<span class="verdict {esc(a.verdict)}">{esc(a.verdict)}</span>', a.verdict, raw=True),
        ]) + "</tr>")
    return (f'<p class="hint">Interval column: −{span:.0f} to +{span:.0f} points, the dotted line at 0; '
            f"pooled questions (the paper's) in bold, their parts per controller or horizon below them.</p>"
            f'<div class="scroll"><table id="answers" class="sortable">{_header(ANSWER_HEADER)}'
            f"<tbody>{''.join(lines)}</tbody></table></div>")


def comparisons_table(comps: Sequence[Comparison]) -> str:
    """The HTML table of the pooled rates (full insertion, %, Wilson intervals) beside the paper's."""
    if not comps:
        return ""
    lines = []
    for c in comps:
        ci, lo = _ci(c.ours)
        full = c.ours.percent("full")
        lines.append("<tr>" + "".join([
            _cell(c.question, c.question), _cell(c.group, c.group), _cell(", ".join(c.ids), ", ".join(c.ids)),
            _cell(c.ours.n, c.ours.n),
            _cell(f"<b>{_pct(full)}</b>", full, raw=True), _cell(ci, lo),
            _cell("" if c.paper_full is None else _pct(c.paper_full), c.paper_full),
        ]) + "</tr>")
    header = _header(("Question", "Group", "Networks", "n", "Full % (ours)", "95% CI", "Paper (mean of rows) %"))
    return (f'<div class="scroll"><table id="pooled" class="sortable">{header}'
            f'<tbody>{"".join(lines)}</tbody></table></div>')


# ---------------------------------------------------------------------------------------- figures
def figures_section(figures: Mapping[str, Path]) -> str:
    """The figures (PNG files by title) as inline images."""
    known = dict(FIGURES)
    order = [n for n, _ in FIGURES if n in figures] + sorted(n for n in figures if n not in known)
    if not order:
        return "<p>No figures were drawn.</p>"
    parts = []
    for name in order:
        uri = data_uri(Path(figures[name]).read_bytes(), "image/png")
        caption = known.get(name, name.replace("_", " "))
        parts.append(f'<figure class="fig" id="fig-{esc(name)}"><img src="{uri}" alt="{esc(caption)}">'
                     f"<figcaption>{esc(caption)} (<code>figures/{esc(name)}.png</code>)</figcaption></figure>")
    return "".join(parts)


# ---------------------------------------------------------------------------------------- playback
CHART_W, CHART_H = 360, 96
CHART_PAD = (34, 8, 8, 16)
"""Left, right, top, bottom margins of a trace chart, px."""
FORCE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c")


def trace_chart(values: np.ndarray, names: Sequence[str], unit: str, steps: int, title: str) -> str:
    """An inline SVG of ``values`` (T+1, C) against step, with a cursor line the script moves.
    ``data-x0`` / ``data-sx`` map a step to x."""
    left, right, top, bottom = CHART_PAD
    values = np.asarray(values, dtype=float).reshape(len(values), -1)
    lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    sx = (CHART_W - left - right) / max(1, steps)
    sy = (CHART_H - top - bottom) / (hi - lo)

    def y(v: float) -> float:
        return round(top + (hi - v) * sy, 1)

    lines = []
    for c, name in enumerate(names):
        pts = " ".join(f"{round(left + t * sx, 1)},{y(v)}" for t, v in enumerate(values[:, c]) if math.isfinite(v))
        lines.append(f'<polyline points="{pts}" fill="none" stroke="{FORCE_COLOURS[c % 3]}" stroke-width="1.3">'
                     f"<title>{esc(name)}</title></polyline>")
    legend = "".join(f'<text x="{CHART_W - right - 4 - 30 * (len(names) - 1 - c)}" y="{top + 9}" '
                     f'fill="{FORCE_COLOURS[c % 3]}" text-anchor="end">{esc(n)}</text>' for c, n in enumerate(names))
    zero = (f'<line x1="{left}" x2="{CHART_W - right}" y1="{y(0.0)}" y2="{y(0.0)}" class="zero"/>'
            if lo < 0 < hi else "")
    return (f'<svg class="chart" width="{CHART_W}" height="{CHART_H}" viewBox="0 0 {CHART_W} {CHART_H}" '
            f'data-x0="{left}" data-sx="{sx:.5f}" role="img" aria-label="{esc(title)}">'
            f'<rect x="{left}" y="{top}" width="{CHART_W - left - right}" height="{CHART_H - top - bottom}" '
            'class="frame"/>'
            f"{zero}{''.join(lines)}"
            f'<text x="{left - 3}" y="{top + 8}" text-anchor="end">{hi:.3g}</text>'
            f'<text x="{left - 3}" y="{CHART_H - bottom}" text-anchor="end">{lo:.3g}</text>'
            f'<text x="{left + 2}" y="{CHART_H - 3}">{esc(title)} ({esc(unit)}) · step 0 – {steps}</text>'
            f'{legend}<line class="cursor" x1="{left}" x2="{left}" y1="{top}" y2="{CHART_H - bottom}"/></svg>')


def _frame_labels(clip: Clip) -> list[str]:
    depth = clip.trace.get("depth")
    lateral = clip.trace.get("lateral_error")
    force = clip.trace.get("contact_force")
    labels = []
    for r in clip.rows:
        parts = [f"step {r} / {clip.steps}"]
        if depth is not None:
            parts.append(f"depth {float(depth[r]):.1f} mm")
        if lateral is not None:
            parts.append(f"off axis {float(lateral[r]):.2f} mm")
        if force is not None:
            parts.append(f"contact {float(force[r]):.1f} N")
        labels.append(" · ".join(parts))
    return labels


def _view(jpeg: bytes, frames: int, width: int, height: int, scale: float, cls: str, label: str) -> str:
    w, h = round(width * scale), round(height * scale)
    return (f'<div class="view {cls}" role="img" aria-label="{esc(label)}" data-w="{w}" '
            f'style="width:{w}px;height:{h}px;background-image:url({data_uri(jpeg, "image/jpeg")});'
            f'background-size:{w * frames}px {h}px"></div>')


def _describe(clip: Clip) -> str:
    what = ("full insertion" if clip.kind == "success"
            else f"failure: {clip.mode.replace('_', ' ')} ({clip.outcome.replace('_', ' ')})")
    return f"{what}; training seed {clip.seed}, episode {clip.episode}, {clip.steps} steps"


def player(clip: Clip) -> str:
    """A playable episode: the two views (JPEG strips), play/pause, a scrubber, the F/T charts."""
    n = len(clip.rows)
    stride = (clip.rows[-1] - clip.rows[0]) / max(1, n - 1)
    dt = max(MIN_FRAME_MS, round(1000 * clip.step_seconds * stride))
    width, height = clip.outside_size
    ft = np.asarray(clip.trace.get("ft", np.zeros((clip.steps + 1, 6))), dtype=float)
    charts = (trace_chart(ft[:, :3], ("fx", "fy", "fz"), "N", clip.steps, "force")
              + trace_chart(ft[:, 3:6], ("tx", "ty", "tz"), "N·m", clip.steps, "torque"))
    labels = "|".join(_frame_labels(clip))
    return (
        f'<figure class="player {esc(clip.kind)}" data-n="{n}" data-dt="{dt}" '
        f'data-steps="{" ".join(str(r) for r in clip.rows)}" data-labels="{esc(labels)}">'
        f'<figcaption><span class="tag {esc(clip.kind)}">{esc(clip.kind)}</span> {esc(_describe(clip))}</figcaption>'
        f'<div class="views">'
        f"{_view(clip.wrist_jpeg, n, clip.wrist_size, clip.wrist_size, WRIST_SCALE, 'wrist', 'wrist camera')}"
        f"{_view(clip.outside_jpeg, n, width, height, OUTSIDE_SCALE, 'outside', 'outside view')}</div>"
        f'<div class="controls"><button type="button" class="play" aria-label="play">▶ play</button>'
        f'<input type="range" min="0" max="{n - 1}" value="0" step="1" aria-label="frame">'
        f'<output></output></div>{charts}'
        f'<p class="hint">wrist camera (what the policy saw, {clip.wrist_size} px) · outside view · '
        f"{n} of {clip.steps + 1} steps shown, {1000 * clip.step_seconds * stride / dt:.2g}x real time</p></figure>"
    )


def playback_section(rows: Sequence[Row], clips: Mapping[str, RowClips], note: str) -> str:
    """The played-back episodes per row (or ``note`` when there are none)."""
    if note:
        return f'<p class="note">No playback: {esc(note)}.</p>'
    parts = []
    for row in rows:
        rc = clips.get(row.network_id)
        if rc is None:
            continue
        inner = []
        for clip, missing, kind in ((rc.success, rc.success_note, "success"), (rc.failure, rc.failure_note, "failure")):
            inner.append(player(clip) if clip is not None else
                         f'<div class="missing {kind}"><span class="tag {kind}">{kind}</span> none to play back: '
                         f"{esc(missing)}</div>")
        parts.append(f'<section class="episodes" id="play-{esc(_anchor(row.network_id))}">'
                     f"<h3>{esc(row.network_id)} · {esc(row.description)} <small>(hole {esc(row.protocol)})</small></h3>"
                     f'<div class="pair">{"".join(inner)}</div></section>')
    return "".join(parts) or "<p>No rows to play back.</p>"


# ---------------------------------------------------------------------------------------- page
CSS = """
:root{--fg:#1b1f24;--muted:#5b6570;--line:#d5dae0;--head:#eef1f4;--ok:#1a7f37;--bad:#c4321b;--und:#6e7781}
*{box-sizing:border-box}
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;color:var(--fg);
margin:0;padding:16px 24px;background:#fff}
h1{font-size:19px;margin:0 0 4px}
h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid var(--line);padding-bottom:4px}
h3{font-size:15px;margin:18px 0 6px}small,.meta,.hint{color:var(--muted)}.scroll{overflow:auto;max-width:100%;max-height:85vh}
table{border-collapse:collapse;font-size:12.5px}
th,td{border:1px solid var(--line);padding:3px 6px;text-align:left;vertical-align:top}
th{background:var(--head);cursor:pointer;user-select:none;position:sticky;top:0}
th[data-dir=asc]::after{content:" ▲"}th[data-dir=desc]::after{content:" ▼"}
tbody tr:nth-child(even){background:#f8f9fb}td.num{font-variant-numeric:tabular-nums;white-space:nowrap}
th{font-size:11.5px;font-weight:600}#table2 td:nth-child(2){min-width:13em}
#answers td:nth-child(3),#answers td:nth-child(4){min-width:12em}#answers tr.pooled td{font-weight:600}
.verdict{font-weight:600}.verdict.supported{color:var(--ok)}.verdict.contradicted{color:var(--bad)}
.verdict.undecided{color:var(--und)}svg.ci .zero{stroke:#999;stroke-dasharray:2 2}
svg.ci .bar{stroke:#333;stroke-width:2}svg.ci .dot{fill:#333}.fig{margin:12px 0}
.fig img{max-width:100%;height:auto;border:1px solid var(--line)}.pair{display:flex;flex-wrap:wrap;gap:16px}
.player,.missing{margin:0;border:1px solid var(--line);border-radius:6px;padding:8px;width:392px;max-width:100%}
.missing{color:var(--muted)}.views{display:flex;gap:8px;align-items:flex-end;overflow-x:auto}
.view{background-repeat:no-repeat;background-position:0 0;border:1px solid var(--line)}
.view.wrist{image-rendering:pixelated}.controls{display:flex;gap:8px;align-items:center;margin:6px 0}
.controls input{flex:1}.controls output{font-size:12px;min-width:0;color:var(--muted)}
svg.chart{display:block;font-size:9px;fill:var(--muted);max-width:100%;height:auto}svg.chart .frame{fill:none;stroke:var(--line)}
svg.chart .zero{stroke:#bbb;stroke-dasharray:2 2}svg.chart .cursor{stroke:#c4321b;stroke-width:1.2}
.tag{display:inline-block;border-radius:3px;padding:0 5px;color:#fff;font-size:12px}
.tag.success{background:var(--ok)}.tag.failure{background:var(--bad)}.hint{font-size:11.5px;margin:4px 0 0}
.note{color:var(--bad)}ul.notes li{margin:3px 0}
@media (max-width:600px){body{padding:12px 8px}}
"""

SCRIPT = """
(function(){
'use strict';
function key(td){
  var v = td ? td.getAttribute('data-v') : null;
  return v === null || v === '' ? null : v;
}
function sortTable(table, col, th){
  var dir = th.getAttribute('data-dir') === 'asc' ? 'desc' : 'asc';
  table.querySelectorAll('th').forEach(function(h){ h.removeAttribute('data-dir'); h.removeAttribute('aria-sort'); });
  th.setAttribute('data-dir', dir); th.setAttribute('aria-sort', dir === 'asc' ? 'ascending' : 'descending');
  var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
  var keys = rows.map(function(r){ return key(r.cells[col]); });
  // numbers when every filled cell of the column is one, else text: a text column may hold a "1.3"
  var numeric = keys.every(function(k){ return k === null || !isNaN(Number(k)); });
  rows.forEach(function(r, i){
    r._i = i; r._k = keys[i] === null ? null : numeric ? Number(keys[i]) : keys[i].toLowerCase();
  });
  rows.sort(function(a, b){
    var ka = a._k, kb = b._k;
    if (ka === null || kb === null) return (ka === null) - (kb === null) || a._i - b._i;
    var c = ka < kb ? -1 : ka > kb ? 1 : 0;
    return (dir === 'asc' ? c : -c) || a._i - b._i;
  });
  rows.forEach(function(r){ body.appendChild(r); });
}
document.querySelectorAll('table.sortable').forEach(function(table){
  table.querySelectorAll('thead th').forEach(function(th, col){
    th.tabIndex = 0;  // sortable from the keyboard too: Tab to a header, Enter or Space
    th.addEventListener('click', function(){ sortTable(table, col, th); });
    th.addEventListener('keydown', function(e){
      if (e.key === 'Enter' || e.key === ' ') { e.preventDefault(); sortTable(table, col, th); }
    });
  });
});
function Player(el){
  var n = Number(el.getAttribute('data-n')), dt = Number(el.getAttribute('data-dt'));
  var steps = el.getAttribute('data-steps').split(' ').map(Number);
  var labels = el.getAttribute('data-labels').split('|');
  var views = el.querySelectorAll('.view'), range = el.querySelector('input[type=range]');
  var out = el.querySelector('output'), button = el.querySelector('button.play');
  var charts = el.querySelectorAll('svg.chart'), timer = null, i = 0;
  function show(k){
    i = ((k % n) + n) % n;
    views.forEach(function(v){ v.style.backgroundPosition = (-i * Number(v.getAttribute('data-w'))) + 'px 0px'; });
    charts.forEach(function(s){
      var x = Number(s.getAttribute('data-x0')) + steps[i] * Number(s.getAttribute('data-sx'));
      var c = s.querySelector('.cursor'); c.setAttribute('x1', x); c.setAttribute('x2', x);
    });
    range.value = i; out.textContent = labels[i]; el.setAttribute('data-frame', i);
  }
  function label(what){
    button.textContent = (what === 'play' ? '\\u25B6 ' : '\\u23F8 ') + what; button.setAttribute('aria-label', what);
  }
  function stop(){ if (timer !== null) { clearInterval(timer); timer = null; } label('play'); }
  function play(){
    if (i >= n - 1) show(0);
    timer = setInterval(function(){ if (i >= n - 1) { stop(); return; } show(i + 1); }, dt);
    label('pause');
  }
  button.addEventListener('click', function(){ if (timer === null) play(); else stop(); });
  range.addEventListener('input', function(){ stop(); show(Number(range.value)); });
  show(0);
}
document.querySelectorAll('figure.player').forEach(Player);
})();
"""


SUMMARY_FIELDS: tuple[tuple[str, str], ...] = (
    ("preset", "preset {}"), ("demos", "{} demonstrations"), ("episodes", "{} insertions per network and protocol"),
    ("seeds", "{} training seed(s)"), ("encoder_weights", "encoder {}"), ("eval_seed", "evaluation seed {}"),
)


def _summary(settings: Mapping[str, Any], provenance: Mapping[str, Any]) -> str:
    bits = []
    described = [template.format(esc(settings[k])) for k, template in SUMMARY_FIELDS if settings.get(k) is not None]
    if described:
        bits.append(", ".join(described))
    versions = ", ".join(f"{name} {esc(provenance[key])}" for name, key in (
        ("pih", "pih_version"), ("mujoco", "mujoco_version"), ("torch", "torch_version"), ("python", "python"))
        if provenance.get(key))
    commit = provenance.get("git_commit")
    if versions or commit:
        bits.append(versions + (f"; commit <code>{esc(str(commit)[:12])}</code>" if commit else ""))
    return "".join(f'<p class="meta">{b}</p>' for b in bits)


def build_page(page: Page) -> str:
    """The page's HTML text."""
    notes = "".join(f"<li>{esc(n)}</li>" for n in page.notes)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        '<link rel="icon" href="data:,">'
        f"<title>{esc(page.title)}</title><style>{CSS}</style></head><body>"
        f"<h1>{esc(page.title)}</h1>{_summary(page.settings, page.provenance)}"
        '<nav class="meta"><a href="#s-table">Table 2</a> · <a href="#s-answers">the paper\'s questions</a> · '
        '<a href="#s-pooled">pooled rates</a> · <a href="#s-figures">figures</a> · '
        '<a href="#s-playback">episodes played back</a> · <a href="#s-notes">notes</a></nav>'
        '<h2 id="s-table">Table 2 of the paper beside ours</h2>'
        '<p class="hint">Click a column header to sort; click again to reverse. The paper\'s grades: partial = '
        "entered and stopped short, touch = touched without entering (no contact added).</p>"
        f"{table2(page.rows, page.clips)}"
        '<h2 id="s-answers">The paper\'s questions: paired effects, intervals, verdicts</h2>'
        '<p class="hint">a − b in full-insertion points; 95 % two-way cluster bootstrap interval (training seeds, and '
        "the initial conditions they share); verdict supported / contradicted when the interval excludes 0 on the claim's "
        "side or the other, else undecided.</p>"
        f"{answers_table(page.answers)}"
        f'<h2 id="s-pooled">Pooled rates beside the paper\'s mean of rows</h2>{comparisons_table(page.comparisons)}'
        f'<h2 id="s-figures">Figures</h2>{figures_section(page.figures)}'
        '<h2 id="s-playback">One success and one failure per row, played back</h2>'
        '<p class="hint">Frames are rendered from each episode\'s kept per-step trace (kinematic replay: the peg '
        "put at the traced tip position over the episode's hole); the failure shown is the first of the row's most "
        "frequent failure class. The cursor on the F/T charts follows the frame.</p>"
        f"{playback_section(page.rows, page.clips, page.playback_note)}"
        f'<h2 id="s-notes">Notes</h2><ul class="notes">{notes}</ul>'
        f"<script>{SCRIPT}</script></body></html>\n"
    )


def write_page(path: Path, page: Page) -> Path:
    """Write the page to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(build_page(page), encoding="utf-8")
    return path


def study_figures(root: Path) -> dict[str, Path]:
    """The study's figures: ``figures/*.png`` by stem."""
    folder = Path(root) / "figures"
    return {p.stem: p for p in sorted(folder.glob("*.png"))} if folder.is_dir() else {}


def collect_clips(rows: Sequence[Row], evals: Any) -> tuple[dict[str, RowClips], str]:
    """Each row's played-back episodes, or none and why (no OpenGL backend)."""
    from pih.errors import RenderingUnavailable
    from pih.study.playback import row_clips

    try:
        return dict(row_clips(rows, evals)), ""
    except RenderingUnavailable as exc:
        return {}, str(exc)


def write_study_page(root: Path, title: str, rows: Sequence[Row], comps: Sequence[Comparison], answers: Sequence[Any],
                     evals: Any, notes: Sequence[str] = (), settings: Mapping[str, Any] | None = None,
                     provenance: Mapping[str, Any] | None = None) -> dict[str, float]:
    """``root/report.html`` from the study's rows, answers, figures and evaluation records;
    returns where its time went (s): ``playback`` (replay and JPEG) and ``total``."""
    start = time.perf_counter()
    clips, note = collect_clips(rows, evals)
    replayed = time.perf_counter()
    write_page(Path(root) / "report.html", Page(title, rows, comps, answers, study_figures(root), clips, note, notes,
                                                settings or {}, provenance or {}))
    end = time.perf_counter()
    return {"playback_s": round(replayed - start, 3), "total_s": round(end - start, 3)}
