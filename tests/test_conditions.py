"""Named condition sets (issue 12, section 4): every set round-trips through JSON, ``ideal`` is
today's testbed exactly, a set reaches the collection's file and the study's tasks, and the ideal
study's task keys are the ones it had before condition sets existed."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads)
import dataclasses
import json
from pathlib import Path

import pytest

from pih.cli import main
from pih.data.demos import open_demos
from pih.envs.conditions import CONDITIONS, ConditionSet, env_config_for, get_conditions
from pih.envs.peg_in_hole import EnvConfig
from pih.errors import PihError
from pih.sim.ft_realism import FTRealism
from pih.sim.scene import SceneConfig
from pih.study.presets import PRESETS, resolve
from pih.study.tasks import build_graph


@pytest.mark.parametrize("name", sorted(CONDITIONS))
def test_every_condition_set_round_trips_through_json(name: str) -> None:
    conditions = get_conditions(name)
    assert ConditionSet.from_dict(json.loads(json.dumps(conditions.to_dict()))) == conditions
    cfg = env_config_for(name)
    again = EnvConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg and again.conditions == name


def test_the_registry_holds_what_exists_and_real_is_the_union() -> None:
    assert list(CONDITIONS) == ["ideal", "noise", "visual", "tilt", "arm6", "real"]
    real, noise, visual, tilt = (get_conditions(n) for n in ("real", "noise", "visual", "tilt"))
    assert real.robot == get_conditions("arm6").robot == "arm6" and tilt.robot == noise.robot == "cartesian"
    assert real.ft_realism == noise.ft_realism == FTRealism() and noise.domain_randomization is False
    assert real.domain_randomization and visual.domain_randomization and visual.ft_realism is None
    assert tilt.ft_realism is None and not tilt.domain_randomization
    for field in ("tilt_max_deg", "grip_lateral_stiffness", "grip_angular_stiffness"):
        ideal = getattr(get_conditions("ideal"), field)
        assert getattr(real, field) == getattr(tilt, field) != ideal
        assert getattr(noise, field) == getattr(visual, field) == ideal


def test_tilt_patches_the_scene_grip_and_the_per_episode_tilt_only() -> None:
    base = EnvConfig(scene=SceneConfig(clearance=0.001), observe_image=False)
    cfg = env_config_for("tilt", base)
    assert cfg.tilt_max_deg == 2.0 and cfg.scene.grip_lateral_stiffness == 5000.0
    assert cfg.scene.grip_angular_stiffness == 5.0 and cfg.scene.clearance == 0.001
    assert cfg.scene.replace(grip_lateral_stiffness=None, grip_angular_stiffness=None) == base.scene
    assert env_config_for("ideal", cfg) == base
    d = cfg.to_dict()
    assert d["tilt_max_deg"] == 2.0 and d["scene"]["grip_angular_stiffness"] == 5.0


def test_a_condition_set_written_before_tilt_existed_still_reads() -> None:
    old = {"name": "noise", "description": "x", "ft_realism": FTRealism().__dict__, "domain_randomization": False}
    assert ConditionSet.from_dict(json.loads(json.dumps(old))).tilt_max_deg == 0.0


def test_ideal_is_todays_testbed_and_its_json_is_unchanged() -> None:
    assert env_config_for("ideal") == EnvConfig()
    d = EnvConfig().to_dict()
    assert not {"ft_realism", "domain_randomization", "conditions"} & set(d)  # old readers and keys unaffected
    old = {k: v for k, v in d.items()}  # a file written before condition sets: reads as ideal
    assert EnvConfig.from_dict(old).conditions == "ideal"


def test_a_set_patches_only_the_realism_of_a_base_config() -> None:
    base = EnvConfig(scene=SceneConfig(clearance=0.001), observe_image=False)
    cfg = env_config_for("real", base)
    assert cfg.scene.replace(grip_lateral_stiffness=None, grip_angular_stiffness=None, robot="cartesian") == base.scene
    assert cfg.scene.robot == "arm6" and cfg.observe_image is False
    assert cfg.ft_realism == FTRealism() and cfg.domain_randomization and cfg.conditions == "real"
    assert env_config_for("ideal", cfg) == dataclasses.replace(base)


def test_unknown_name_lists_the_valid_ones() -> None:
    valid = "ideal, noise, visual, tilt, arm6, real"
    with pytest.raises(PihError, match=f"unknown conditions 'foggy'; choose one of: {valid}"):
        get_conditions("foggy")


@pytest.mark.parametrize("argv", [
    ["collect", "--episodes", "2", "--workers", "1", "--no-progress", "--conditions", "foggy"],
    ["eval", "--expert", "--episodes", "1", "--no-progress", "--conditions", "foggy"],
    ["reproduce", "--preset", "smoke", "--no-progress", "--conditions", "foggy"],
    ["train", "--data", "demos.hdf5", "--out", "run", "--quiet", "--conditions", "foggy"],
], ids=["collect", "eval", "reproduce", "train"])
def test_cli_unknown_conditions_is_one_line_exit_2(argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture) -> None:
    monkeypatch.chdir(tmp_path)
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and "unknown conditions 'foggy'" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_collect_with_noise_writes_the_settings_into_the_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "noise.hdf5"
    assert main(["collect", "--episodes", "2", "--out", str(out), "--workers", "1", "--no-progress",
                 "--conditions", "noise"]) == 0
    assert capsys.readouterr().out.startswith("2 episodes (full 2)")  # the expert still inserts
    with open_demos(out) as demos:
        assert demos.env_config == env_config_for("noise")
        assert demos.attrs["env_config"]["conditions"] == "noise"
        assert demos.attrs["env_config"]["ft_realism"]["noise_std"] == list(FTRealism().noise_std)


def test_eval_under_a_set_records_it(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "e.json"
    assert main(["eval", "--expert", "--episodes", "2", "--max-steps", "5", "--workers", "1", "--no-progress",
                 "--conditions", "real", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert EnvConfig.from_dict(record["env_config"]) == env_config_for("real")


def test_the_study_passes_a_set_to_collections_and_evaluations_only() -> None:
    ideal = build_graph(PRESETS["smoke"])
    assert all("conditions" not in t.params for t in ideal.tasks.values())
    assert "conditions" not in PRESETS["smoke"].to_dict()
    noisy_settings = resolve("smoke", conditions="noise")
    assert noisy_settings.to_dict()["conditions"] == "noise"
    noisy = build_graph(noisy_settings)
    assert ideal.tasks.keys() == noisy.tasks.keys()
    for name, task in noisy.tasks.items():
        has = task.params.get("conditions") == "noise"
        assert has == (task.kind in ("collect", "eval")), name
        if not has:
            assert task.params == ideal.tasks[name].params
    ideal_keys, noisy_keys = ideal.keys(), noisy.keys()
    assert ideal_keys["collect"] != noisy_keys["collect"]


def test_a_changed_definition_gets_new_task_keys(monkeypatch: pytest.MonkeyPatch) -> None:
    """The study's keys hold the set's definition, not only its name: a study folder made under
    an older ``real`` is not reused for today's."""
    from pih.envs import conditions as registry

    before = build_graph(resolve("smoke", conditions="noise")).keys()
    changed = dataclasses.replace(registry.CONDITIONS["noise"], ft_realism=FTRealism(cutoff_hz=5.0))
    monkeypatch.setitem(registry.CONDITIONS, "noise", changed)
    after = build_graph(resolve("smoke", conditions="noise")).keys()
    assert before["collect"] != after["collect"] and before["eval/expert/random"] != after["eval/expert/random"]


def test_a_study_under_a_set_names_it_in_its_table_and_page_titles(monkeypatch: pytest.MonkeyPatch,
                                                                      tmp_path: Path) -> None:
    """table.md's and report.html's title name the study's condition set, a set registered later
    too, so a sweep's ``OUT/<condition>/`` tables cannot pass for the ideal study's, and an epoch
    count other than the preset's (``--epochs``); the ideal study's title is the one it always had."""
    from pih.envs import conditions as registry
    from pih.study import pipeline, report

    monkeypatch.setitem(registry.CONDITIONS, "soft-grip",
                        ConditionSet("soft-grip", "a compliant grip alone", grip_lateral_stiffness=5000.0))
    smoke = PRESETS["smoke"]
    ideal = (f"Table 2 of the paper beside ours (preset smoke: {smoke.demos} demos, {smoke.episodes} insertions x "
             f"{smoke.seeds} seed(s) per network, encoder {smoke.encoder_weights}")
    cases = (("ideal", None, ideal + ")"), ("noise", None, ideal + ", conditions noise)"),
             ("soft-grip", None, ideal + ", conditions soft-grip)"),
             ("ideal", smoke.epochs, ideal + ")"), ("noise", smoke.epochs + 3, ideal + f", {smoke.epochs + 3} epochs, "
                                                                                    "conditions noise)"))
    for k, (name, epochs, title) in enumerate(cases):
        root = tmp_path / f"{k}-{name}"
        root.mkdir()
        settings = resolve("smoke", conditions=name, epochs=epochs)
        pipeline._write_tables(root, settings, [], [])
        pipeline._write_page(root, settings, [], [], [], report.Evals(), {})
        assert (root / "table.md").read_text().splitlines()[0] == f"# {title}", name
        assert f"<h1>{title}</h1>" in (root / "report.html").read_text(), name


def test_only_a_randomised_look_gets_its_own_pretraining() -> None:
    """``visual`` and ``real`` pre-train the ``sim`` encoder on their own images; the other sets
    share the ideal encoder, so their studies' pretrain and feature keys are the ideal study's."""
    ideal = build_graph(resolve("quick")).keys()
    for name in ("noise", "tilt", "arm6", "visual", "real"):
        graph = build_graph(resolve("quick", conditions=name))
        own = name in ("visual", "real")
        assert (graph.tasks["pretrain"].params.get("conditions") == name) == own, name
        assert (graph.keys()["pretrain"] != ideal["pretrain"]) == own, name


@pytest.fixture(scope="module")
def noise_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five expert demos collected under ``noise`` (3/1/1 demos in the splits)."""
    out = tmp_path_factory.mktemp("noise") / "demos.hdf5"
    assert main(["collect", "--episodes", "5", "--out", str(out), "--workers", "1", "--no-progress",
                 "--conditions", "noise", "--noise", "0"]) == 0
    return out


def _train_argv(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), "--controller", "resnet+ft", "--encoder-weights", "random",
            "--epochs", "1", "--quiet", *extra]


def test_train_under_the_data_s_set_records_it(noise_demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    assert main(_train_argv(noise_demos, out, "--conditions", "noise")) == 0
    config = json.loads((out / "config.json").read_text())
    assert EnvConfig.from_dict(config["env_config"]) == env_config_for("noise")


@pytest.mark.parametrize("name", ["ideal", "tilt"])
def test_train_refuses_data_of_another_set_in_one_line(name: str, noise_demos: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    status = main(_train_argv(noise_demos, out, "--conditions", name))
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert f"collected under conditions 'noise', not {name!r}" in err and not out.exists()


def test_train_refuses_data_whose_realism_is_not_its_label() -> None:
    """A file labelled ``noise`` whose sensor chain is not today's ``noise`` (an older definition)."""
    from pih.envs.conditions import check_collected_under

    older = dataclasses.replace(env_config_for("noise"), ft_realism=FTRealism(cutoff_hz=5.0))
    with pytest.raises(PihError, match="differs from the set's definition"):
        check_collected_under(older, "noise", "old.hdf5")
    check_collected_under(env_config_for("noise"), "noise", "new.hdf5")


@pytest.mark.parametrize("name", sorted(CONDITIONS))
def test_train_s_sim_encoder_is_the_one_the_study_of_the_set_builds(name: str, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """``--encoder-weights sim`` on data of a set: pre-trained on that set's images where it
    randomises the look (the study's ``pretrain`` task renders the same env), else the ideal one."""
    from pih.policies import pretrain
    from pih.study.tasks import pretrain_conditions
    from pih.train import run_encoder_weights

    asked = []
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"stand-in")

    def fake(seed: int = 0, progress: bool = True, config=None, *, force: bool = False, env_config=None) -> Path:
        asked.append(env_config)
        return weights
    monkeypatch.setattr(pretrain, "ensure_sim_encoder", fake)
    run_encoder_weights("sim", env_config_for(name).to_dict(), progress=False)
    study = pretrain_conditions(resolve("quick", conditions=name))
    expected = env_config_for(name) if study else None
    assert asked == [expected]
    assert (expected is not None) == (name in ("visual", "real"))
