"""The report: Wilson intervals against published values, the transcribed Table 2, tables, figures."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from figure_check import assert_figure
from pih.envs.outcomes import OUTCOMES, PAPER_GRADES
from pih.study import report
from pih.study.paper_table import CONTROLLER_ORDER, TABLE2, network_id, paper_row


# ------------------------------------------------------------------ Wilson
@pytest.mark.parametrize("k, n, low, high", [
    # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score, no continuity correction)
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0000, 0.1611),
    (1, 29, 0.0061, 0.1718),
    (29, 29, 0.8830, 1.0000),
    (0, 10, 0.0000, 0.2775),
    (5, 10, 0.2366, 0.7634),
])
def test_wilson_interval_matches_published_values(k: int, n: int, low: float, high: float) -> None:
    lo, hi = report.wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=5e-5)
    assert hi == pytest.approx(high, abs=5e-5)


def test_wilson_interval_is_symmetric_and_bounded() -> None:
    lo, hi = report.wilson_interval(3, 20)
    lo2, hi2 = report.wilson_interval(17, 20)
    assert lo == pytest.approx(1 - hi2) and hi == pytest.approx(1 - lo2)
    assert report.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match=r"successes must be in \[0, n\], got 5 of 4"):
        report.wilson_interval(5, 4)


# ------------------------------------------------------------------ the paper's table
def test_table2_is_transcribed_completely() -> None:
    assert [r.network_id for r in TABLE2] == [f"{k}.{i}" for k in (1, 2, 3) for i in range(1, 8)]
    for row in TABLE2:
        assert row.full + row.partial + row.touch == 100, row.network_id
        assert all(v % 5 == 0 for v in (row.full, row.partial, row.touch))  # 20 insertions: steps of 5 %
        assert row.description.startswith(f"{row.horizon}-step-ahead ResNet")


def test_table2_spot_values_and_controller_map() -> None:
    assert (paper_row("1.1").full, paper_row("1.1").touch) == (30, 70)
    assert (paper_row("1.2").full, paper_row("1.2").partial, paper_row("1.2").touch) == (55, 15, 30)
    assert (paper_row("1.6").full, paper_row("1.6").partial) == (45, 20)
    assert paper_row("2.4").full == 100 and paper_row("3.7").full == 100 and paper_row("3.4").full == 80
    assert paper_row("2.3").partial == 5 and paper_row("3.6").full == 90
    assert CONTROLLER_ORDER == ("resnet", "resnet+ee+ft", "resnet+ee", "resnet+ft", "resnet+ee+ft-feat",
                                "resnet+ee-feat", "resnet+ft-feat")
    assert paper_row("2.4").controller == "resnet+ft" and network_id("resnet+ft-feat", 3) == "3.7"


def test_goal_independence_agrees_with_the_controller_registry() -> None:
    from pih.policies.controllers import get_controller

    for row in TABLE2:
        assert row.goal_independent == get_controller(row.controller).goal_independent, row.network_id
        desc = row.description.lower()
        assert ("ee" in desc.split()) == (not row.goal_independent)


# ------------------------------------------------------------------ rows and tables
def _record(full: int, n: int = 20, touch: int | None = None) -> dict:
    """``full`` full insertions, ``touch`` touches, the rest protective stops: the first of those
    inside the hole (the paper's partial), the others on the surface (the paper's touch)."""
    touch = n - full if touch is None else touch
    grades = ["full"] * full + ["touch"] * touch
    outcomes = list(grades) + ["force_abort"] * (n - full - touch)
    grades += ["partial"] + ["touch"] * (n - full - touch - 1) if n > full + touch else []
    episodes = [{"episode": i, "outcome": o, "paper_outcome": g, "protective_stop": o == "force_abort"}
                for i, (o, g) in enumerate(zip(outcomes, grades))]
    counts = {o: outcomes.count(o) for o in OUTCOMES}
    return {"episodes": episodes, "summary": {"n": n, "counts": counts,
                                              "percent": {o: 100.0 * c / n for o, c in counts.items()}}}


def _evals(seeds: int = 1) -> report.Evals:
    evals = report.Evals()
    for row in TABLE2:
        for s in range(seeds):
            protocol = "random" if row.goal_independent else "fixed"
            evals.add(row.network_id, protocol, _record(row.full // 5 - s))
            if not row.goal_independent:
                evals.add(row.network_id, "random", _record(1))
    evals.add("eef", "fixed", _record(0, touch=0))
    evals.add("expert", "random", _record(20))
    return evals


def test_rows_pool_seeds_and_carry_the_random_protocol() -> None:
    rows = report.build_rows(_evals(seeds=2), {"2.4": [1.5, 2.5]})
    by_id = {r.network_id: r for r in rows}
    assert by_id["2.4"].test_loss_1step == (1.5, 2.5) and by_id["1.1"].test_loss_1step == ()
    assert len(rows) == 23 and list(by_id)[:21] == [r.network_id for r in TABLE2]
    r = by_id["2.4"]  # goal independent: random hole, no extra column
    assert r.protocol == "random" and r.random is None and r.ours.n == 40
    assert r.ours.counts["full"] == 20 + 19 and r.ours.seed_std() == pytest.approx(3.5355, abs=1e-3)
    r = by_id["1.2"]  # ee-based: fixed hole, and the randomised result beside it
    assert r.protocol == "fixed" and r.random is not None and r.random.n == 40
    assert by_id["eef"].ours.percent("force_abort") == 100.0
    lo, hi = r.ours.full_ci()
    assert lo < r.ours.percent("full") < hi


def test_markdown_and_csv_tables() -> None:
    rows = report.build_rows(_evals())
    comps = report.comparisons(rows)
    md = report.table_markdown(rows, comps, "title", report.default_notes(20, 1))
    body = [line for line in md.splitlines() if line.startswith("| ")]
    ids = [line.split("|")[1].strip() for line in body]
    assert [f"{k}.{i}" for k in (1, 2, 3) for i in range(1, 8)] == ids[1:22]
    assert "| 2.4 | 2-step-ahead ResNet + FT | **yes** | random | 20 | **100** [84, 100] |" in md
    assert "30 / 0 / 70" in md  # the paper's numbers beside ours
    table = list(csv.DictReader(io.StringIO(report.table_csv(rows))))
    assert len(table) == 23 and tuple(table[0]) == report.CSV_COLUMNS
    row = next(t for t in table if t["network_id"] == "1.3")
    assert (row["paper_full_pct"], row["protocol"], row["random_hole_full_pct"]) == ("50", "fixed", "5.0")
    assert float(row["full_ci95_low"]) < float(row["full_pct"]) < float(row["full_ci95_high"])


def test_comparisons_pool_the_paper_questions() -> None:
    comps = {(c.question, c.group): c for c in report.comparisons(report.build_rows(_evals()))}
    k1 = comps[("horizon", "K = 1 (1-step loss)")]
    assert k1.ids == tuple(f"1.{i}" for i in range(1, 8)) and k1.ours.n == 140
    assert k1.paper_full == pytest.approx(sum(paper_row(f"1.{i}").full for i in range(1, 8)) / 7)
    gi = comps[("goal independence", "ee-based, hole random")]
    assert gi.ours.counts["full"] == 12 and gi.paper_full is None


def test_figures_are_drawn(tmp_path) -> None:
    rows = report.build_rows(_evals())
    path = report.figure_success(rows, tmp_path / "f" / "success.png")
    episode = {"ee": [[0.415, 0.015, 0.05], [0.41, 0.01, 0.04], [0.4, 0.0, 0.02]], "hole_position": [0.4, 0.0, 0.03],
               "outcome": "full", "steps": 2}
    traj = report.figure_trajectories({k: {"episodes": [episode]} for k in (1, 2, 3)}, tmp_path / "t.png")
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.csv").write_text("epoch,train_loss,valid_loss,seconds\n1,2.0,3.0,0.1\n2,1.0,1.5,0.1\n")
    loss = report.figure_loss_curves({"1.1": ("resnet", 1, run), "eef": ("eef", 1, run)}, tmp_path / "l.png")
    # sizes: inches x 110 dpi; coloured pixels: about half of what these rows draw (bars fill 20 % of
    # the success figure, its legend alone 0.2 %; the trajectories 3300 px, without the top view 2100)
    for p, size, data in ((path, (1320, 462), 60_000), (traj, (1100, 462), 2_500), (loss, (1430, 440), 200)):
        assert_figure(p, size, min_data_pixels=data)
    assert report.read_metrics(run)[1] == {"epoch": 2.0, "train_loss": 1.0, "valid_loss": 1.5, "seconds": 0.1}


def test_rows_count_the_episodes_of_their_records_and_grade_stops_as_the_paper() -> None:
    """A row's percentages are its records' episodes counted, whatever the summaries say; a stop
    inside the hole is the paper's partial, one on the surface its touch, both in the stop column."""
    record = _record(12, touch=3)  # 12 full, 3 touch, 5 stops (1 inside the hole)
    record["summary"]["counts"]["full"] = 20  # a stale summary must not be believed
    evals = report.Evals()
    evals.add("1.1", "random", record, seed=0)
    (row,) = report.build_rows(evals)
    assert (row.ours.n, row.ours.counts["full"], row.ours.counts["force_abort"]) == (20, 12, 5)
    assert row.ours.paper_counts == {"full": 12, "partial": 1, "touch": 7, "no_contact": 0}
    assert row.ours.stops == 5 and row.ours.stop_percent() == 25.0
    md = report.table_markdown([row], [], "t", [])
    line = next(x for x in md.splitlines() if x.startswith("| 1.1 "))
    cells = [c.strip() for c in line.split("|")[1:-1]]
    assert cells[5] == "**60** [39, 78]" and cells[7] == "5 / 35" and cells[8] == "25"
    assert cells[10] == "0 / 15 / 25 / 0"
    csv_row = report.csv_row(row)
    assert (csv_row["paper_grade_partial_pct"], csv_row["protective_stop_pct"], csv_row["force_abort_pct"]) == \
        ("5.0", "25.0", "25.0")


def test_evals_give_paired_outcomes_by_training_seed_in_episode_order() -> None:
    evals = report.Evals()
    a, b = _record(1, n=3, touch=2), _record(2, n=3, touch=1)
    a["episodes"].reverse()  # stored in any order: paired by the episode index
    evals.add("1.4", "random", a, seed=2)
    evals.add("1.4", "random", b, seed=0)
    out = evals.outcomes("1.4", "random")
    assert sorted(out) == [0, 2]
    assert out[2].tolist() == [1.0, 0.0, 0.0] and out[0].tolist() == [1.0, 1.0, 0.0]
    assert evals.outcomes("1.4", "fixed") == {}


def _traced_record(outcome: str, steps: int, force_peak: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    t = steps + 1
    trace = {"contact_force": np.linspace(0, force_peak, t).tolist(), "lateral_error": np.linspace(5, 0.3, t).tolist(),
             "ft": rng.normal(0, [0.4, 0.4, 1.4, 0.02, 0.02, 0.001], (t, 6)).tolist(), "contact": [1] * t,
             "depth": [0.0] * t, "tip": np.zeros((t, 3)).tolist(), "setpoint": np.zeros((t, 3)).tolist()}
    episode = {"episode": 0, "outcome": outcome, "paper_outcome": "touch", "protective_stop": outcome == "force_abort",
               "trace": trace}
    return {"episodes": [episode], "summary": {}}


def test_failure_figures_draw_the_traces_and_the_training_range(tmp_path) -> None:
    import matplotlib.image as mpimg

    evals = report.Evals()
    for nid in ("1.4", "2.4", "3.7"):
        evals.add(nid, "random", _traced_record("force_abort", 30, 55.0, 1), seed=0)
    evals.add("1.2", "fixed", _traced_record("touch", 150, 8.0, 2), seed=0)
    evals.add("expert", "random", _traced_record("full", 28, 3.0, 3), seed=0)
    assert report.has_traces(evals) and not report.has_traces(report.Evals())
    traces = report.figure_failure_traces(evals, tmp_path / "traces.png")
    ft = report.figure_ft_range(evals, None, tmp_path / "ft.png")
    for path, min_width in ((traces, 1500), (ft, 1200)):
        image = mpimg.imread(path)
        assert image.shape[1] >= min_width and image.shape[2] in (3, 4)
        colours = np.unique((image[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
        assert len(colours) > 50  # drawn, not blank
    seen = report._closed_loop_ft(evals)
    assert seen.shape == (3 * 31 + 151, 6)  # every reading of the F/T-fed rows' traces (1.2, 1.4, 2.4, 3.7)


def test_success_figure_draws_rows_at_100_and_0_percent(tmp_path) -> None:
    """A Wilson bound equal to the rate up to rounding (150 of 150) must not make a negative whisker."""
    evals = report.Evals()
    evals.add("1.1", "random", _record(150, n=150), seed=0)
    evals.add("1.2", "fixed", _record(0, n=150), seed=0)
    path = report.figure_success(report.build_rows(evals), tmp_path / "s.png")
    assert path.is_file() and path.stat().st_size > 10_000


# ------------------------------------------------------------------ the paper's numbers, value for value
PAPER_TABLE2 = """
1.1 & 1-step-ahead ResNet & 30 & 0 & 70 & yes
1.2 & 1-step-ahead ResNet + ee + FT & 55 & 15 & 30 & no
1.3 & 1-step-ahead ResNet + ee & 50 & 0 & 50 & no
1.4 & 1-step-ahead ResNet + FT & 75 & 0 & 25 & yes
1.5 & 1-step-ahead ResNet + ee + FT features & 55 & 10 & 35 & no
1.6 & 1-step-ahead ResNet + ee features & 45 & 20 & 35 & no
1.7 & 1-step-ahead ResNet +  FT features & 70 & 0 & 30 & yes
2.1 & 2-step-ahead ResNet& 95 & 0 & 5 & yes
2.2 & 2-step-ahead ResNet + ee + FT & 100 & 0 & 0 & no
2.3 & 2-step-ahead ResNet + ee & 75 & 5 & 20 & no
2.4 & 2-step-ahead ResNet + FT & 100 & 0 & 0 & yes
2.5 & 2-step-ahead ResNet + ee + FT features & 85 & 5 & 10 & no
2.6 & 2-step-ahead ResNet + ee features & 80 & 0 & 20 & no
2.7 & 2-step-ahead ResNet + FT features & 95 & 0 & 5 & yes
3.1 & 3-step-ahead ResNet & 85 & 0 & 15 & yes
3.2 & 3-step-ahead ResNet + ee + FT & 100 & 0 & 0 & no
3.3 & 3-step-ahead ResNet + ee & 100 & 0 & 0 & no
3.4 & 3-step-ahead ResNet + FT & 80 & 0 & 20 & yes
3.5 & 3-step-ahead ResNet + ee + FT features & 85 & 5 & 10 & no
3.6 & 3-step-ahead ResNet + ee features & 90 & 0 & 10 & no
3.7 & 3-step-ahead ResNet + FT features & 100 & 0 & 0 & yes
"""
"""Table 2 of the paper (``shared/seed/000_5d044796c0c4655e.txt``, its LaTeX rows with the bold
markup dropped, the paper's spacing kept), transcribed a second time, independently of TABLE2."""


def test_table2_is_the_papers_table_value_for_value() -> None:
    """Every row's ID, description, full / partial / touch % and goal independence is the paper's:
    a changed number in any row (one the spot checks above do not read) fails here."""
    paper = []
    for line in PAPER_TABLE2.strip().splitlines():
        nid, desc, full, partial, touch, gi = (c.strip() for c in line.split("&"))
        paper.append((nid, " ".join(desc.replace("ResNet", "ResNet ").split()), int(full), int(partial),
                      int(touch), gi == "yes"))
    ours = [(r.network_id, r.description, r.full, r.partial, r.touch, r.goal_independent) for r in TABLE2]
    assert ours == paper


def test_pooled_groups_hold_the_papers_rows_and_the_papers_mean_of_them() -> None:
    """Each pooled group of the paper's questions holds the rows the README's pooled table names,
    pools their episodes, grades and stops, and sets the paper's mean of those rows beside ours;
    the means are the README's (54 / 90 / 91, 70 / 87 / 73 / 80, 82 / 78, 77), worked out by hand
    from the paper's table. A changed group, a wrong divisor or a lost pooled count fails here."""
    evals = report.Evals()
    for row in TABLE2:  # the paper's full insertions, two protective stops (one inside the hole), touches
        evals.add(row.network_id, "random" if row.goal_independent else "fixed",
                  _record(row.full // 5, touch=max(0, 18 - row.full // 5)))
        if not row.goal_independent:
            evals.add(row.network_id, "random", _record(1, touch=17))
    rows = report.build_rows(evals)
    by_id = {r.network_id: r for r in rows}
    comps = {(c.question, c.group): c for c in report.comparisons(rows)}
    subs = lambda *s: tuple(f"{k}.{i}" for k in (1, 2, 3) for i in s)  # noqa: E731
    want = {
        ("horizon", "K = 1 (1-step loss)"): (tuple(f"1.{i}" for i in range(1, 8)), 54),
        ("horizon", "K = 2"): (tuple(f"2.{i}" for i in range(1, 8)), 90),
        ("horizon", "K = 3"): (tuple(f"3.{i}" for i in range(1, 8)), 91),
        ("modality", "vision only (x.1)"): (subs(1), 70),
        ("modality", "vision + FT (x.4, x.7)"): (subs(4, 7), 87),
        ("modality", "vision + ee (x.3, x.6)"): (subs(3, 6), 73),
        ("modality", "vision + ee + FT (x.2, x.5)"): (subs(2, 5), 80),
        ("raw vs features", "raw (x.2, x.3, x.4)"): (subs(2, 3, 4), 82),
        ("raw vs features", "features (x.5, x.6, x.7)"): (subs(5, 6, 7), 78),
        ("goal independence", "ee-based, hole fixed"): (subs(2, 3, 5, 6), 77),
        ("goal independence", "ee-based, hole random"): (subs(2, 3, 5, 6), None),
    }
    assert set(comps) == set(want)
    for key, (ids, paper_mean) in want.items():
        c = comps[key]
        assert sorted(c.ids) == sorted(ids), key
        assert (None if c.paper_full is None else round(c.paper_full)) == paper_mean, key
        parts = [by_id[i].random if key[1].endswith("hole random") else by_id[i].ours for i in ids]
        assert c.ours.n == 20 * len(ids), key
        assert dict(c.ours.counts) == {o: sum(p.counts[o] for p in parts) for o in OUTCOMES}, key
        assert c.ours.stops == sum(p.stops for p in parts) > 0, key
        assert dict(c.ours.paper_counts) == {g: sum(p.paper_counts[g] for p in parts) for g in PAPER_GRADES}, key


def _episode(i: int, outcome: str, grade: str, steps: int, force: float) -> dict:
    return {"episode": i, "outcome": outcome, "paper_outcome": grade, "protective_stop": outcome == "force_abort",
            "steps": steps, "peak_force": force}


def _graded_record(full: int, full_steps: int, stops_inside: int, stops_surface: int, touch: int,
                   no_contact: int) -> dict:
    """Full insertions of ``full_steps`` steps at 5 N, protective stops at 51 N (inside the hole:
    the paper's partial; on the surface: its touch), touches and no contacts of 150 steps at 10 N."""
    spec = ([("full", "full", full_steps, 5.0)] * full + [("force_abort", "partial", 60, 51.0)] * stops_inside
            + [("force_abort", "touch", 60, 51.0)] * stops_surface + [("touch", "touch", 150, 10.0)] * touch
            + [("no_contact", "no_contact", 150, 10.0)] * no_contact)
    return {"episodes": [_episode(i, *s) for i, s in enumerate(spec)], "summary": {}}


def test_a_rows_cells_are_its_episodes_under_the_papers_grades() -> None:
    """An ee-based row (1.2) of two seeds, constructed: 14 and 12 of 20 full; seed 0 with 2 stops
    inside the hole, 2 on the surface, 1 touch, 1 no contact; seed 1 with 7 touches and 1 no
    contact; its randomised-hole result 1 of 20 per seed; 1-step test losses 0.01 and 0.03.
    Every markdown cell, CSV field and results.json value is worked out by hand: the paper's touch
    counts a no contact, the per-seed rates keep seed order, the loss is the seeds' mean, the
    paper's columns are its 55 / 15 / 30, and the force and step figures read the right episodes."""
    evals = report.Evals()
    evals.add("1.2", "fixed", _graded_record(14, 30, 2, 2, 1, 1), seed=0)
    evals.add("1.2", "fixed", _graded_record(12, 40, 0, 0, 7, 1), seed=1)
    for seed in (0, 1):
        evals.add("1.2", "random", _graded_record(1, 50, 0, 0, 19, 0), seed=seed)
    evals.add("1.4", "random", _graded_record(9, 30, 0, 0, 11, 0), seed=0)
    rows = report.build_rows(evals, {"1.2": [0.01, 0.03]})
    md = report.table_markdown(rows, [], "t", [])
    cells = {c[0]: c for c in ([x.strip() for x in line.split("|")[1:-1]] for line in md.splitlines()
                               if line.startswith("| 1."))}
    header = [c.strip() for c in md.splitlines()[2].split("|")[1:-1]]
    assert header == ["ID", "Model", "Goal indep.", "Hole", "n", "Full % [95% CI]", "Full % per seed (mean ± sd)",
                      "Partial / touch % (paper's grades)", "Stop %", "Paper full / partial / touch %",
                      "Ours: partial / touch / force abort / no contact %", "Failure modes (from traces)",
                      "Full %, hole random", "Test 1-step loss (mm²)"]  # the README's table, column for column
    lo, hi = (100 * x for x in report.wilson_interval(26, 40))
    rlo, rhi = (100 * x for x in report.wilson_interval(2, 40))
    assert cells["1.2"][2:] == ["no", "fixed", "40", f"**65** [{lo:.0f}, {hi:.0f}]", "70 / 60 (65 ± 7)",
                                "5 / 30", "10", "55 / 15 / 30", "0 / 20 / 10 / 5", "", f"**5** [{rlo:.0f}, {rhi:.0f}]",
                                "0.02"]
    glo, ghi = (100 * x for x in report.wilson_interval(9, 20))
    assert cells["1.4"][2:7] == ["**yes**", "random", "20", f"**45** [{glo:.0f}, {ghi:.0f}]", ""]  # one seed: no spread
    assert cells["1.4"][12:] == ["= protocol", ""]
    csv_row = report.csv_row(rows[0])
    assert {k: csv_row[k] for k in ("seeds", "full_pct", "full_per_seed", "full_seed_mean", "full_seed_std",
                                    "paper_grade_partial_pct", "paper_grade_touch_pct", "paper_grade_no_contact_pct",
                                    "protective_stop_pct", "paper_full_pct", "paper_partial_pct", "paper_touch_pct",
                                    "random_hole_full_pct", "random_hole_full_ci95_low", "random_hole_full_ci95_high",
                                    "random_hole_episodes", "test_loss_1step_mean")} == {
        "seeds": "2", "full_pct": "65.0", "full_per_seed": "70.0 60.0", "full_seed_mean": "65.0",
        "full_seed_std": "7.1", "paper_grade_partial_pct": "5.0", "paper_grade_touch_pct": "25.0",
        "paper_grade_no_contact_pct": "5.0", "protective_stop_pct": "10.0", "paper_full_pct": "55",
        "paper_partial_pct": "15", "paper_touch_pct": "30", "random_hole_full_pct": "5.0",
        "random_hole_full_ci95_low": f"{rlo:.1f}", "random_hole_full_ci95_high": f"{rhi:.1f}",
        "random_hole_episodes": "40", "test_loss_1step_mean": "0.0200"}
    d = rows[0].to_dict()
    assert d["paper"] == {"full": 55, "partial": 15, "touch": 30} and d["ours"]["seeds"] == 2
    assert d["ours"]["steps_to_insert_mean"] == pytest.approx((14 * 30 + 12 * 40) / 26)  # the full insertions'
    assert d["ours"]["peak_force_mean_n"] == pytest.approx((26 * 5.0 + 4 * 51.0 + 10 * 10.0) / 40)
    assert d["ours"]["peak_force_max_n"] == 51.0


def test_the_paired_table_puts_each_answers_numbers_in_its_column() -> None:
    """A constructed paired answer (a inserts 10 of 10 in both seeds, b 6 of 10): n 20 pairs,
    a 100 %, b 60 %, +40.0 points, 8 / 0 discordant, McNemar p = 2 / 2^8, supported; each in the
    column the README's header names. A remedy's answer stays out of the paper's paired section."""
    from pih.study.questions import Question, Side, answer

    a, b = np.ones(10), np.array([1.0] * 6 + [0.0] * 4)
    outcomes = lambda nid, protocol: {0: a, 1: a} if nid == "2.4" else {0: b, 1: b}  # noqa: E731
    ans = answer(Question("horizon", "2.4 vs 1.4", "K = 2 beats K = 1", ((Side("2.4"), Side("1.4")),)), outcomes, 500)
    remedy = answer(Question("remedy dart", "dart on 1.4", "dart helps", ((Side("2.4"), Side("1.4")),),
                             scope="remedy"), outcomes, 500)
    header, rule, line = report.answers_table([ans])
    assert [c.strip() for c in header.split("|")[1:-1]][4:10] == ["n pairs", "a %", "b %", "Effect [95% CI]",
                                                                  "a only / b only", "McNemar p"]
    cells = [c.strip() for c in line.split("|")[1:-1]]
    e = ans.effect
    assert cells == ["horizon", "2.4 vs 1.4", "K = 2 beats K = 1", "pooled", "20", "100",
                     "60", f"**+40.0** [{e.low:+.1f}, {e.high:+.1f}]", "8 / 0", "0.0078", "**supported**"]
    md = report.table_markdown([], [], "t", [], [ans, remedy])
    assert "| horizon | 2.4 vs 1.4 |" in md and "dart on 1.4" not in md
