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
from pih.study.sweep import SWEEP_NETWORKS, condition_settings, movement, parse_conditions, sweep_questions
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
