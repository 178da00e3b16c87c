"""The task graph: content-addressed keys, the done-marker store, the scheduler (no simulation)."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
from pathlib import Path

import pytest

from pih.errors import PihError
from pih.study import executors, tasks
from pih.study.paper_table import TABLE2
from pih.study.presets import PRESETS, resolve


# ------------------------------------------------------------------ the graph
def test_graph_has_the_21_networks_eef_and_their_evaluations() -> None:
    g = tasks.build_graph(PRESETS["paper"])
    train = [t for t in g.tasks.values() if t.kind == "train"]
    assert len(train) == 22
    names = {t.output for t in train}
    assert "runs/eef" in names and "runs/2.4_resnet+ft" in names and "runs/3.7_resnet+ft-feat" in names
    for row in TABLE2:
        run = f"train/{row.network_id}_{row.controller}"
        assert g.tasks[run].params["horizon"] == row.horizon
        assert ("train/eef" in g.tasks[run].deps) == (row.horizon > 1)
        assert f"eval/{row.network_id}_{row.controller}/random" in g.tasks
        assert (f"eval/{row.network_id}_{row.controller}/fixed" in g.tasks) == (not row.goal_independent)
    evals = [t for t in g.tasks.values() if t.kind == "eval"]
    assert len(evals) == 21 + 12 + 1 + 3 + 1  # random, fixed (ee-based), eef, trajectories, expert
    assert {"pretrain", "features", "collect"} <= set(g.tasks)
    assert all(g.tasks[n].exclusive for n in ("collect", "pretrain", "features"))


def test_graph_order_is_topological_and_seeds_multiply_networks() -> None:
    g = tasks.build_graph(resolve("smoke", seeds=2))
    seen: set[str] = set()
    for name, task in g.tasks.items():
        assert all(d in seen for d in task.deps), name
        seen.add(name)
    assert "train/2.4_resnet+ft_seed1" in g.tasks and "train/eef_seed1" in g.tasks
    assert "train/eef_seed1" in g.tasks["train/2.4_resnet+ft_seed1"].deps
    assert "pretrain" not in g.tasks  # smoke uses the random encoder


def test_selection_keeps_only_the_chosen_networks() -> None:
    g = tasks.build_graph(PRESETS["smoke"], selection=("2.4",))
    assert sorted(n for n in g.tasks if n.startswith("train/")) == ["train/2.4_resnet+ft", "train/eef"]


def _changed(before: dict[str, str], after: dict[str, str]) -> set[str]:
    return {n for n in before if before[n] != after[n]}


def test_keys_are_stable_and_change_only_downstream_of_a_setting() -> None:
    s = PRESETS["smoke"]
    keys = tasks.build_graph(s).keys()
    assert keys == tasks.build_graph(dataclasses.replace(s)).keys()
    episodes = _changed(keys, tasks.build_graph(dataclasses.replace(s, episodes=3)).keys())
    assert episodes and all(n.startswith("eval/") and not n.endswith("/trajectory") for n in episodes)
    epochs = _changed(keys, tasks.build_graph(dataclasses.replace(s, epochs=3)).keys())
    assert "collect" not in epochs and "features" not in epochs and "train/eef" not in epochs
    assert "train/1.1_resnet" in epochs and "eval/1.1_resnet/random" in epochs and "eval/expert/random" not in epochs
    eef_epochs = _changed(keys, tasks.build_graph(dataclasses.replace(s, eef_epochs=3)).keys())
    assert "train/eef" in eef_epochs and "train/2.1_resnet" in eef_epochs and "train/1.1_resnet" not in eef_epochs
    demos = _changed(keys, tasks.build_graph(dataclasses.replace(s, demos=11)).keys())
    assert demos == set(keys) - {"eval/expert/random"}


_KEYS_SCRIPT = """
import dataclasses, json, sys
from pathlib import Path
from pih.study import tasks
from pih.study.presets import resolve
s = dataclasses.replace(resolve("thorough", remedies=("dart", "dagger", "clip", "shift"), conditions="real"),
                        imagenet_sha256="ab" * 32)
print(json.dumps(tasks.build_graph(s, weights_files={"imagenet": Path(sys.argv[1])}).keys()))
"""


def test_keys_are_the_same_in_a_fresh_process_and_for_a_weights_file_anywhere(tmp_path: Path) -> None:
    """Two processes with other string hash seeds, each naming the ImageNet file in another folder,
    give every task the same key (catches a set or a path in a key's blob: a warm rerun that redoes)."""
    import subprocess
    import sys

    keys = []
    for hash_seed, folder in (("1", tmp_path / "a"), ("2", tmp_path / "b")):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        done = subprocess.run([sys.executable, "-c", _KEYS_SCRIPT, str(folder / "w.pth")], env=env,
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        keys.append(json.loads(done.stdout))
    assert len(keys[0]) > 100 and "weights-imagenet" in keys[0]
    assert keys[0] == keys[1]


def test_key_covers_kind_params_and_dep_keys() -> None:
    t = tasks.Task("x", "eval", {"a": 1}, ("y",))
    k = tasks.task_key(t, {"y": "k1"})
    assert k != tasks.task_key(t, {"y": "k2"})
    assert k != tasks.task_key(dataclasses.replace(t, params={"a": 2}), {"y": "k1"})
    assert k == tasks.task_key(dataclasses.replace(t, name="other", meta={"label": 1}), {"y": "k1"})


def test_presets_and_overrides() -> None:
    assert PRESETS["paper"].demos == 1000 and PRESETS["paper"].episodes == 20
    assert PRESETS["smoke"].encoder_weights == "random" and PRESETS["quick"].encoder_weights == "sim"
    assert resolve("smoke", seeds=3, episodes=5).seeds == 3
    shorter = resolve("paper", epochs=30)
    assert (shorter.epochs, shorter.eef_epochs) == (30, PRESETS["paper"].eef_epochs)
    assert dataclasses.replace(shorter, epochs=PRESETS["paper"].epochs) == PRESETS["paper"]
    with pytest.raises(PihError, match="unknown preset 'nope'; choose one of: smoke, quick, paper"):
        resolve("nope")
    with pytest.raises(PihError, match="invalid study setting: episodes must be >= 1"):
        resolve("smoke", episodes=0)
    with pytest.raises(PihError, match="invalid study setting: epochs must be >= 1"):
        resolve("paper", epochs=0)


def test_remedies_and_conditions_reach_the_study_settings() -> None:
    """``pih reproduce --remedies dart,clip --conditions real`` is the preset with those two fields
    changed and nothing else (a resolve that dropped either ran the plain study, silently)."""
    study = resolve("smoke", remedies=("dart", "clip"), conditions="real")
    assert (study.remedies, study.conditions) == (("dart", "clip"), "real")
    assert dataclasses.replace(study, remedies=(), conditions="ideal") == PRESETS["smoke"]
    assert tasks.build_graph(study).keys() != tasks.build_graph(PRESETS["smoke"]).keys()


def test_presets_are_the_sizes_the_readme_promises() -> None:
    """``paper``: 1000 demos (collection seed 0), the frozen ``sim`` encoder, 100 epochs, one
    training seed, 20 insertions from evaluation seed 1. ``thorough``: ``paper``'s data, encoder and
    training (the same settings but seeds, insertions and batch; its seed-0 networks are ``paper``'s
    tasks, key for key) with 3 seeds x 50 insertions and the confounder rows: 322 tasks, 22 networks
    x 3 seeds + 3 controllers x 3 K x 2 encoders x 3 seeds + 3 x 2 K x 3 1-step selections = 138
    trainings, (21 + 12 + 1 + 9 x 2 + 6) x 3 + expert + 3 trajectories = 178 evaluations (README).
    ``smoke``: a handful of demos, 1-2 epochs, 2 insertions, the random encoder; ``quick`` smaller
    than ``paper`` in all three."""
    paper, thorough = PRESETS["paper"], PRESETS["thorough"]
    assert (paper.demos, paper.collect_seed, paper.encoder_weights, paper.epochs, paper.seeds, paper.episodes,
            paper.eval_seed, paper.confounders) == (1000, 0, "sim", 100, 1, 20, 1, False)
    assert (thorough.seeds, thorough.episodes, thorough.confounders, thorough.confounder_encoders) == (
        3, 50, True, ("random", "ssl"))
    assert dataclasses.replace(thorough, preset="paper", seeds=1, episodes=20, eval_batch=paper.eval_batch,
                               confounders=False) == paper
    p, t = tasks.build_graph(paper), tasks.build_graph(thorough)
    kept = {n: k for n, k in p.keys().items() if p.tasks[n].kind != "eval"}
    assert len(kept) == 25 and all(t.keys()[n] == k for n, k in kept.items())
    kinds = [task.kind for task in t.tasks.values()]
    assert (len(kinds), kinds.count("train"), kinds.count("eval")) == (322, 22 * 3 + 3 * 3 * 2 * 3 + 3 * 2 * 3,
                                                                        (21 + 12 + 1 + 9 * 2 + 6) * 3 + 1 + 3)
    smoke, quick = PRESETS["smoke"], PRESETS["quick"]
    assert smoke.demos <= 10 and smoke.epochs <= 2 and smoke.episodes == 2 and smoke.encoder_weights == "random"
    assert quick.demos < paper.demos and quick.epochs < paper.epochs and quick.episodes < paper.episodes


# ------------------------------------------------------------------ the store and execute()
def _graph(v: int = 1) -> tasks.Graph:
    g = tasks.Graph()
    g.add(tasks.Task("a", "record", {"v": v}, output="out/a.txt", exclusive=True))
    g.add(tasks.Task("b", "record", {"v": 2}, ("a",), output="out/b.txt"))
    g.add(tasks.Task("c", "record", {"v": 3}, ("a",), output="out/c.txt"))
    g.add(tasks.Task("d", "record", {"v": 4}, ("b", "c"), output="out/d.txt"))
    return g


class InlineBackend:
    """Runs tasks synchronously in this process, recording what ran concurrently."""

    def __init__(self) -> None:
        self.queue: list[tuple[int, tasks.TaskRun]] = []
        self.batches: list[list[str]] = []
        self._n = 0

    def submit(self, run: tasks.TaskRun) -> int:
        self._n += 1
        self.queue.append((self._n, run))
        return self._n

    def wait_any(self, handles):
        self.batches.append([r.task.name for _, r in self.queue])
        out = []
        for handle, run in self.queue:
            try:
                out.append((handle, tasks.execute(run), None))
            except Exception as exc:  # noqa: BLE001
                out.append((handle, None, exc))
        self.queue = []
        return out

    def close(self, abort: bool = False) -> None:
        pass


def _run(root: Path, g: tasks.Graph, force: bool = False, workers: int = 2) -> tuple[tasks.Plan, InlineBackend]:
    p = tasks.plan(root, g, force)
    backend = InlineBackend()
    executors.run_plan(root, p, backend, workers=workers, force=force)
    return p, backend


def test_run_plan_respects_deps_and_exclusive_tasks(tmp_path: Path, recording_kind) -> None:
    p, backend = _run(tmp_path, _graph())
    assert backend.batches == [["a"], ["b", "c"], ["d"]]
    assert (tmp_path / "out/d.txt").read_text() == "a;b;a;c;d;"
    marker = json.loads((tmp_path / ".tasks/d.json").read_text())
    assert marker["key"] == p.keys["d"] and marker["deps"] == {"b": p.keys["b"], "c": p.keys["c"]}
    assert marker["result"] == {"value": 4} and not (tmp_path / ".tasks/d.started.json").exists()
    assert (marker["executor"], marker["node"]) == ("inline", f"{socket.gethostname()}/{os.getpid()}")


def test_finished_tasks_are_skipped_and_a_change_reruns_only_downstream(tmp_path: Path, recording_kind) -> None:
    _run(tmp_path, _graph())
    recording_kind.clear()
    p, _ = _run(tmp_path, _graph())
    assert p.todo == () and recording_kind == []
    p, _ = _run(tmp_path, _graph(v=5))  # a's setting changed: everything below it reruns
    assert p.todo == ("a", "b", "c", "d")
    recording_kind.clear()
    (tmp_path / "out/c.txt").unlink()  # a lost output is recomputed, with what depends on nothing else
    p, _ = _run(tmp_path, _graph(v=5))
    assert p.todo == ("c",) and recording_kind == [("c", False)]
    events = tasks.Store(tmp_path).events()
    assert [e["task"] for e in events if e["event"] == "start"].count("a") == 2


def test_a_rerun_invalidates_the_old_marker_before_touching_the_output(tmp_path: Path, recording_kind) -> None:
    _run(tmp_path, _graph(v=1))
    recording_kind.fail.add("a")
    with pytest.raises(PihError, match="task a failed: boom"):
        _run(tmp_path, _graph(v=2))  # a's output is being replaced when it dies
    p = tasks.plan(tmp_path, _graph(v=1))  # back to the old settings: a is not "done" any more
    assert "a" in p.todo


def test_force_reruns_everything(tmp_path: Path, recording_kind) -> None:
    _run(tmp_path, _graph())
    recording_kind.clear()
    p, _ = _run(tmp_path, _graph(), force=True)
    assert p.done == () and [n for n, _ in recording_kind] == ["a", "b", "c", "d"]


def test_a_failed_task_stops_the_graph_and_keeps_finished_work(tmp_path: Path, recording_kind) -> None:
    recording_kind.fail.add("c")
    with pytest.raises(PihError, match="task c failed: boom"):
        _run(tmp_path, _graph())
    recording_kind.fail.clear()
    store = tasks.Store(tmp_path)
    assert store.read_marker("b") is not None and store.read_marker("d") is None
    assert [e["event"] for e in store.events() if e["task"] == "c"] == ["start", "fail"]
    recording_kind.clear()
    p, _ = _run(tmp_path, _graph())
    assert p.todo == ("c", "d")
    assert recording_kind == [("c", True), ("d", False)]  # c's attempt had this key: resumed


def test_an_interrupted_attempt_with_another_key_starts_over(tmp_path: Path, recording_kind) -> None:
    g = _graph()
    p = tasks.plan(tmp_path, g)
    store = tasks.Store(tmp_path)
    store.folder.mkdir(parents=True)
    (store.started("a")).write_text(json.dumps({"key": "something-else"}))
    tasks.execute(tasks.task_run(tmp_path, p, "a", cores=1))
    assert recording_kind == [("a", False)]


def test_a_done_marker_that_is_not_a_json_object_reruns_its_task(tmp_path: Path, recording_kind) -> None:
    """A marker holding valid JSON that is not an object (an edited or foreign file) counts as no
    marker: the task runs again, as for an unreadable one, instead of a traceback."""
    _run(tmp_path, _graph())
    tasks.Store(tmp_path).marker("c").write_text("[]")
    recording_kind.clear()
    p, _ = _run(tmp_path, _graph())
    assert p.todo == ("c",) and recording_kind == [("c", False)]


@pytest.mark.parametrize("damage", ['{"episodes": [', "", "[]"])
def test_a_damaged_json_output_reruns_its_task(tmp_path: Path, recording_kind, damage: str) -> None:
    """A finished task whose ``.json`` output (an evaluation record) was truncated, emptied or
    replaced by JSON that is no object counts as not done: a rerun computes it again (and nothing
    else), where the report had stopped on it, asking for a file no command rewrites."""
    g = _graph()
    g.add(tasks.Task("e", "record", {"v": 5}, ("b",), output="out/e.json"))
    _run(tmp_path, g)
    (tmp_path / "out/e.json").write_text(damage)
    recording_kind.clear()
    p, _ = _run(tmp_path, g)
    assert p.todo == ("e",) and recording_kind == [("e", False)]
    assert json.loads((tmp_path / "out/e.json").read_text()) == {"text": "a;b;e;"}


def test_a_torn_log_line_is_skipped(tmp_path: Path) -> None:
    store = tasks.Store(tmp_path)
    store.log("start", "a", "k")
    with open(store.folder / tasks.LOG, "a") as f:
        f.write('{"time": "2026-01-01", "event": "do')
    assert [e["event"] for e in store.events()] == ["start"]


def test_study_lock_is_exclusive(tmp_path: Path) -> None:
    store = tasks.Store(tmp_path)
    with store.lock("study", blocking=False) as first:
        assert first
        with store.lock("study", blocking=False) as second:
            assert not second


def test_unknown_executor_is_a_one_line_error() -> None:
    with pytest.raises(PihError, match="unknown executor 'slurm'; choose one of: local, ray"):
        executors.make_executor("slurm", 1)
    with pytest.raises(PihError, match="--ray-address needs --executor ray"):
        executors.make_executor("local", 1, "ray://x:1")


class OneAtATimeBackend(InlineBackend):
    """Finishes only the oldest running task per wait, so others are still running when the
    scheduler looks again; records every set of tasks running together."""

    def __init__(self) -> None:
        super().__init__()
        self.together: list[set[str]] = []

    def submit(self, run: tasks.TaskRun) -> int:
        handle = super().submit(run)
        self.together.append({r.task.name for _, r in self.queue})
        return handle

    def wait_any(self, handles):
        handle, run = self.queue.pop(0)
        return [(handle, tasks.execute(run), None)]


def test_an_exclusive_task_never_runs_beside_another_and_width_is_kept(tmp_path: Path, recording_kind) -> None:
    """x and y run together (2 workers); z (exclusive, after x) waits until y is done too, and
    nothing starts beside it; with one worker no two tasks ever run together."""
    g = tasks.Graph()
    g.add(tasks.Task("x", "record", {"v": 1}, output="out/x.txt"))
    g.add(tasks.Task("y", "record", {"v": 2}, output="out/y.txt"))
    g.add(tasks.Task("z", "record", {"v": 3}, ("x",), output="out/z.txt", exclusive=True))
    g.add(tasks.Task("w", "record", {"v": 4}, ("x",), output="out/w.txt"))
    backend = OneAtATimeBackend()
    executors.run_plan(tmp_path, tasks.plan(tmp_path, g), backend, workers=2)
    assert {"x", "y"} in backend.together
    assert all(group == {"z"} for group in backend.together if "z" in group), backend.together
    assert max(len(group) for group in backend.together) == 2
    one = OneAtATimeBackend()
    executors.run_plan(tmp_path / "one", tasks.plan(tmp_path / "one", g), one, workers=1)
    assert [len(group) for group in one.together] == [1, 1, 1, 1]


def test_a_task_is_schedulable_only_where_one_live_node_has_it_whole() -> None:
    """Ray keeps a task no node can take pending forever: the check reads live nodes only, needs
    the whole request on one node (two 1-CPU nodes do not make a 2-CPU task schedulable), and an
    exact fit is a fit."""
    nodes = [{"Alive": True, "Resources": {"CPU": 1.0}}, {"Alive": True, "Resources": {"CPU": 1.0}},
             {"Alive": False, "Resources": {"CPU": 8.0}}]
    executors.check_schedulable("train/x", {"CPU": 1}, nodes)  # an exact fit
    with pytest.raises(PihError, match=r"task features needs CPU=2 on one node, but no live node of the Ray "
                                       r"cluster has it \(largest: 1 CPU, 2 live node\(s\)\)"):
        executors.check_schedulable("features", {"CPU": 2}, nodes)
    with pytest.raises(PihError, match=r"needs CPU=1 .*\(largest: 0 CPU, 0 live node\(s\)\)"):
        executors.check_schedulable("collect", {"CPU": 1}, nodes[2:])


@pytest.fixture()
def threads_kind():
    """A task kind that records the cores it was handed and the thread count its body ran under."""
    seen: dict[str, tuple[int, str | None]] = {}

    def run(ctx: tasks.Context) -> dict:
        seen[ctx.run.task.name] = (ctx.cores, os.environ.get("OMP_NUM_THREADS"))
        return {}

    tasks.KINDS["threads"] = run
    yield seen
    del tasks.KINDS["threads"]


def test_an_exclusive_task_runs_on_every_workers_core_and_the_others_on_one(
        tmp_path: Path, threads_kind, monkeypatch: pytest.MonkeyPatch) -> None:
    """With 3 workers run_plan hands an exclusive task (features) 3 cores and a training 1, execute
    runs each body under that thread count, logs it, and then puts the environment back. Catches
    run_plan sizing every task as a non-exclusive one and execute dropping its thread_limit."""
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    g = tasks.Graph()
    g.add(tasks.Task("features", "threads", {}, output="out/features", exclusive=True))
    g.add(tasks.Task("train", "threads", {}, ("features",), output="out/train"))
    executors.run_plan(tmp_path, tasks.plan(tmp_path, g), InlineBackend(), workers=3)
    assert threads_kind == {"features": (3, "3"), "train": (1, "1")}
    assert os.environ["OMP_NUM_THREADS"] == "7"
    starts = [(e["task"], e["cores"]) for e in tasks.Store(tmp_path).events() if e["event"] == "start"]
    assert starts == [("features", 3), ("train", 1)]


def _weights_task(tmp_path: Path) -> tuple[Path, tasks.Plan, str]:
    """A real, cheap exclusive task (copy a weights file into the study, checked by its SHA-256):
    the study root, its plan and the file's hash."""
    import hashlib

    source = tmp_path / "weights.pth"
    source.write_bytes(b"encoder weights")
    sha = hashlib.sha256(b"encoder weights").hexdigest()
    g = tasks.Graph()
    g.add(tasks.Task("weights", "weights", {"spec": "x", "sha256": sha}, output="encoders/x.pth", exclusive=True,
                     meta={"source": str(source)}))
    root = tmp_path / "study"
    return root, tasks.plan(root, g), sha


def test_a_ray_task_asks_for_and_runs_on_at_most_the_largest_nodes_cpus(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """On a local 1-CPU Ray instance an exclusive task handed 3 cores (``--workers 3``) runs as a Ray
    task on 1 CPU and with 1 thread, the cores Ray gave it: telling the task the 3 it asked for
    oversubscribes the node, and asking Ray for 3 leaves it pending forever. The width without
    ``--workers`` is the cluster's CPUs. A 4-CPU node seen at the start that has left by the time
    the task is submitted no longer counts (sizing by the start's largest node refuses the task)."""
    ray = pytest.importorskip("ray")
    root, p, sha = _weights_task(tmp_path)
    big = {"NodeID": "gone", "Alive": True, "Resources": {"CPU": 4.0}}
    executor = executors.RayExecutor(1)
    try:
        assert (executor.node_cpus, executor.cluster_cpus) == (1, 1)
        assert (executor.width(None, 8), executor.width(3, 8)) == (1, 3)
        real_nodes = ray.nodes
        monkeypatch.setattr(ray, "nodes", lambda: [*real_nodes(), big])
        started = executors.RayExecutor(1)  # joins the running instance, as if the 4-CPU node were in it
        assert (started.node_cpus, started.cluster_cpus) == (4, 5)
        monkeypatch.setattr(ray, "nodes", lambda: [*real_nodes(), {**big, "Alive": False}])  # the node left
        handle = started.submit(tasks.task_run(root, p, "weights", cores=3))
        assert ray.wait([handle], timeout=120)[0], "the task never started: it asked Ray for more CPUs than a node has"
        [(_, marker, error)] = executor.wait_any([handle])
    finally:
        executor.close()
    assert error is None and marker["executor"] == "ray" and marker["node"].startswith("ray:")
    assert marker["result"] == {"path": str(root / "encoders/x.pth"), "sha256": sha}
    assert (root / "encoders/x.pth").read_bytes() == b"encoder weights"
    starts = [e["cores"] for e in tasks.Store(root).events() if e["event"] == "start"]
    assert starts == [1]
