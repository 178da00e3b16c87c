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


@pytest.mark.parametrize("collect, message", [
    ({"expert": "force_aware"}, "unknown expert 'force_aware'"),
    ({"noise_sigma": [0.0005] * 3}, "unknown collection setting 'noise_sigma'"),
])
def test_a_remedy_whose_collection_setting_would_be_dropped_is_refused_in_one_line(
        collect: dict, message: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
        capsys: pytest.CaptureFixture) -> None:
    """A remedy added to the table with a collection setting the ``collect`` task does not read (a
    misspelt expert or key) is refused when the study is planned, naming the remedy, instead of
    collecting the scripted expert's clean demonstrations under the remedy's name."""
    from pih.cli import main
    from pih.errors import PihError
    from pih.study import remedies

    monkeypatch.setitem(remedies.REMEDIES, "typo", remedies.Remedy("typo", "a remedy added later", collect=collect))
    with pytest.raises(PihError, match=f"remedy 'typo': {message}"):
        build_graph(dataclasses.replace(PRESETS["smoke"], remedies=("typo",)))
    code = main(["reproduce", "--preset", "smoke", "--out", str(tmp_path / "s"), "--remedies", "typo"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
    assert not list((tmp_path / "s").glob("data/*.hdf5"))


def test_the_help_names_every_registered_remedy_and_its_horizons(monkeypatch: pytest.MonkeyPatch) -> None:
    """``pih reproduce --help`` lists every remedy of the table, one registered later too, and the
    horizons beyond K = 1 each has."""
    import argparse

    from pih.cli import build_parser
    from pih.study import remedies

    monkeypatch.setitem(remedies.REMEDIES, "clip+shift", remedies.Remedy(
        "clip+shift", "clipped inputs and shifted images", train={"input_conditioning": "clip", "augment": "shift"},
        horizons=(1, 3)))
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    text = " ".join(next(a for a in sub.choices["reproduce"]._actions if a.dest == "remedies").help.split())
    names = text.split("comma-separated names from ", 1)[1].split(", or all")[0].split(", ")
    assert names == list(remedies.REMEDIES)
    assert "(dart also at K = 2 and 3, clip+shift also at K = 3)" in text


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


def test_each_remedy_has_the_settings_its_readme_row_names(tmp_path: Path) -> None:
    """The README's remedies table: dart 0.3 mm (K = 1, 2, 3), force-dart the force-aware expert
    with 0.5 mm, dagger 2 rounds x 200 rollouts for 1000 demos at beta 0.5 halved, dagger+dart on
    dart's demos, shift 4 cached copies of 4 px, chunk H = 4 with temporal ensembling, clip."""
    from pih.dagger import DaggerConfig
    from pih.data.noise import NoiseInjection
    from pih.force_expert import FORCE_AWARE
    from pih.policies.chunking import ChunkSpec
    from pih.study.remedies import REMEDIES, dagger_settings
    from pih.train import TrainConfig

    sigma = lambda name: NoiseInjection.from_dict(REMEDIES[name].collect["noise"]).sigma  # noqa: E731
    assert sigma("dart") == sigma("dagger+dart") == pytest.approx((0.0003,) * 3)
    assert REMEDIES["dart"].horizons == (1, 2, 3)
    assert sigma("force-dart") == pytest.approx((0.0005,) * 3)
    assert REMEDIES["force-dart"].collect["expert"] == FORCE_AWARE
    assert REMEDIES["dagger+dart"].data_name == REMEDIES["dart"].data_name
    for name in ("dagger", "dagger+dart"):
        dagger = DaggerConfig(train=None, out=tmp_path, **dagger_settings(REMEDIES[name], 1000, None))
        assert (dagger.rounds, dagger.episodes, dagger.beta_of(1), dagger.beta_of(2)) == (2, 200, 0.5, 0.25), name
    train = {n: TrainConfig(data=tmp_path / "d.hdf5", controller="resnet+ft", out=tmp_path / n, **REMEDIES[n].train)
             for n in ("shift", "chunk", "clip")}
    assert (train["shift"].augment, train["shift"].augment_copies, train["shift"].augment_pad) == ("shift", 4, 4)
    assert train["chunk"].chunking == ChunkSpec(4, "ensemble") and train["clip"].input_conditioning == "clip"


def test_the_remedies_table_puts_each_remedy_under_its_papers_recipe_row() -> None:
    """Constructed rows: a remedy row appears after the paper's-recipe row of its network ID and
    names its remedy; a network without remedy rows stays out of the section."""
    from pih.envs.outcomes import OUTCOMES
    from pih.study.remedy_report import remedies_markdown
    from pih.study.report import Pooled, Row

    def row(network_id: str, full: int) -> Row:
        counts = {o: 0 for o in OUTCOMES} | {"full": full, "touch": 10 - full}
        return Row(network_id, "", "resnet+ft", 1, True, "random", Pooled(counts, 10))

    lines = remedies_markdown([row("1.4@remedy-dart", 9), row("2.1", 5), row("1.4", 4), row("1.7", 6),
                               row("1.7@remedy-chunk", 7), row("1.7@remedy-clip", 8)], [])
    body = [line.split(" | ")[:3] for line in lines if line.startswith("| 1.") or line.startswith("| 2.")]
    assert body == [["| 1.4", "resnet+ft", "paper's recipe"], ["| 1.4@remedy-dart", "resnet+ft", "dart"],
                    ["| 1.7", "resnet+ft", "paper's recipe"], ["| 1.7@remedy-chunk", "resnet+ft", "chunk"],
                    ["| 1.7@remedy-clip", "resnet+ft", "clip"]]
    assert remedies_markdown([row("1.4", 4)], []) == []


def test_the_remedies_figure_names_the_horizons_it_draws(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The figure's title gives the horizons of the groups it draws: K = 1 alone for K = 1 rows,
    K = 1, 2 once a remedy row at K = 2 (dart's extra horizons) is in the table."""
    from pih.envs.outcomes import OUTCOMES
    from pih.study import remedy_report
    from pih.study.report import Pooled, Row

    def row(network_id: str, k: int) -> Row:
        counts = {o: 0 for o in OUTCOMES} | {"full": 5, "touch": 5}
        return Row(network_id, "", "resnet+ft", k, True, "random", Pooled(counts, 10))

    titles: list[str] = []
    monkeypatch.setattr(remedy_report, "save_figure",
                        lambda fig, path: titles.append(fig.axes[0].get_title()) or path)
    one = [row("1.4", 1), row("1.4@remedy-dart", 1)]
    remedy_report.figure_remedies(one, tmp_path / "a.png")
    remedy_report.figure_remedies(one + [row("2.4", 2), row("2.4@remedy-dart", 2)], tmp_path / "b.png")
    assert titles == ["remedies for compounding error (K = 1)", "remedies for compounding error (K = 1, 2)"]
