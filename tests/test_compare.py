"""``pih compare``: two studies paired cell by cell, on constructed results whose answer is known."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pih.cli import main
from pih.errors import PihError
from pih.study import stats
from pih.study.compare import compare_studies, comparison_json, load_study, protocol_of

EPISODES = 10
RESET_SEEDS = [1000 + i for i in range(EPISODES)]


def _record(full: list[int], hole: str, reset_seeds: list[int] | None = None) -> dict:
    seeds = RESET_SEEDS if reset_seeds is None else reset_seeds
    return {"hole": hole, "episodes": [{"episode": i, "seed": seeds[i], "outcome": "full" if f else "force_abort"}
                                       for i, f in enumerate(full)]}


def _study(root: Path, outcomes: dict[tuple[str, str, int], list[int]], epochs: int = 100,
           verdicts: dict[str, str] | None = None, loss: float = 0.01, reset_seeds: list[int] | None = None) -> Path:
    """A study folder whose results.json holds ``outcomes``: (row, protocol, seed) -> 0/1 by episode."""
    networks: dict[tuple[str, int], dict] = {}
    for (row, protocol, seed), full in outcomes.items():
        net = networks.setdefault((row, seed), {"row_id": row, "seed": seed, "evals": {},
                                                "train": {"test_loss_1step": loss * (1 + seed)}})
        net["evals"][protocol] = _record(full, protocol, reset_seeds)
    answers = [{"label": label, "scope": "pooled", "verdict": v} for label, v in (verdicts or {}).items()]
    root.mkdir(parents=True)
    (root / "results.json").write_text(json.dumps({
        "settings": {"preset": "paper", "epochs": epochs, "episodes": EPISODES},
        "networks": list(networks.values()),
        "reference": {"expert": _record([1] * EPISODES, "random", reset_seeds)},
        "answers": answers, "timing": {"wall_s": 600.0}}))
    return root


def _rng_outcomes(seed: int, rows=("1.1", "1.4", "2.1"), seeds=(0, 1)) -> dict[tuple[str, str, int], list[int]]:
    rng = np.random.default_rng(seed)
    return {(r, "random", s): rng.integers(0, 2, EPISODES).tolist() for r in rows for s in seeds}


def test_a_study_against_itself_changes_nothing(tmp_path: Path) -> None:
    outcomes = _rng_outcomes(0)
    a = load_study(_study(tmp_path / "a", outcomes, verdicts={"horizon": "contradicted"}))
    c = compare_studies(a, a, resamples=200)
    assert c.settings_changed == {}
    assert c.pooled is not None and (c.pooled.effect, c.pooled.low, c.pooled.high) == (0.0, 0.0, 0.0)
    assert c.pooled.n == 3 * 2 * EPISODES and c.pooled_rows == ("1.1", "1.4", "2.1")
    assert [(v.label, v.move) for v in c.verdicts] == [("horizon", "holds")]
    assert {x.cell for x in c.cells} == {("1.1", "random"), ("1.4", "random"), ("2.1", "random"),
                                         ("expert", "random")}


def test_the_change_is_b_minus_a_cell_by_cell_and_pooled(tmp_path: Path) -> None:
    a_out = _rng_outcomes(1)
    b_out = {k: list(v) for k, v in a_out.items()}
    b_out[("1.4", "random", 1)] = [1] * EPISODES  # B inserts every 1.4 seed-1 episode
    a = load_study(_study(tmp_path / "a", a_out, verdicts={"horizon": "contradicted", "modality": "undecided"}))
    b = load_study(_study(tmp_path / "b", b_out, epochs=30, loss=0.02,
                          verdicts={"horizon": "undecided", "modality": "supported"}))
    c = compare_studies(a, b, resamples=500)
    assert c.settings_changed == {"epochs": (100, 30)}
    gained = EPISODES - sum(a_out[("1.4", "random", 1)])
    cell = next(x for x in c.cells if x.cell == ("1.4", "random"))
    assert cell.effect.a_only == gained and cell.effect.b_only == 0
    assert cell.effect.effect == pytest.approx(100.0 * gained / (2 * EPISODES))
    assert cell.loss_a == pytest.approx(0.015) and cell.loss_b == pytest.approx(0.03)
    same = next(x for x in c.cells if x.cell == ("1.1", "random"))
    assert same.effect.effect == 0.0 and same.effect.a_only == same.effect.b_only == 0
    assert c.pooled.effect == pytest.approx(100.0 * gained / (3 * 2 * EPISODES))
    expected = stats.paired_effect(np.stack([np.stack([b_out[(r, "random", s)] for s in (0, 1)]) for r in c.pooled_rows]),
                                   np.stack([np.stack([a_out[(r, "random", s)] for s in (0, 1)]) for r in c.pooled_rows]),
                                   500)
    assert (c.pooled.low, c.pooled.high, c.pooled.p_exact) == (expected.low, expected.high, expected.p_exact)
    assert {v.label: v.move for v in c.verdicts} == {"horizon": "vanishes", "modality": "appears"}
    assert c.line().endswith("2 of 2 verdicts moved")
    assert comparison_json(c)["pooled"]["b_minus_a"]["a_only"] == gained


def test_questions_that_share_a_label_are_compared_each_on_its_own(tmp_path: Path) -> None:
    """The confounder rows ask the same label of several variants' networks (``horizon [enc-ssl]``,
    ``horizon [select-1step]``): each is its own verdict, so a move in one is not hidden by the other
    (keyed by the label alone, the last answer stood for all of them)."""
    from pih.study.compare import comparison_markdown

    label = "K = 2 vs K = 1, x.1, x.4, x.7"
    def answers(ssl: str, select: str) -> list[dict]:
        return [{"question": f"horizon [{tag}]", "label": label, "scope": "confounder", "verdict": v}
                for tag, v in (("enc-ssl", ssl), ("select-1step", select))]
    a_root, b_root = _study(tmp_path / "a", _rng_outcomes(5)), _study(tmp_path / "b", _rng_outcomes(5))
    for root, given in ((a_root, answers("supported", "undecided")), (b_root, answers("undecided", "undecided"))):
        doc = json.loads((root / "results.json").read_text())
        (root / "results.json").write_text(json.dumps({**doc, "answers": given}))
    c = compare_studies(load_study(a_root), load_study(b_root), resamples=100)
    assert [(v.question, v.label, v.move) for v in c.verdicts] == [
        ("horizon [enc-ssl]", label, "vanishes"), ("horizon [select-1step]", label, "undecided in both")]
    assert c.line().endswith("1 of 2 verdicts moved")
    assert f"| horizon [enc-ssl] | {label} | confounder | supported | undecided | vanishes |" in comparison_markdown(c)


def test_only_the_training_seeds_both_ran_are_paired(tmp_path: Path) -> None:
    a_out = _rng_outcomes(2, seeds=(0, 1, 2))
    b_out = {k: v for k, v in a_out.items() if k[2] == 0}
    c = compare_studies(load_study(_study(tmp_path / "a", a_out)), load_study(_study(tmp_path / "b", b_out)), 100)
    assert c.pooled.seeds == 1 and c.pooled.n == 3 * EPISODES


def test_cells_from_other_initial_conditions_are_not_paired(tmp_path: Path) -> None:
    outcomes = _rng_outcomes(3)
    a = load_study(_study(tmp_path / "a", outcomes))
    other = list(RESET_SEEDS)
    other[4] += 1
    b = load_study(_study(tmp_path / "b", outcomes, reset_seeds=other))
    with pytest.raises(PihError, match="share no paired evaluation .*episode 4 starts from another initial condition"):
        compare_studies(a, b, resamples=100)


def test_each_training_seed_of_each_cell_is_checked_and_an_unpaired_cell_is_left_out(tmp_path: Path) -> None:
    """A cell one training seed of which started from other initial conditions (or ran another
    number of episodes) is left out and named; the cells that pair are still compared."""
    outcomes = _rng_outcomes(4)
    a = load_study(_study(tmp_path / "a", outcomes))
    root = _study(tmp_path / "b", outcomes)
    results = json.loads((root / "results.json").read_text())
    for net in results["networks"]:
        episodes = net["evals"]["random"]["episodes"]
        if (net["row_id"], net["seed"]) == ("1.4", 1):  # its second seed only
            episodes[2]["seed"] += 1
        if (net["row_id"], net["seed"]) == ("2.1", 0):
            del episodes[-1]
    (root / "results.json").write_text(json.dumps(results))
    c = compare_studies(a, load_study(root), resamples=100)
    assert sorted(c.unpaired) == ["1.4 (random): seed 1: episode 2 starts from another initial condition",
                                  f"2.1 (random): seed 0: {EPISODES} against {EPISODES - 1} episodes"]
    assert {x.cell for x in c.cells} == {("1.1", "random"), ("expert", "random")}
    assert c.pooled_rows == ("1.1",) and c.pooled.n == 2 * EPISODES


def test_rows_and_verdicts_only_one_study_has_are_named_not_dropped(tmp_path: Path) -> None:
    """A study with remedy rows against one without (`pih reproduce --remedies all` against a plain
    run): the report says which rows and verdicts had no counterpart instead of leaving them out
    silently ("0 of N verdicts moved" over B's verdicts alone reads as if A's others were compared)."""
    from pih.study.compare import comparison_markdown

    outcomes = _rng_outcomes(6)
    extra = {("1.1@remedy-dart", "random", s): [1] * EPISODES for s in (0, 1)}
    a = load_study(_study(tmp_path / "a", {**outcomes, **extra},
                          verdicts={"horizon": "undecided", "dart raises full insertion": "supported"}))
    b = load_study(_study(tmp_path / "b", outcomes, verdicts={"horizon": "undecided"}))
    c = compare_studies(a, b, resamples=100)
    assert ("1.1@remedy-dart", "random") not in {x.cell for x in c.cells}
    assert c.only_in == {"a": {"cells": ["1.1@remedy-dart (random)"], "verdicts": ["dart raises full insertion"]}}
    md = comparison_markdown(c)
    assert "Only in A, not compared (1 cell): 1.1@remedy-dart (random)" in md, "a row only A has is not named"
    assert "Only in A, not compared (1 verdict): dart raises full insertion" in md, "a verdict only A has is not named"
    assert c.line().endswith("0 of 1 verdicts moved; only A has 1 cell(s) and 1 verdict(s) (not compared)")
    assert comparison_json(c)["only_in"] == c.only_in
    assert compare_studies(b, b, resamples=100).only_in == {}


def test_the_pool_holds_each_row_under_its_paper_protocol_only(tmp_path: Path) -> None:
    """A goal-independent row evaluated at the fixed hole too (a re-test) is a cell of its own,
    not a second pair in the pool."""
    outcomes = _rng_outcomes(5)
    outcomes.update({("1.1", "fixed", s): [1] * EPISODES for s in (0, 1)})
    study = load_study(_study(tmp_path / "a", outcomes))
    c = compare_studies(study, study, resamples=100)
    retest = next(x for x in c.cells if x.cell == ("1.1", "fixed"))
    assert not retest.paper_protocol
    assert c.pooled_rows == ("1.1", "1.4", "2.1") and c.pooled.n == 3 * 2 * EPISODES


def test_rows_and_the_expert_keep_the_papers_protocol() -> None:
    assert protocol_of("1.1") == "random" and protocol_of("1.2") == "fixed" and protocol_of("3.7@enc-ssl") == "random"
    assert protocol_of("expert") == "random" and protocol_of("eef") == "fixed"


def test_cli_prints_writes_and_summarises(tmp_path: Path, capsys) -> None:
    outcomes = _rng_outcomes(4)
    a, b = _study(tmp_path / "a", outcomes), _study(tmp_path / "b", outcomes, epochs=30)
    assert main(["compare", str(a), str(b), "--out", str(tmp_path / "c.md"), "--json",
                 str(tmp_path / "new" / "c.json")]) == 0
    printed = capsys.readouterr().out
    assert "Settings that differ: epochs 100 -> 30" in printed
    assert printed.strip().splitlines()[-1].startswith("compare: B - A +0.0 points [+0.0, +0.0] over 60 paired")
    assert (tmp_path / "c.md").read_text() in printed
    assert json.loads((tmp_path / "new" / "c.json").read_text())["settings_changed"] == {"epochs": [100, 30]}


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    a = _study(tmp_path / "a", _rng_outcomes(5))
    assert main(["compare", str(a), str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pih compare: error: study results {tmp_path / 'missing' / 'results.json'} does not exist"]
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text("{}")
    assert main(["compare", str(a), str(tmp_path / "bad")]) == 2
    assert "is not a pih study's results" in capsys.readouterr().err
    kept = tmp_path / "kept.md"
    kept.write_text("earlier")
    assert main(["compare", str(a), str(tmp_path / "missing"), "--out", str(kept)]) == 2
    assert kept.read_text() == "earlier"


# ------------------------------------------------------------------ evaluation records
def _eval_file(path: Path, outcomes: list[str], reset_seeds: list[int] | None = None, policy: str = "resnet+ft-feat",
               holes: list[list[float]] | None = None, training_seed: int | None = None) -> str:
    """A `pih eval --json` record at ``path`` whose episodes end in ``outcomes`` (one per episode),
    with each episode's ``hole_position`` (m) when ``holes`` is given, and the policy's
    ``training_seed`` when given."""
    seeds = RESET_SEEDS if reset_seeds is None else reset_seeds
    episodes = [{"episode": i, "seed": seeds[i], "outcome": o} for i, o in enumerate(outcomes)]
    for e, hole in zip(episodes, holes or []):
        e["hole_position"] = hole
    doc = {"format": "pih-eval", "format_version": 1, "policy": policy, "settings": {"seed": 1}, "episodes": episodes}
    if training_seed is not None:
        doc["training_seed"] = training_seed
    path.write_text(json.dumps(doc))
    return str(path)


def test_records_pair_by_training_seed_whatever_order_each_side_lists_them(tmp_path: Path, capsys) -> None:
    """Records that name their training seed pair by it: B's files given in another order than A's
    give the comparison of the files in the same order (a pairing by position fails: seed 0's B
    record would meet seed 1's A record). A seed on one side the other lacks, a seed twice on one
    side, or (records from before seeds were recorded on one side) a positional pair of two named
    seeds is one line and exit status 2."""
    from pih.study.compare_evals import compare_evaluations, load_evaluations

    rng = np.random.default_rng(11)
    a_full, b_full = rng.random((2, 3, EPISODES)) < 0.6
    a = [_eval_file(tmp_path / f"a{s}.json", ["full" if f else "touch" for f in a_full[s]], training_seed=s)
         for s in range(3)]
    b = [_eval_file(tmp_path / f"b{s}.json", ["full" if f else "touch" for f in b_full[s]], training_seed=s)
         for s in range(3)]
    shuffled = compare_evaluations(load_evaluations(",".join(a)), load_evaluations(",".join([b[2], b[0], b[1]])))
    assert shuffled.effect == stats.paired_effect(b_full.astype(float), a_full.astype(float))
    assert [r.training_seed for r in shuffled.b] == [0, 1, 2]
    other = _eval_file(tmp_path / "b7.json", ["full"] * EPISODES, training_seed=7)
    unnamed = _eval_file(tmp_path / "old.json", ["full"] * EPISODES)
    for side_a, side_b, message in (
            (",".join(a), ",".join([b[0], b[1], other]), "a2.json is of training seed 2 and side B has no record of it"),
            (",".join(a[:2]), f"{b[0]},{b[0]}", "side B has two records of training seed 0"),
            (",".join(a[:2]), f"{unnamed},{b[0]}", "a1.json is of training seed 1 and"),
    ):
        assert main(["compare", side_a, side_b]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert main(["compare", a[0], unnamed]) == 0  # a record without a seed still pairs by position


def test_two_policies_records_pair_episode_by_episode_per_training_seed(tmp_path: Path, capsys) -> None:
    from pih.study.compare_evals import compare_evaluations, load_evaluations

    rng = np.random.default_rng(5)
    a_full = rng.random((3, EPISODES)) < 0.8
    b_full = a_full & (rng.random((3, EPISODES)) < 0.85)  # B loses some of A's insertions, to force aborts
    a_files, b_files = [], []
    for s in range(3):
        a_files.append(_eval_file(tmp_path / f"fp32_{s}.json", ["full" if f else "touch" for f in a_full[s]]))
        b_files.append(_eval_file(tmp_path / f"int8_{s}.json", ["full" if f else "force_abort" for f in b_full[s]]))
    c = compare_evaluations(load_evaluations(",".join(a_files)), load_evaluations(",".join(b_files)))
    want = stats.paired_effect(b_full.astype(float), a_full.astype(float))
    assert c.effect == want and want.effect < 0 and (c.effect.seeds, c.effect.initial_conditions) == (3, EPISODES)
    assert c.outcomes_a["touch"] == pytest.approx(100 * (1 - a_full.mean()))
    assert c.outcomes_b["force_abort"] == pytest.approx(100 * (1 - b_full.mean())) and c.outcomes_a["force_abort"] == 0
    out = tmp_path / "cmp.md"
    assert main(["compare", ",".join(a_files), ",".join(b_files), "--out", str(out), "--json", str(tmp_path / "c.json")]) == 0
    printed = capsys.readouterr().out
    assert f"**B - A {want.effect:+.1f}** [{want.low:+.1f}, {want.high:+.1f}]" in printed and out.read_text() in printed
    assert json.loads((tmp_path / "c.json").read_text())["b_minus_a"]["effect"] == pytest.approx(want.effect)
    assert printed.strip().splitlines()[-1].startswith("compare: B - A")


def test_each_side_is_reported_under_its_own_label(tmp_path: Path) -> None:
    """A inserts 8 of 10 (two touches), B 6 (four force aborts), 5 of them shared: the line, the
    Markdown and the JSON give A 80 % and B 60 %, B only 1 and A only 3, and each side's own outcome
    row, whatever order a file lists its episodes in (a report that swaps A and B anywhere, or pairs
    by file order, fails); a comma list with a study folder in it is no evaluation side."""
    from pih.envs.outcomes import OUTCOMES
    from pih.study.compare_evals import (
        compare_evaluations, evaluations_json, evaluations_markdown, is_eval_side, load_evaluations,
    )

    a = _eval_file(tmp_path / "a.json", ["full"] * 8 + ["touch"] * 2)
    b = _eval_file(tmp_path / "b.json", ["full"] * 5 + ["force_abort"] * 3 + ["full", "force_abort"])
    doc = json.loads(Path(b).read_text())
    doc["episodes"].reverse()
    Path(b).write_text(json.dumps(doc))
    c = compare_evaluations(load_evaluations(a), load_evaluations(b))
    want = {"a": {**dict.fromkeys(OUTCOMES, 0.0), "full": 80.0, "touch": 20.0},
            "b": {**dict.fromkeys(OUTCOMES, 0.0), "full": 60.0, "force_abort": 40.0}}
    assert "A 80.0 %, B 60.0 %" in c.line() and c.line().startswith("B - A -20.0 points")
    md = evaluations_markdown(c)
    assert "A 80.0 %, B 60.0 %, **B - A -20.0**" in md and "(B only 1, A only 3;" in md
    for side in ("a", "b"):
        assert f"| {side.upper()} | " + " | ".join(f"{want[side][o]:.1f}" for o in OUTCOMES) + " |" in md
    assert evaluations_json(c)["outcomes_percent"] == want
    assert is_eval_side(f"{a}, {b}") and not is_eval_side(f"{a},{tmp_path / 'study'}")


@pytest.mark.parametrize("case, message", [
    ("seeds differ", "starts from another initial condition"),
    ("episodes differ", "has 10 episodes and"),
    ("sides differ", "A has 2 evaluation record(s) and B 1"),
    ("mixed", "not one of each"),
    ("not a record", "is not a `pih eval --json` record"),
    ("missing", "does not exist"),
    ("unknown outcome", "episode 0 has outcome 'success', not one of full, partial"),
])
def test_unpaired_or_foreign_evaluation_records_are_one_line_and_exit_2(tmp_path: Path, capsys, case: str,
                                                                        message: str) -> None:
    a = _eval_file(tmp_path / "a.json", ["full"] * EPISODES)
    b = {"seeds differ": lambda: _eval_file(tmp_path / "b.json", ["full"] * EPISODES, [7] * EPISODES),
         "episodes differ": lambda: _eval_file(tmp_path / "b.json", ["full"] * (EPISODES - 1)),
         "sides differ": lambda: _eval_file(tmp_path / "b.json", ["full"] * EPISODES),
         "mixed": lambda: str(_study(tmp_path / "study", {("1.1", "random", 0): [1] * EPISODES})),
         "not a record": lambda: str((tmp_path / "results.json").write_text('{"networks": []}') and tmp_path / "results.json"),
         "missing": lambda: str(tmp_path / "nowhere.json"),
         "unknown outcome": lambda: _eval_file(tmp_path / "b.json", ["success"] * EPISODES)}[case]()
    if case == "sides differ":
        a = f"{a},{a}"
    out = tmp_path / "kept.md"
    out.write_text("an earlier comparison")
    code = main(["compare", a, b, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert out.read_text() == "an earlier comparison"


def test_records_with_the_hole_elsewhere_are_not_paired(tmp_path: Path, capsys) -> None:
    """One evaluation seed under --hole fixed and --hole random gives the same reset seeds and the same
    start relative to the hole, but not the same hole: such records are refused (one line, exit 2),
    naming the episode; the same holes pair."""
    fixed = [[0.4, 0.0, 0.03]] * EPISODES
    moved = [[0.4 + 0.01 * i, -0.02 * i, 0.03] for i in range(EPISODES)]
    a = _eval_file(tmp_path / "fixed.json", ["full"] * EPISODES, holes=fixed)
    b = _eval_file(tmp_path / "random.json", ["touch"] * EPISODES, holes=moved)
    assert main(["compare", a, b]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "episode 1 has its hole elsewhere" in err[0] and "the same --hole" in err[0], err
    same = _eval_file(tmp_path / "random2.json", ["full"] * EPISODES, holes=moved)
    assert main(["compare", b, same]) == 0
    assert "B - A +100.0 points" in capsys.readouterr().out
