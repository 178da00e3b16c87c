"""Remedy rows of the study (``pih reproduce --remedies``): each paired with the study's own
network on the same starts, with its own data where it changes the demonstrations."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import pytest

from pih.study.pipeline import Options, reproduce
from pih.study.presets import PRESETS
from pih.study.tasks import build_graph

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REMEDIES = ("dagger", "dart", "clip", "dagger+dart")


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    settings = dataclasses.replace(PRESETS["smoke"], remedies=REMEDIES)
    root = tmp_path_factory.mktemp("remedy-study")
    reproduce(settings, Options(root=root, workers=2, selection=("1.4",), progress=False))
    return root, json.loads((root / "results.json").read_text())


def test_each_remedy_is_a_row_evaluated_on_the_study_starts(study: tuple[Path, dict]) -> None:
    root, results = study
    rows = {r["network_id"]: r for r in results["rows"]}
    for remedy in REMEDIES:
        assert f"1.4@remedy-{remedy}" in rows
        evals = next(n for n in results["networks"] if n["variant"] == f"remedy-{remedy}")["evals"]
        base = next(n for n in results["networks"] if n["network_id"] == "1.4" and n["variant"] == "")["evals"]
        starts = lambda e: [(ep["seed"], ep["ee"][0]) for ep in e["random"]["episodes"]]  # noqa: E731
        assert starts(evals) == starts(base), "a remedy faces exactly the study's initial conditions"
    table = (root / "table.md").read_text()
    assert "## Remedies for compounding error" in table
    assert (root / "figures" / "remedies.png").is_file()
    answers = {a["label"] for a in results["answers"] if a["scope"] == "remedy per controller"}
    assert {f"1.4@remedy-{r} vs 1.4" for r in REMEDIES} <= answers


def test_noise_injection_rows_train_on_their_own_noisy_collection(study: tuple[Path, dict]) -> None:
    root, results = study
    with h5py.File(root / "data" / "demos-dart.hdf5", "r") as f:
        assert json.loads(f.attrs["noise"])["sigma"] == [0.0003] * 3
    for remedy in ("dart", "dagger+dart"):
        net = next(n for n in results["networks"] if n["variant"] == f"remedy-{remedy}")
        data = net["train"].get("dagger", [{}])[0].get("data") if remedy == "dagger+dart" else None
        config = json.loads((root / net["run"] / ("round_0" if data else "") / "config.json").read_text())
        assert Path(config["dataset"]["path"]).name == "demos-dart.hdf5", remedy
    assert not (root / "data" / "demos-dagger+dart.hdf5").exists(), "remedies with one collection share it"


def test_dagger_starts_from_the_study_network_and_clip_is_recorded(study: tuple[Path, dict]) -> None:
    root, results = study
    dagger = next(n for n in results["networks"] if n["variant"] == "remedy-dagger")
    rounds = dagger["train"]["dagger"]
    assert Path(rounds[0]["run"]).name == "1.4_resnet+ft", "round 0 is the study's own network, not retrained"
    assert not (root / dagger["run"] / "round_0").exists()
    assert len(rounds) == 3 and all(r["rollout_outcomes"] for r in rounds[1:])
    clip = next(n for n in results["networks"] if n["variant"] == "remedy-clip")
    assert json.loads((root / clip["run"] / "config.json").read_text())["architecture"]["input_conditioning"] == "clip"


def test_remedy_rows_leave_the_study_tasks_and_keys_as_they_were() -> None:
    plain = build_graph(PRESETS["smoke"])
    remedied = build_graph(dataclasses.replace(PRESETS["smoke"], remedies=REMEDIES))
    keys, more = plain.keys(), remedied.keys()
    assert all(more[name] == key for name, key in keys.items())


def test_an_unknown_remedy_is_one_line_and_exit_status_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from pih.cli import main

    code = main(["reproduce", "--preset", "smoke", "--out", str(tmp_path / "s"), "--remedies", "dart,magic"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "unknown remedy 'magic'" in err[0]
    assert not (tmp_path / "s").exists()


def test_noise_injection_also_gets_rows_at_k2_and_k3_with_the_eef() -> None:
    from pih.study.questions import remedy_questions

    graph = build_graph(dataclasses.replace(PRESETS["smoke"], remedies=("dart", "clip")))
    for k in (2, 3):
        task = graph.tasks[f"train/{k}.4_resnet+ft_remedy-dart"]
        assert "train/eef" in task.deps and task.params["horizon"] == k
        assert "collect-dart" in task.deps
        assert f"train/{k}.4_resnet+ft_remedy-clip" not in graph.tasks  # clip is a K = 1 remedy
    labels = {q.label for q in remedy_questions(("dart",), ("resnet", "resnet+ft", "resnet+ft-feat"))}
    assert {"K = 2 vs K = 1 with dart, x.1, x.4, x.7", "K = 3 vs K = 1 with dart, x.1, x.4, x.7"} <= labels
