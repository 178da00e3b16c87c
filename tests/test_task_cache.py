"""What the study's task cache promises beyond tests/test_study.py: a code-only change reruns
nothing (and says so), a bumped TASK_VERSION reruns everything, a lost cache file is recomputed,
``--force`` never resumes, an output its writer refuses to resume is started over, a killed
write's temporary files are cleaned, and a second ``pih reproduce`` in one folder is refused.
Tasks run in this process through :func:`pih.study.tasks.execute` (no executor, no simulation
but one 2-episode collection)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pih.cli import main
from pih.errors import PihError
from pih.study import tasks
from pih.study.presets import PRESETS


def _graph(cache_file: Path) -> tasks.Graph:
    g = tasks.Graph()
    g.add(tasks.Task("data", "record", {"v": 1}, output="data/a.txt"))
    g.add(tasks.Task("cache", "record", {"cache_file": str(cache_file)}, ("data",)))  # output lives outside the study
    g.add(tasks.Task("fit", "record", {"v": 2}, ("data", "cache"), output="runs/fit.txt"))
    return g


def _run_all(root: Path, g: tasks.Graph, force: bool = False) -> tasks.Plan:
    p = tasks.plan(root, g, force)
    for name in p.todo:
        tasks.execute(tasks.task_run(root, p, name, cores=1, force=force))
    return p


def test_a_code_only_change_reruns_nothing_and_is_named(tmp_path: Path, recording_kind,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Keys cover settings, not code (README: a warm rerun after code-free commits reuses every
    task); the cached tasks of another commit are listed for the note. Catches a key that covers
    the git commit, and a stale_code that never reports."""
    root, g = tmp_path / "study", _graph(tmp_path / "cache" / "feat.txt")
    keys = g.keys()
    assert _run_all(root, g).todo == ("data", "cache", "fit")
    monkeypatch.setattr(tasks, "git_commit", lambda: "0" * 40 + "+dirty")  # another version of the code
    assert g.keys() == keys
    p = tasks.plan(root, g)
    assert p.todo == () and tasks.stale_code(root, p) == ["data", "cache", "fit"]
    monkeypatch.undo()
    assert tasks.stale_code(root, tasks.plan(root, g)) == []


def test_a_bumped_task_version_changes_every_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """TASK_VERSION is the one way to invalidate a computation its params do not show."""
    g = tasks.build_graph(PRESETS["smoke"])
    before = g.keys()
    monkeypatch.setattr(tasks, "TASK_VERSION", tasks.TASK_VERSION + 1)
    after = g.keys()
    assert all(before[n] != after[n] for n in before)


def test_a_lost_cache_file_reruns_its_task_and_nothing_else(tmp_path: Path, recording_kind) -> None:
    """A task whose output is a global cache file (features) is done only while that file exists:
    a cleared cache recomputes it under the same key; its dependants keep theirs."""
    cache_file = tmp_path / "cache" / "feat.txt"
    root, g = tmp_path / "study", _graph(cache_file)
    _run_all(root, g)
    cache_file.unlink()
    recording_kind.clear()
    assert _run_all(root, g).todo == ("cache",)
    assert recording_kind == [("cache", False)] and cache_file.read_text() == "data;cache;"


def test_force_starts_an_interrupted_attempt_over(tmp_path: Path, recording_kind) -> None:
    """An attempt of the same key left behind is resumed by a plain rerun, never under --force."""
    root, g = tmp_path / "study", _graph(tmp_path / "cache" / "feat.txt")
    p = tasks.plan(root, g)
    store = tasks.Store(root)
    store.folder.mkdir(parents=True)
    store.started("data").write_text(json.dumps({"key": p.keys["data"]}))
    tasks.execute(tasks.task_run(root, p, "data", cores=1, force=True))
    assert recording_kind == [("data", False)]
    store.started("data").write_text(json.dumps({"key": p.keys["data"]}))
    store.marker("data").unlink()
    tasks.execute(tasks.task_run(root, p, "data", cores=1))
    assert recording_kind[-1] == ("data", True)


def test_an_output_its_writer_refuses_to_resume_is_started_over(tmp_path: Path) -> None:
    """A collect task with an attempt of its key left behind resumes; when what lies at its output
    cannot be resumed (here not a dataset at all), the task starts over instead of failing."""
    from pih.data.demos import open_demos

    root = tmp_path / "study"
    g = tasks.Graph()
    g.add(tasks.Task("collect", "collect", {"episodes": 2, "seed": 0, "hole": "fixed"}, output="data/demos.hdf5"))
    p = tasks.plan(root, g)
    store = tasks.Store(root)
    store.folder.mkdir(parents=True)
    store.started("collect").write_text(json.dumps({"key": p.keys["collect"]}))
    (root / "data").mkdir()
    (root / "data/demos.hdf5").write_bytes(b"what a killed run left")
    marker = tasks.execute(tasks.task_run(root, p, "collect", cores=1))
    assert marker["result"]["episodes"] == 2
    with open_demos(root / "data/demos.hdf5") as demos:
        assert sum(demos.outcome_counts().values()) == 2
    events = [e["event"] for e in store.events() if e["task"] == "collect"]
    assert events == ["start", "restart", "done"]


def test_clean_stale_removes_the_temporary_files_of_killed_writes_only(tmp_path: Path) -> None:
    """Every study folder a task writes to, run folders included; nothing else is touched."""
    root = tmp_path
    folders = ["data", "evals", tasks.STORE, "figures", "runs/1.1_resnet", "."]
    kept = []
    for folder in folders:
        (root / folder).mkdir(parents=True, exist_ok=True)
        (root / folder / ".tmp-model.safetensors.x1").write_bytes(b"half")
        (root / folder / "model.safetensors").write_bytes(b"whole")
        kept.append(root / folder / "model.safetensors")
    (root / "runs/1.1_resnet/.tmp-dir.x2").mkdir()
    tasks.clean_stale(root)
    assert sorted(p for p in root.rglob("*") if p.is_file()) == sorted(kept)
    assert not list(root.rglob(".tmp-*"))


def test_a_study_folder_is_told_from_new_and_foreign_ones(tmp_path: Path) -> None:
    assert tasks.read_study_dir(tmp_path / "nowhere") == "new"
    (tmp_path / "empty").mkdir()
    assert tasks.read_study_dir(tmp_path / "empty") == "new"
    (tmp_path / "study" / tasks.STORE).mkdir(parents=True)
    (tmp_path / "study" / "table.md").write_text("x")
    assert tasks.read_study_dir(tmp_path / "study") == "study"
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("x")
    assert tasks.read_study_dir(tmp_path / "mine") == "other"
    (tmp_path / "file").write_text("x")
    with pytest.raises(PihError, match="is a file; choose a folder"):
        tasks.read_study_dir(tmp_path / "file")


def test_a_second_reproduce_in_the_same_folder_is_refused(tmp_path: Path) -> None:
    from pih.study.pipeline import Options, reproduce

    root = tmp_path / "study"
    with tasks.Store(root).lock("study", blocking=False) as free:
        assert free
        with pytest.raises(PihError, match="another pih reproduce is running in"):
            reproduce(PRESETS["smoke"], Options(root=root, workers=1, progress=False))
    assert sorted(p.name for p in root.iterdir()) == [tasks.STORE], "nothing written"


def test_an_empty_network_list_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "study"
    assert main(["reproduce", "--preset", "smoke", "--networks", ",", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("pih reproduce: error: unknown network ID(s) (none given)")
    assert not out.exists()


@pytest.mark.parametrize(("field", "value", "message"), [
    ("demos", 4, "demos must be >= 5"), ("eef_epochs", 0, "epochs must be >= 1"),
    ("patience", 0, "patience must be >= 1"), ("seeds", 0, "seeds must be >= 1"),
    ("eval_batch", 0, "eval_batch must be >= 1"), ("max_steps", 0, "max_steps must be >= 1"),
    ("conditions", "foggy", "conditions must be one of ideal"),
])
def test_every_invalid_study_setting_is_refused(field: str, value: object, message: str) -> None:
    import dataclasses

    with pytest.raises(PihError, match=f"invalid study setting: {message}"):
        dataclasses.replace(PRESETS["smoke"], **{field: value})


def test_a_task_is_added_once_and_after_its_deps() -> None:
    """The graph never silently replaces a task of the same name (two remedies sharing a data
    task must share one definition), nor takes one before what it reads."""
    g = tasks.Graph()
    g.add(tasks.Task("collect", "collect", {"episodes": 10}))
    with pytest.raises(ValueError, match="duplicate or unknown deps"):
        g.add(tasks.Task("collect", "collect", {"episodes": 20}))
    with pytest.raises(ValueError, match=r"unknown deps \['features'\]"):
        g.add(tasks.Task("train/x", "train", {}, ("collect", "features")))
    assert g.tasks["collect"].params == {"episodes": 10} and list(g.tasks) == ["collect"]


def _changed_by(field: str, value: object) -> set[str]:
    import dataclasses

    s = PRESETS["smoke"]
    before, after = tasks.build_graph(s).keys(), tasks.build_graph(dataclasses.replace(s, **{field: value})).keys()
    assert before.keys() == after.keys()
    return {n for n in before if before[n] != after[n]}


@pytest.mark.parametrize(("field", "value", "reruns"), [
    ("collect_seed", 1, "all but the expert"), ("eval_seed", 2, "evaluations"), ("max_steps", 16, "evaluations"),
    ("eval_batch", 3, "evaluations but the 1-episode trajectories"),
    ("trace", "all", "evaluations of the networks but the trajectories (those trace all)"),
    ("lr", 2e-3, "trainings and the networks' evaluations"),
    ("batch_size", 128, "trainings and the networks' evaluations"),
    ("hidden", 128, "trainings and the networks' evaluations"),
    ("patience", 3, "trainings and the networks' evaluations"),
])
def test_each_result_setting_reruns_exactly_what_depends_on_it(field: str, value: object, reruns: str) -> None:
    """Every StudySettings field that changes a result enters the keys of the tasks it acts on and
    of nothing else (test_study.py covers episodes, epochs, eef_epochs and demos)."""
    g = tasks.build_graph(PRESETS["smoke"])
    evals = {n for n, t in g.tasks.items() if t.kind == "eval"}
    trajectories = {n for n in evals if n.endswith("/trajectory")}
    expert = {"eval/expert/random"}
    trains = {n for n, t in g.tasks.items() if t.kind == "train"}
    want = {"all but the expert": set(g.tasks) - expert, "evaluations": evals,
            "evaluations but the 1-episode trajectories": evals - trajectories,
            "evaluations of the networks but the trajectories (those trace all)": evals - trajectories - expert,
            "trainings and the networks' evaluations": trains | (evals - expert)}[reruns]
    assert _changed_by(field, value) == want
