"""``pih sweep``: one study per condition set, the same initial conditions in every condition,
each condition's realism in its artefacts, the sweep's table, JSON and figure, and how a verdict
moves (unit-tested on every case). The end-to-end sweep is the ``smoke`` preset under ``ideal``
and ``noise`` (its numbers mean nothing; its files are complete)."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads)
import json
from pathlib import Path

import numpy as np
import pytest

from figure_check import assert_figure
from pih.cli import main
from pih.errors import PihError
from pih.study.presets import resolve
from pih.study.sweep import (SWEEP_NETWORKS, ConditionResult, SweepRun, condition_settings, movement,
                             parse_conditions, sweep_questions, write_sweep)
from pih.study.tasks import build_graph


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("sweep") / "out"
    assert main(["sweep", "--preset", "smoke", "--conditions", "ideal,noise", "--out", str(root), "--no-progress"]) == 0
    return root, json.loads((root / "sweep.json").read_text())


@pytest.mark.parametrize("base, now, move", [
    ("supported", "supported", "holds"), ("contradicted", "contradicted", "holds"),
    ("undecided", "undecided", "undecided in both"), ("undecided", "supported", "appears"),
    ("undecided", "contradicted", "appears"), ("supported", "undecided", "vanishes"),
    ("contradicted", "undecided", "vanishes"), ("supported", "contradicted", "flips"),
    ("contradicted", "supported", "flips"),
])
def test_a_verdict_moves_as_named(base: str, now: str, move: str) -> None:
    assert movement(base, now) == move


def test_the_questions_pool_only_the_goal_independent_controllers_under_their_protocol() -> None:
    qs = {q.question: q for q in sweep_questions()}
    assert set(qs) == {"horizon", "modality", "raw vs features"}
    for q in sweep_questions():
        for a, b in q.pairs:
            assert a.resolved()[0] in SWEEP_NETWORKS and b.resolved()[0] in SWEEP_NETWORKS
            assert a.resolved()[1] == b.resolved()[1] == "random"
    assert [(a.network_id, b.network_id) for a, b in qs["raw vs features"].pairs] == [("1.4", "1.7"), ("2.4", "2.7"),
                                                                                      ("3.4", "3.7")]


def test_the_ideal_condition_reuses_the_presets_own_study() -> None:
    """The sweep's ideal study is a subset of ``pih reproduce --preset thorough``'s tasks, with the
    same keys, so a finished thorough folder is reused as the baseline."""
    sweep_keys = build_graph(condition_settings("thorough", "ideal"), SWEEP_NETWORKS).keys()
    study_keys = build_graph(resolve("thorough")).keys()
    assert len(sweep_keys) == 67 and set(sweep_keys) <= set(study_keys)
    assert all(sweep_keys[n] == study_keys[n] for n in sweep_keys)
    noisy = build_graph(condition_settings("thorough", "noise"), SWEEP_NETWORKS).keys()
    assert noisy["collect"] != sweep_keys["collect"] and noisy["train/1.1_resnet"] != sweep_keys["train/1.1_resnet"]


def test_a_sweep_with_fewer_epochs_reuses_the_same_thorough_study() -> None:
    """``pih sweep --epochs 30``'s ideal study is ``pih reproduce --preset thorough --epochs 30``'s
    (reused), and differs from the 100-epoch one from the trainings on, not in the collection."""
    short = build_graph(condition_settings("thorough", "ideal", epochs=30), SWEEP_NETWORKS).keys()
    study = build_graph(resolve("thorough", epochs=30)).keys()
    assert all(short[n] == study[n] for n in short)
    full = build_graph(condition_settings("thorough", "ideal"), SWEEP_NETWORKS).keys()
    assert short["collect"] == full["collect"] and short["train/1.1_resnet"] != full["train/1.1_resnet"]


@pytest.mark.parametrize("text", ["ideal", "ideal,ideal", "ideal,foggy", ""])
def test_bad_condition_lists_are_refused(text: str) -> None:
    with pytest.raises(PihError, match="condition"):
        parse_conditions(text)


def test_cli_bad_conditions_is_one_line_exit_2_and_writes_nothing(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "sw"
    assert main(["sweep", "--preset", "smoke", "--conditions", "ideal,foggy", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "foggy" in err and "Traceback" not in err
    assert not out.exists()
    assert main(["sweep", "--preset", "smoke", "--conditions", "ideal,noise", "--epochs", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "epochs must be >= 1" in err and not out.exists()


def test_every_condition_is_a_study_with_its_realism_recorded(sweep: tuple[Path, dict]) -> None:
    root, doc = sweep
    assert doc["format"] == "pih-sweep" and [c["name"] for c in doc["conditions"]] == ["ideal", "noise"]
    for c in doc["conditions"]:
        assert set(c["rows"]) == {*SWEEP_NETWORKS, "expert"}
        assert (root / c["name"] / "table.md").is_file() and (root / c["name"] / "results.json").is_file()
        record = json.loads((root / c["name"] / "evals" / "2.7_resnet+ft-feat.random.json").read_text())
        assert record["env_config"].get("conditions", "ideal") == c["name"]
        assert ("ft_realism" in record["env_config"]) == (c["name"] == "noise")
        for nid, row in c["rows"].items():
            assert row["n"] == 2 and sum(row["counts"].values()) == 2, nid


def test_every_condition_faces_the_same_initial_conditions(sweep: tuple[Path, dict]) -> None:
    """Episode i starts at the same hole and the same peg offset relative to it in every condition."""
    root, _ = sweep
    starts = {}
    for name in ("ideal", "noise"):
        record = json.loads((root / name / "evals" / "1.4_resnet+ft.random.json").read_text())
        starts[name] = np.array([[*e["hole_position"], *e["ee"][0]] for e in record["episodes"]])
    assert starts["ideal"].shape == (2, 6)
    np.testing.assert_allclose(starts["ideal"], starts["noise"], atol=1e-6)


def test_the_sweep_table_json_and_figure_agree(sweep: tuple[Path, dict]) -> None:
    root, doc = sweep
    md = (root / "sweep.md").read_text()
    for q in doc["questions"]:
        assert [d["condition"] for d in q["by_condition"]] == ["ideal", "noise"]
        first, second = q["by_condition"]
        assert second["move"] == movement(first["verdict"], second["verdict"])
        assert q["label"] in md
    row = doc["conditions"][1]["rows"]["3.7"]
    lo, hi = row["full_ci95"]
    assert f"| 3.7 | x.7 F/T features | " in md and f"{row['percent']['full']:.0f} [{lo:.0f}, {hi:.0f}]" in md
    assert_figure(root / "figures" / "conditions.png", (1320, 418), min_data_pixels=50)


def test_the_sweep_questions_pair_each_claims_side_against_its_baseline() -> None:
    """Side a is the one the paper says is better, b its baseline, at the same K or controller:
    K = 2 (and 3) against K = 1 for x.1, x.4, x.7; x.4 and x.7 against x.1 at each K; x.4 against
    x.7 at each K; every claim with sign +1. A swapped side (the verdict's sign) or a dropped pair fails."""
    qs = {q.label: q for q in sweep_questions()}
    pairs = {label: [(a.network_id, b.network_id) for a, b in q.pairs] for label, q in qs.items()}
    assert pairs == {
        "K = 2 vs K = 1, x.1, x.4, x.7": [("2.1", "1.1"), ("2.4", "1.4"), ("2.7", "1.7")],
        "K = 3 vs K = 1, x.1, x.4, x.7": [("3.1", "1.1"), ("3.4", "1.4"), ("3.7", "1.7")],
        "vision + FT (x.4, x.7) vs vision only (x.1), K = 1, 2, 3": [("1.4", "1.1"), ("1.7", "1.1"), ("2.4", "2.1"),
                                                                     ("2.7", "2.1"), ("3.4", "3.1"), ("3.7", "3.1")],
        "raw F/T (x.4) vs F/T features (x.7), K = 1, 2, 3": [("1.4", "1.7"), ("2.4", "2.7"), ("3.4", "3.7")],
    }
    assert all(q.sign == 1 and q.scope == "pooled" for q in qs.values())


def _condition(name: str, full: dict[str, int]) -> ConditionResult:
    """A constructed condition: network ID -> 1 (every insertion full) or 0 (none), 2 seeds x 20."""
    from pih.envs.outcomes import OUTCOMES
    from pih.study.questions import answers
    from pih.study.report import Pooled

    rows = {nid: Pooled({o: 0 for o in OUTCOMES} | {"full": 40 * v, "touch": 40 * (1 - v)}, 40, (100.0 * v,) * 2)
            for nid, v in full.items()}
    outcomes = lambda nid, protocol: {s: np.full(20, float(full[nid])) for s in (0, 1)}  # noqa: E731
    return ConditionResult(name, condition_settings("smoke", name, seeds=2, episodes=20), rows,
                           answers(outcomes, sweep_questions(), resamples=200))


def test_the_sweep_files_say_how_each_verdict_moved_against_the_first_condition(tmp_path: Path) -> None:
    """Three constructed conditions with verdicts fixed by construction: under ``ideal`` only K = 1
    inserts (horizon contradicted, -100 points; F/T undecided), under ``noise`` everything inserts
    (all undecided), under ``tilt`` every K = 1 and every F/T network inserts, vision alone at K = 2
    and 3 does not (horizon -33.3, contradicted; F/T +66.7, supported). Each move is against
    ``ideal``, not the condition before it: tilt's horizon verdict holds, its F/T verdict appears;
    ideal's own is against itself."""
    from pih.study.report import wilson_interval

    ids = (*SWEEP_NETWORKS, "expert")
    ideal = _condition("ideal", {n: int(n.startswith("1.") or n == "expert") for n in ids})
    noise = _condition("noise", {n: 1 for n in ids})
    tilt = _condition("tilt", {n: int(n.startswith("1.") or n == "expert" or not n.endswith(".1")) for n in ids})
    doc = write_sweep(tmp_path, "smoke", [ideal, noise, tilt])
    assert json.loads((tmp_path / "sweep.json").read_text())["questions"] == doc["questions"]
    by = {q["label"]: [(d["condition"], d["verdict"], d["move"]) for d in q["by_condition"]] for q in doc["questions"]}
    k2, ft = "K = 2 vs K = 1, x.1, x.4, x.7", "vision + FT (x.4, x.7) vs vision only (x.1), K = 1, 2, 3"
    assert by[k2] == [("ideal", "contradicted", "holds"), ("noise", "undecided", "vanishes"),
                      ("tilt", "contradicted", "holds")]
    assert by[ft] == [("ideal", "undecided", "undecided in both"), ("noise", "undecided", "undecided in both"),
                      ("tilt", "supported", "appears")]
    md = (tmp_path / "sweep.md").read_text()
    assert md.startswith("# Findings under conditions (smoke: 2 training seeds x 20 insertions, hole random")
    (lo, hi), (nlo, nhi) = ((100 * x for x in wilson_interval(k, 40)) for k in (40, 0))
    full, none = f"100 [{lo:.0f}, {hi:.0f}]", f"0 [{nlo:.0f}, {nhi:.0f}]"
    assert f"| 2.4 | x.4 raw F/T | {none} | {full} | {full} |" in md
    assert f"| 2.1 | x.1 vision only | {none} | {full} | {none} |" in md
    cells = {label: next(x for x in md.splitlines() if x.startswith(f"| {label} |")).split(" | ")[2:] for label in by}
    assert cells[k2] == ["-100.0 [-100.0, -100.0] **contradicted**", "+0.0 [+0.0, +0.0] **undecided**, vanishes",
                         "-33.3 [-33.3, -33.3] **contradicted**, holds |"]
    assert cells[ft][2] == "+66.7 [+66.7, +66.7] **supported**, appears |"
    line = SweepRun(tmp_path, (ideal, noise, tilt), 60.0).line()  # the nine controllers pooled, not the expert
    assert line.startswith("sweep of 3 conditions (ideal 33 %, noise 100 %, tilt 78 % full, goal-independent")


def test_a_sweep_md_write_that_dies_midway_keeps_the_previous_table(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A reader never sees half a sweep.md: when its write fails once the file is open (here a
    text the encoder refuses at its end, as a kill or a full disk would stop it), the previous
    table stays whole and no temporary file is left."""
    import pih.study.sweep as sweep_mod

    ids = (*SWEEP_NETWORKS, "expert")
    results = [_condition("ideal", {n: 1 for n in ids}), _condition("noise", {n: 0 for n in ids})]
    write_sweep(tmp_path, "smoke", results)
    before = (tmp_path / "sweep.md").read_text()
    monkeypatch.setattr(sweep_mod, "sweep_markdown", lambda *a: before + "\ud800")  # a lone surrogate: no UTF-8
    with pytest.raises(UnicodeEncodeError):
        write_sweep(tmp_path, "smoke", results)
    assert (tmp_path / "sweep.md").read_text() == before
    assert not list(tmp_path.glob(".tmp-*"))
