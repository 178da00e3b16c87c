"""``pih reproduce --preset smoke`` end to end: the complete table, the cache, identical results from
a second run from scratch (fresh folder and cache), provenance, SIGKILL and resume, Ray, and
one-line errors.

The tests share one uninterrupted run (``study``) and run in file order.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import pytest

from figure_check import assert_figure
from pih.study.paper_table import TABLE2

PIH = [sys.executable, "-m", "pih.cli"]


def _reproduce(out: Path, *extra: str, check: bool = True, cache: Path | None = None,
               workers: str | None = "2") -> subprocess.CompletedProcess:
    """``pih reproduce --preset smoke`` into ``out``; with ``cache``, a cache folder of its own;
    ``workers`` None leaves the parallel width to the executor."""
    env = None if cache is None else {**os.environ, "PIH_CACHE_DIR": str(cache)}
    width = [] if workers is None else ["--workers", workers]
    proc = subprocess.run([*PIH, "reproduce", "--preset", "smoke", "--out", str(out), *width,
                           "--no-progress", *extra], capture_output=True, text=True, timeout=900, env=env)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _results(root: Path) -> dict:
    """results.json without its timing (the part two identical runs share)."""
    results = json.loads((root / "results.json").read_text())
    results.pop("timing")
    return results


def _events(root: Path, event: str) -> list[str]:
    from pih.study.tasks import Store

    return [e["task"] for e in Store(root).events() if e["event"] == event]


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict]]:
    """The uninterrupted run, from scratch: a fresh folder and a fresh cache (``root.parent / "cache"``)."""
    root = tmp_path_factory.mktemp("study") / "results"
    proc = _reproduce(root, cache=root.parent / "cache")
    assert "reproduce (smoke): 23 table rows" in proc.stdout
    yield root, _results(root)
    shutil.rmtree(root / "runs", ignore_errors=True)  # 22 checkpoints of ~45 MB each


def _drop_runs(root: Path) -> None:
    shutil.rmtree(root / "runs", ignore_errors=True)


def _markers(root: Path) -> dict[str, dict]:
    """Every task's done marker by file name."""
    markers = {p.name: json.loads(p.read_text()) for p in sorted((root / ".tasks").glob("*.json"))
               if not p.name.endswith(".started.json")}
    assert markers, f"no done markers under {root}"
    return markers


# ------------------------------------------------------------------ the complete study
def test_smoke_writes_a_complete_table(study) -> None:
    root, _ = study
    rows = list(csv.DictReader(open(root / "table.csv")))
    assert [r["network_id"] for r in rows] == [p.network_id for p in TABLE2] + ["eef", "expert"]
    for row, paper in zip(rows, TABLE2):
        assert row["description"] == paper.description
        assert (row["paper_full_pct"], row["paper_partial_pct"], row["paper_touch_pct"]) == (
            str(paper.full), str(paper.partial), str(paper.touch))
        assert row["goal_independent"] == ("yes" if paper.goal_independent else "no")
        assert row["protocol"] == ("random" if paper.goal_independent else "fixed")
        assert row["episodes"] == "2" and 0 <= float(row["full_pct"]) <= 100
        assert sum(float(row[f"{o}_pct"]) for o in ("full", "partial", "touch", "force_abort", "no_contact")) == 100
        assert (row["random_hole_full_pct"] != "") == (not paper.goal_independent)
    md = (root / "table.md").read_text()
    assert md.count("\n| 1.") == 7 and md.count("\n| 2.") == 7 and md.count("\n| 3.") == 7
    assert "| 3.7 | 3-step-ahead ResNet + FT features | **yes** | random | 2 |" in md


def test_smoke_writes_runs_evaluations_and_figures(study) -> None:
    root, results = study
    for paper in TABLE2:
        assert (root / "runs" / f"{paper.network_id}_{paper.controller}" / "model.safetensors").is_file()
    assert (root / "runs" / "eef" / "model.safetensors").is_file()
    # the study's one frozen encoder is stored once and referenced from every image controller
    (encoder,) = (root / "encoders").iterdir()
    for paper in TABLE2:
        run = root / "runs" / f"{paper.network_id}_{paper.controller}"
        assert json.loads((run / "config.json").read_text())["encoder"]["sha256"] == encoder.stem
        assert (run / "model.safetensors").stat().st_size < encoder.stat().st_size / 10
    # the large machine-read files are compact JSON (a quarter of the indented size): one line each
    records = [root / "results.json", *sorted((root / "evals").rglob("*.json"))]
    assert len(records) > 30 and all(f.read_text().count("\n") == 1 for f in records)
    for name, size in (("success_by_controller", (1320, 462)), ("trajectories", (1100, 462)),
                       ("loss_curves", (1430, 440))):
        assert_figure(root / "figures" / f"{name}.png", size)
    nets = {n["network_id"]: n for n in results["networks"]}
    assert len(nets) == 22 and nets["2.4"]["run"] == "runs/2.4_resnet+ft"
    assert set(nets["1.2"]["evals"]) == {"fixed", "random"} and set(nets["1.1"]["evals"]) == {"random", "trajectory"}
    episodes = sum(len(e["episodes"]) for n in nets.values() for e in n["evals"].values())
    assert episodes == 21 * 2 + 12 * 2 + 2 + 3
    assert nets["1.1"]["evals"]["random"]["checkpoint"] == "runs/1.1_resnet"
    assert nets["2.1"]["train"]["best_epoch"] >= 1 and "train_seconds" not in nets["2.1"]["train"]


def test_smoke_writes_a_self_contained_html_report(study) -> None:
    """report.html has a row per network and plays every row back; the browser checks are
    tests/test_report_html.py's."""
    root, _ = study
    text = (root / "report.html").read_text()
    assert re.findall(r'<tr data-row="([^"]+)"', text) == [p.network_id for p in TABLE2] + ["eef", "expert"]
    players, missing = text.count('<figure class="player'), text.count('<div class="missing')
    assert players + missing == 2 * 23 and players >= 23  # every smoke episode is traced: one clip a row at least
    assert "http://" not in text and "https://" not in text and 'src="data:image/png;base64,' in text
    timing = json.loads((root / "results.json").read_text())["timing"]["report_html"]
    assert 0 < timing["playback_s"] <= timing["total_s"]  # recorded; how fast is make bench's (no timed tests)


def test_a_run_folder_is_loadable_by_pih_eval_and_reproduces_its_row(study, tmp_path: Path) -> None:
    root, results = study
    stored = next(n for n in results["networks"] if n["network_id"] == "2.4")["evals"]["random"]
    s = results["settings"]
    out = tmp_path / "again.json"
    subprocess.run([*PIH, "eval", "--checkpoint", str(root / "runs/2.4_resnet+ft"), "--episodes", str(s["episodes"]),
                    "--seed", str(s["eval_seed"]), "--max-steps", str(s["max_steps"]), "--batch", str(s["eval_batch"]),
                    "--hole", "random", "--workers", "1", "--trace", s["trace"], "--json", str(out), "--no-progress"],
                       check=True, timeout=300)
    again = json.loads(out.read_text())
    assert again["episodes"] == stored["episodes"] and again["summary"] == stored["summary"]


def test_every_task_ran_in_a_local_worker_process(study) -> None:
    """The done markers name the executor and the node: this host and the pids of the 2 workers."""
    import socket

    root, _ = study
    markers = _markers(root)
    assert len(markers) == 62 and {m["executor"] for m in markers.values()} == {"local"}
    hosts, pids = zip(*(m["node"].rsplit("/", 1) for m in markers.values()))
    assert set(hosts) == {socket.gethostname()}
    assert len(set(pids)) == 2 and str(os.getpid()) not in pids, "--workers 2: two spawned processes"


# ------------------------------------------------------------------ the cache
def test_rerun_skips_all_finished_work(study) -> None:
    root, results = study
    starts = len(_events(root, "start"))
    proc = _reproduce(root)
    assert "ran 0 task(s), reused 62 from the cache" in proc.stdout
    assert len(_events(root, "start")) == starts  # nothing was started again
    assert _results(root) == results


def test_a_changed_setting_reruns_only_what_depends_on_it(study, tmp_path: Path) -> None:
    import dataclasses

    from pih.study.pipeline import Options, reproduce
    from pih.study.presets import PRESETS

    root, _ = study
    copy = tmp_path / "results"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("*.safetensors"))  # keep disk use small
    for run in (root / "runs").iterdir():
        os.link(run / "model.safetensors", copy / "runs" / run.name / "model.safetensors")
    for encoder in (root / "encoders").iterdir():  # the frozen encoder the checkpoints reference
        os.link(encoder, copy / "encoders" / encoder.name)
    n_before = len(_events(copy, "start"))
    settings = dataclasses.replace(PRESETS["smoke"], trajectory_offset=(-0.01, 0.012))
    outcome = reproduce(settings, Options(root=copy, workers=1, progress=False))
    assert sorted(outcome.ran) == ["eval/1.1_resnet/trajectory", "eval/2.1_resnet/trajectory",
                                   "eval/3.1_resnet/trajectory"]
    assert sorted(_events(copy, "start")[n_before:]) == sorted(outcome.ran)
    traj = json.loads((copy / "evals/1.1_resnet.trajectory.json").read_text())
    assert traj["settings"]["peg_offset"] == [-0.01, 0.012]
    _drop_runs(copy)


# ------------------------------------------------------------------ determinism and provenance
def _tensors_equal(a: Path, b: Path) -> bool:
    from safetensors.torch import load_file

    x, y = load_file(str(a)), load_file(str(b))
    return x.keys() == y.keys() and all(bool((x[k] == y[k]).all()) for k in x)


def test_a_second_run_from_scratch_gives_identical_results(study, tmp_path: Path) -> None:
    """Another fresh folder and another fresh cache: the same results.json once timing is dropped,
    the same demonstrations, image features and weights."""
    from pih.data.demos import content_hash

    root, results = study
    again = tmp_path / "results"
    proc = _reproduce(again, cache=tmp_path / "cache")
    assert "ran 62 task(s), reused 0 from the cache" in proc.stdout, "nothing came from the first run"
    assert _results(again) == results
    assert content_hash(again / "data/demos.hdf5") == content_hash(root / "data/demos.hdf5")
    first, second = (sorted((c / "features").glob("*.safetensors")) for c in (root.parent / "cache", tmp_path / "cache"))
    assert [p.name for p in first] == [p.name for p in second] and len(first) == 1
    assert _tensors_equal(first[0], second[0]), "image features computed twice from scratch agree"
    runs = sorted(p.name for p in (root / "runs").iterdir())
    assert runs == sorted(p.name for p in (again / "runs").iterdir()) and len(runs) == 22
    for name in runs:
        assert _tensors_equal(root / "runs" / name / "model.safetensors", again / "runs" / name / "model.safetensors"), name
    _drop_runs(again)


def test_results_and_evaluations_record_settings_seeds_versions_and_commit(study) -> None:
    import mujoco
    import torch

    import pih
    from pih.provenance import git_commit

    root, results = study
    want = {"pih_version": pih.__version__, "mujoco_version": mujoco.__version__,
            "torch_version": torch.__version__, "git_commit": git_commit()}
    settings = results["settings"]
    assert settings["preset"] == "smoke" and settings["collect_seed"] == 0 and settings["eval_seed"] == 1
    assert {k: results["provenance"].get(k) for k in want} == want
    for path in sorted((root / "evals").glob("*.json")):
        record = json.loads(path.read_text())
        assert record["settings"]["seed"] == settings["eval_seed"] and record["env_config"], path.name
        assert {k: record["provenance"].get(k) for k in want} == want, path.name
    for run in sorted((root / "runs").iterdir()):
        config = json.loads((run / "config.json").read_text())
        assert "seed" in config["train_config"] and {k: config["provenance"].get(k) for k in want} == want, run.name
    timing = json.loads((root / "results.json").read_text())["timing"]
    by_kind = timing["by_kind"]  # where the time went, summed from the tasks' own durations
    assert set(by_kind) == {"collect", "features", "train", "eval"}  # smoke: random encoder, no pretrain
    assert sum(k["tasks"] for k in by_kind.values()) == len(timing["tasks"])
    assert sum(k["seconds"] for k in by_kind.values()) == pytest.approx(sum(timing["tasks"].values()), abs=1e-2)


def test_the_table_counts_the_evaluation_records_it_summarises(study) -> None:
    """Every row's percentages are its evaluation records' episodes counted, in our outcomes and
    in the paper's grades, and the paired answers pair those same records."""
    root, results = study
    for row in results["rows"]:
        if row["network_id"] == "expert":
            continue
        net = [n for n in results["networks"] if n.get("row_id", n["network_id"]) == row["network_id"]]
        episodes = [e for n in net for e in n["evals"][row["protocol"]]["episodes"]]
        ours = row["ours"]
        assert ours["n"] == len(episodes), row["network_id"]
        assert ours["counts"] == {o: sum(e["outcome"] == o for e in episodes) for o in ours["counts"]}
        grades = ours["paper_grades"]["counts"]
        assert grades == {g: sum(e["paper_outcome"] == g for e in episodes) for g in grades}
        assert ours["protective_stop"]["count"] == sum(e["protective_stop"] for e in episodes)
    table = (root / "table.md").read_text()
    assert "## The paper's questions, paired" in table and results["answers"]
    assert {a["verdict"] for a in results["answers"]} <= {"supported", "contradicted", "undecided"}


# ------------------------------------------------------------------ crash safety
def _kill_after(root: Path, done_events: int) -> None:
    """Start reproduce, SIGKILL it once the log holds ``done_events`` finished tasks."""
    proc = subprocess.Popen([*PIH, "reproduce", "--preset", "smoke", "--out", str(root), "--workers", "2",
                             "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while len(_events(root, "done")) < done_events and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "reproduce finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in state


def test_sigkill_then_rerun_finishes_with_identical_results(study, tmp_path: Path) -> None:
    from pih.study.tasks import Store

    _, results = study
    root = tmp_path / "results"
    _kill_after(root, 8)  # during the trainings
    time.sleep(0.5)
    pids = {e["pid"] for e in Store(root).events()} - {os.getpid()}
    assert not [p for p in pids if _alive(p)], "workers outlived the killed reproduce"
    _kill_after(root, len(_events(root, "done")) + 20)  # during the evaluations
    _reproduce(root)
    assert _results(root) == results
    events = [(e["event"], e["task"]) for e in Store(root).events()]
    finished = {}
    for i, (event, task) in enumerate(events):
        finished.setdefault(task, i) if event == "done" else None
    again = [t for i, (e, t) in enumerate(events) if e == "start" and i > finished[t]]
    assert not again, f"finished work was recomputed: {again}"
    assert len(finished) == 62
    _drop_runs(root)


# ------------------------------------------------------------------ Ray
@pytest.mark.slow
def test_ray_executor_gives_the_same_results(study, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    _, results = study
    root = tmp_path / "ray"
    _reproduce(root, "--executor", "ray", "--networks", "2.4,1.3")
    markers = _markers(root)  # every task ran as a Ray task: named so by the executor, on a Ray node
    assert {m["executor"] for m in markers.values()} == {"ray"}, {n: m["executor"] for n, m in markers.items()}
    nodes = {m["node"].rsplit("/", 1)[0] for m in markers.values()}
    assert len(nodes) == 1 and re.fullmatch(r"ray:[0-9a-f]{56}", nodes.pop()), nodes
    ray = _results(root)
    local = {n["network_id"]: n for n in results["networks"]}
    for net in ray["networks"]:
        assert net == local[net["network_id"]], net["network_id"]
    assert {n["network_id"] for n in ray["networks"]} == {"2.4", "1.3", "eef"}
    assert ray["reference"] == results["reference"]
    _drop_runs(root)


@pytest.mark.slow
def test_ray_cluster_of_two_one_cpu_nodes_finishes_the_study(study, tmp_path: Path) -> None:
    """A real multi-node cluster (ray.cluster_utils.Cluster: two 1-CPU nodes): the exclusive tasks
    ask for at most the largest node's CPUs instead of staying pending forever, every task says
    it ran on Ray, both nodes take work, and the results equal the local executor's."""
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    _, results = study
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    try:
        cluster.wait_for_nodes()
        root = tmp_path / "cluster"
        _reproduce(root, "--executor", "ray", "--ray-address", cluster.address, "--networks", "2.4,1.3")
    finally:
        cluster.shutdown()
    markers = _markers(root)
    assert {m["executor"] for m in markers.values()} == {"ray"}
    assert len({m["node"].rsplit("/", 1)[0] for m in markers.values()}) == 2  # both nodes ran tasks
    local = {n["network_id"]: n for n in results["networks"]}
    for net in _results(root)["networks"]:
        assert net == local[net["network_id"]], net["network_id"]
    _drop_runs(root)


@pytest.mark.slow
def test_a_node_lost_mid_study_keeps_finished_work_and_the_rerun_resumes(study, tmp_path: Path) -> None:
    """Three 1-CPU nodes, no --workers: the study runs three tasks at once. One node is removed
    (its raylet and workers killed) while a task runs on it: the study stops with one line saying
    the finished work is kept; rerun on the cluster (now with a 2-CPU node added: 4 CPUs) it keeps
    every task finished before, runs at the cluster's new width and gives the local results."""
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    _, results = study
    root = tmp_path / "lost"
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    doomed = cluster.add_node(num_cpus=1)
    try:
        cluster.wait_for_nodes()
        args = ["--executor", "ray", "--ray-address", cluster.address, "--networks", "2.4,1.3"]
        first = subprocess.Popen([*PIH, "reproduce", "--preset", "smoke", "--out", str(root), "--no-progress", *args],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        before = _wait_for_a_task_on(root, doomed.node_id, first)
        cluster.remove_node(doomed)
        err = first.communicate(timeout=300)[1].strip().splitlines()
        assert first.returncode == 2, err
        assert len(err) == 1 and "Ray cluster" in err[0] and "rerun the same command to resume" in err[0], err
        cluster.add_node(num_cpus=2)
        cluster.wait_for_nodes()
        _reproduce(root, *args, workers=None)
    finally:
        cluster.shutdown()
    after = _markers(root)
    assert before and all(after[name] == marker for name, marker in before.items()), "finished work was redone"
    assert len(after) > len(before)
    timing = json.loads((root / "results.json").read_text())["timing"]
    assert timing["executor"] == "ray" and timing["workers"] == 4  # the cluster's CPUs, not this machine's cores
    local = {n["network_id"]: n for n in results["networks"]}
    for net in _results(root)["networks"]:
        assert net == local[net["network_id"]], net["network_id"]
    _drop_runs(root)


def _wait_for_a_task_on(root: Path, node_id: str, proc: subprocess.Popen, timeout: float = 300) -> dict[str, dict]:
    """Wait until a task runs on Ray node ``node_id`` after at least one training finished; returns
    the done markers then."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the study ended before a task ran on the node: {proc.stderr.read()[-2000:]}"
        running = []
        for path in (root / ".tasks").glob("*.started.json"):
            try:
                running.append(json.loads(path.read_text()).get("node", ""))
            except (FileNotFoundError, json.JSONDecodeError):
                continue
        done = _markers(root) if any((root / ".tasks").glob("train*.json")) else {}
        if any(n.startswith(f"ray:{node_id}/") for n in running) and any(m["kind"] == "train" for m in done.values()):
            return done
        time.sleep(0.1)
    raise AssertionError("no task started on the node in time")


def test_a_ray_cluster_without_cpus_fails_at_once_naming_the_resource(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        cluster.wait_for_nodes()
        start = time.monotonic()
        proc = _reproduce(tmp_path / "none", "--executor", "ray", "--ray-address", cluster.address, check=False)
        seconds = time.monotonic() - start
    finally:
        cluster.shutdown()
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1, proc.stderr[-2000:]
    assert "task collect needs CPU=" in err[0] and "no live node of the Ray cluster has it" in err[0], err
    assert seconds < 120, "it must not wait for a node that never comes"


def test_largest_node_cpus_reads_live_nodes_only() -> None:
    from pih.study.executors import largest_node_cpus

    nodes = [{"Alive": True, "Resources": {"CPU": 1.0}}, {"Alive": False, "Resources": {"CPU": 8.0}},
             {"Alive": True, "Resources": {"CPU": 2.0, "GPU": 1.0}}, {"Alive": True, "Resources": {}}]
    assert largest_node_cpus(nodes) == 2 and largest_node_cpus([]) == 0


def test_the_help_quotes_the_presets_defaults(cli_help: dict) -> None:
    """``pih reproduce --help`` gives the presets' seeds, insertions and epochs, and ``--preset``'s defaults
    (paper; thorough for ``pih sweep``) are the ones named; catches a preset resized without its help."""
    from pih.cli import build_parser
    from pih.study.presets import PRESETS

    paper, thorough = PRESETS["paper"], PRESETS["thorough"]
    assert all(p.seeds == paper.seeds for name, p in PRESETS.items() if name != "thorough")
    assert f"the preset's; {paper.seeds}, or {thorough.seeds} in thorough)" in cli_help["reproduce"]["seeds"]
    assert f"the preset's; paper {paper.episodes}, thorough {thorough.episodes})" in cli_help["reproduce"]["episodes"]
    assert paper.epochs == thorough.epochs
    assert f"(paper and thorough: {paper.epochs};" in cli_help["reproduce"]["epochs"]
    parser = build_parser()
    assert parser.parse_args(["reproduce"]).preset == "paper" and "(default paper)" in cli_help["reproduce"]["preset"]
    assert parser.parse_args(["sweep", "--conditions", "ideal,noise"]).preset == "thorough"
    assert "(default thorough)" in cli_help["sweep"]["preset"]


def test_the_help_names_every_preset_and_condition_set_and_no_other(cli_help: dict) -> None:
    """``--preset`` and ``--conditions`` list their names by hand (the registries import MuJoCo when
    the parser is built); this keeps the lists equal to :data:`PRESETS` and :data:`CONDITIONS`, so a
    preset or condition set added, renamed or removed without its help fails here."""
    import re

    from pih.envs.conditions import CONDITIONS
    from pih.study.presets import PRESETS

    def listed(text: str) -> list[str]:
        """The names of a help text's list, ``a, b or c`` / ``a (what), b, c; more``."""
        names = re.sub(r"\([^)]*\)", "", text).split(";")[0].replace(" or ", ", ")
        return [n.strip() for n in names.split(",")]

    for command in ("reproduce", "sweep"):
        preset = cli_help[command]["preset"]
        assert listed(preset.removeprefix("study size: ")) == list(PRESETS), (command, preset)
    conditions = cli_help["reproduce"]["conditions"]
    assert listed(conditions.split("):", 1)[1]) == list(CONDITIONS), conditions


# ------------------------------------------------------------------ errors
def _one_line_error(argv: list[str]) -> str:
    proc = subprocess.run([*PIH, *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    return proc.stderr


def test_unknown_preset_is_a_one_line_error(tmp_path: Path) -> None:
    err = _one_line_error(["reproduce", "--preset", "huge", "--out", str(tmp_path / "r")])
    assert "unknown preset 'huge'; choose one of: smoke, quick, paper" in err
    assert not (tmp_path / "r").exists()


def test_unknown_network_and_foreign_folder_are_one_line_errors(tmp_path: Path) -> None:
    err = _one_line_error(["reproduce", "--preset", "smoke", "--networks", "4.1", "--out", str(tmp_path / "r")])
    assert "unknown network ID(s) 4.1" in err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("do not delete")
    err = _one_line_error(["reproduce", "--preset", "smoke", "--out", str(tmp_path / "mine")])
    assert "not a pih study" in err and (tmp_path / "mine" / "thesis.tex").is_file()
