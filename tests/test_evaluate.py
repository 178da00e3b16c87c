"""Closed-loop evaluation: determinism over workers and batching, the record's schema, videos,
and one-line errors for checkpoints that are missing or do not match the environment."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from pih.cli import main
from pih.envs.outcomes import OUTCOMES
from pih.evaluate import (
    TRACE_COLUMNS, TRACE_SUCCESSES, CheckpointSource, EvalSettings, ExpertSource, StatelessPolicy, chunks,
    episode_seed, evaluate, run_chunk, strip_timing,
)


@pytest.fixture(scope="module")
def checkpoint(real_demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny trained ``resnet+ft`` run (the session's 10 real demos, 1 epoch, random frozen encoder)."""
    from pih.train import TrainConfig, train

    root = tmp_path_factory.mktemp("ckpt")
    return train(TrainConfig(data=real_demos, controller="resnet+ft", out=root / "run", encoder_weights="random",
                             epochs=1, batch_size=256), progress=False)


def _expert(**kw) -> dict:
    settings = EvalSettings(**{"episodes": 4, "hole": "random", "seed": 3, "batch": 2, "max_steps": 60, **kw})
    return evaluate(ExpertSource(), settings)


# ------------------------------------------------------------------ seeds and chunks
def test_episode_seeds_depend_on_seed_and_index_only_and_differ_from_the_demos() -> None:
    from pih.data.episodes import episode_seed as demo_seed

    assert episode_seed(0, 5) == episode_seed(0, 5)
    seeds = {episode_seed(s, i) for s in range(3) for i in range(50)}
    assert len(seeds) == 150
    assert not seeds & {demo_seed(s, i) for s in range(3) for i in range(50)}


def test_chunks_are_fixed_by_batch() -> None:
    assert chunks(5, 2) == [range(0, 2), range(2, 4), range(4, 5)]
    assert chunks(3, 10) == [range(0, 3)]


# ------------------------------------------------------------------ the record
def test_record_schema_and_summary() -> None:
    record = json.loads(json.dumps(_expert()))  # JSON-able as it is
    assert {"checkpoint", "hole", "seed", "episodes", "summary"} <= set(record)
    assert record["hole"] == "random" and record["seed"] == 3 and "wall_s" in record["timing"]
    assert record["training_seed"] is None  # the expert is not trained
    keys = {"episode", "seed", "outcome", "paper_outcome", "protective_stop", "steps", "depth", "peak_force",
            "hole_position", "ee"}
    for i, episode in enumerate(record["episodes"]):
        assert set(episode) == keys  # no trace unless asked for
        assert episode["episode"] == i and episode["seed"] == episode_seed(3, i)
        assert episode["outcome"] in OUTCOMES and len(episode["ee"]) == episode["steps"] + 1
        assert (episode["paper_outcome"], episode["protective_stop"]) == ("full", False)
        assert len(episode["hole_position"]) == 3 and all(len(p) == 3 for p in episode["ee"])
    summary = record["summary"]
    assert set(summary["counts"]) == set(OUTCOMES) == set(summary["percent"])
    assert summary["n"] == 4 and sum(summary["counts"].values()) == 4
    assert sum(summary["percent"].values()) == pytest.approx(100.0)
    assert summary["counts"]["full"] == 4  # the expert, told the hole position, inserts everywhere
    assert summary["paper"] == {"counts": {"full": 4, "partial": 0, "touch": 0, "no_contact": 0},
                                "percent": {"full": 100.0, "partial": 0.0, "touch": 0.0, "no_contact": 0.0},
                                "protective_stop": 0}
    holes = {tuple(e["hole_position"]) for e in record["episodes"]}
    assert len(holes) == 4  # randomised


def test_same_seed_same_record_for_any_worker_count() -> None:
    settings = EvalSettings(episodes=4, hole="random", seed=3, batch=2, max_steps=60)
    one = evaluate(ExpertSource(), settings, workers=1)
    two = evaluate(ExpertSource(), settings, workers=2)
    assert strip_timing(one) == strip_timing(two)
    other = evaluate(ExpertSource(), dataclasses.replace(settings, seed=4))
    assert other["episodes"][0]["ee"][0] != one["episodes"][0]["ee"][0]


def test_lockstep_batches_do_not_leak_between_episodes() -> None:
    single, batched = _expert(batch=1), _expert(batch=4)
    assert single["episodes"] == batched["episodes"]  # the expert is per-episode: batching changes nothing


def test_policy_sees_stacked_observations_of_the_running_episodes() -> None:
    from pih.envs.peg_in_hole import EnvConfig

    shapes: list[tuple] = []

    def act(obs):
        shapes.append((obs["image"].shape, obs["ft"].shape))
        n = len(obs["ft"])
        return np.tile([0.0, 0.0, -0.002], (n, 1)) if len(shapes) < 4 else np.zeros((n, 3))

    records = run_chunk(StatelessPolicy(act, ("image", "ft")), EnvConfig(), [0, 1, 2],
                        EvalSettings(episodes=3, hole="fixed", max_steps=5))
    assert shapes[0] == ((3, 60, 60, 3), (3, 6)) and len(shapes) == 5
    assert [r.steps for r in records] == [5, 5, 5]
    dz = records[0].ee[3][2] - records[0].ee[0][2]
    assert dz == pytest.approx(-0.006, abs=1e-3)  # three 2 mm steps down


def test_peg_offset_and_fixed_hole() -> None:
    from pih.sim.scene import SceneConfig

    record = _expert(episodes=1, hole="fixed", peg_offset=(0.01, -0.015), max_steps=2)
    episode = record["episodes"][0]
    hole = SceneConfig().train_hole_xy
    assert episode["hole_position"][:2] == pytest.approx(list(hole))
    assert episode["ee"][0][0] - hole[0] == pytest.approx(0.01, abs=1e-4)
    assert episode["ee"][0][1] - hole[1] == pytest.approx(-0.015, abs=1e-4)


def test_an_explicit_hole_gets_the_same_relative_starts_as_fixed_and_random() -> None:
    """``hole=(x, y)`` puts every episode's hole there, and episode i starts where it starts relative
    to the hole under ``fixed`` and ``random`` (the same initial conditions in every protocol; an
    explicit position that falls back to the training location fails)."""
    at = (0.46, -0.07)
    records = {hole: _expert(episodes=2, hole=hole, max_steps=1) for hole in (at, "fixed", "random")}
    explicit = records[at]
    assert explicit["hole"] == list(at) == explicit["settings"]["hole"]
    assert all(e["hole_position"][:2] == pytest.approx(at, abs=1e-9) for e in explicit["episodes"])
    for i, episode in enumerate(explicit["episodes"]):
        start = np.subtract(episode["ee"][0], episode["hole_position"])
        for hole in ("fixed", "random"):
            other = records[hole]["episodes"][i]
            assert other["seed"] == episode["seed"]
            np.testing.assert_allclose(np.subtract(other["ee"][0], other["hole_position"]), start, atol=2e-5)


def test_without_max_steps_an_episode_ends_at_the_envs_150_step_limit() -> None:
    """``max_steps=None`` keeps the env's time limit (150 steps, 7.5 s): a policy that holds still is
    truncated there, never touching (a rollout that ignores the env's truncation steps on; the
    policy refuses to, so the test fails instead of hanging)."""
    from pih.envs import MAX_EPISODE_STEPS
    from pih.envs.peg_in_hole import EnvConfig

    calls: list[int] = []

    def hold(obs):
        calls.append(len(obs["ee"]))
        assert len(calls) <= MAX_EPISODE_STEPS, "stepped past the env's time limit"
        return np.zeros((len(obs["ee"]), 3))

    (record,) = run_chunk(StatelessPolicy(hold, ("ft", "ee")), EnvConfig(), [0], EvalSettings(episodes=1, hole="fixed"))
    assert record.steps == MAX_EPISODE_STEPS == 150 == len(record.ee) - 1 == len(calls)
    assert (record.outcome, record.protective_stop) == ("no_contact", False)


def test_a_non_finite_action_names_its_episode_and_step() -> None:
    """The error names the episode whose action is not finite, not the chunk's first (a lookup by
    position in the chunk, or no check at all, fails)."""
    from pih.envs.peg_in_hole import EnvConfig
    from pih.evaluate import PolicyOutputError

    def nan_in_the_second(obs):
        actions = np.zeros((len(obs["ee"]), 3))
        actions[1, 2] = np.nan
        return actions

    with pytest.raises(PolicyOutputError, match=r"non-finite action \[0.0, 0.0, nan\] in episode 5 at step 1;"):
        run_chunk(StatelessPolicy(nan_in_the_second, ("ft", "ee")), EnvConfig(), [4, 5],
                  EvalSettings(episodes=6, max_steps=2))


def test_summary_line_gives_every_outcomes_percentage() -> None:
    """``summary_line``: episodes, protocol, seed and each outcome's percentage in OUTCOMES order,
    on a constructed record (percentages, not counts)."""
    from pih.evaluate import summarize, summary_line

    outcomes = ["full", "full", "touch", "no_contact"]
    record = {"policy": "eef", "hole": "fixed", "seed": 7, "summary": summarize(outcomes)}
    assert summary_line(record) == ("eef: 4 episodes, hole fixed, seed 7: "
                                    "full 50% partial 0% touch 25% force_abort 0% no_contact 25%")


def test_wrongly_shaped_actions_raise() -> None:
    from pih.envs.peg_in_hole import EnvConfig

    bad = StatelessPolicy(lambda obs: np.zeros((1, 3)), ("ft",))
    with pytest.raises(ValueError, match="expected \\(2, 3\\)"):
        run_chunk(bad, EnvConfig(), [0, 1], EvalSettings(episodes=2, max_steps=2))


def test_invalid_settings_are_pih_errors() -> None:
    from pih.errors import PihError

    for kw, message in (({"episodes": 0}, "episodes must be >= 1, got 0"), ({"batch": 0}, "batch must be >= 1, got 0"),
                        ({"hole": "moon"}, "hole 'moon'; use fixed, random"),
                        ({"max_steps": 0}, "max_steps must be >= 1, got 0")):
        with pytest.raises(PihError, match=f"invalid eval setting: {message}"):
            EvalSettings(**kw)


def test_video_has_the_outside_and_wrist_views(tmp_path: Path) -> None:
    import imageio.v3 as iio

    record = evaluate(ExpertSource(), EvalSettings(episodes=1, hole="fixed", max_steps=3), video_dir=tmp_path)
    (video,) = tmp_path.iterdir()
    assert video.name == f"episode_000_{record['episodes'][0]['outcome']}.{video.suffix[1:]}"
    frames = iio.imread(video, index=None)
    assert frames.shape[0] == 4 and frames.shape[2] == 2 * frames.shape[1]  # outside | wrist, per step
    assert frames[0].std() > 0


def test_cli_writes_one_video_per_episode(tmp_path: Path, capsys) -> None:
    """``pih eval --video``: a file per episode named by its outcome, one frame per observation,
    the outside view beside the wrist view (60x60 scaled 4x): the episode's own first image."""
    import imageio.v3 as iio

    from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
    from pih.evaluate import video_format

    videos, out = tmp_path / "videos", tmp_path / "eval.json"
    assert main(["eval", "--expert", "--episodes", "2", "--hole", "random", "--seed", "5", "--max-steps", "4",
                 "--workers", "1", "--video", str(videos), "--json", str(out), "--no-progress"]) == 0
    assert f"videos in {videos}" in capsys.readouterr().err
    record = json.loads(out.read_text())
    names = sorted(p.name for p in videos.iterdir())
    assert names == [f"episode_{e['episode']:03d}_{e['outcome']}.{video_format()}" for e in record["episodes"]]
    env = PegInHoleEnv(EnvConfig())
    try:
        for episode, name in zip(record["episodes"], names):
            frames = iio.imread(videos / name, index=None)
            assert frames.shape == (episode["steps"] + 1, 240, 480, 3) and frames.dtype == np.uint8
            assert not np.array_equal(frames[0], frames[-1]), "the peg moves"
            obs, _ = env.reset(seed=episode["seed"], options={"hole": "random"})
            wrist = np.repeat(np.repeat(obs["image"], 4, axis=0), 4, axis=1).astype(int)
            assert np.abs(frames[0][:, 240:].astype(int) - wrist).mean() < 4, "the wrist half is the episode's view"
            assert frames[0][:, :240].std() > 10, "the outside view is not blank"
    finally:
        env.close()


# ------------------------------------------------------------------ real checkpoints
def test_checkpoint_eval_is_deterministic_over_workers(checkpoint: Path) -> None:
    settings = EvalSettings(episodes=4, hole="random", seed=0, batch=2, max_steps=12)
    one = evaluate(CheckpointSource(checkpoint), settings, workers=1)
    two = evaluate(CheckpointSource(checkpoint), settings, workers=2)
    assert strip_timing(one) == strip_timing(two)
    assert one["policy"] == "resnet+ft" and one["goal_independent"] is True


def test_cli_writes_the_record_and_a_summary_line(checkpoint: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "eval.json"
    argv = ["eval", "--checkpoint", str(checkpoint), "--episodes", "2", "--seed", "0", "--max-steps", "5",
            "--workers", "1", "--json", str(out), "--no-progress"]
    assert main(argv) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("resnet+ft: 2 episodes, hole random, seed 0: full ") and str(out) in line
    record = json.loads(out.read_text())
    assert record["hole"] == "random" and len(record["episodes"]) == 2  # auto: goal independent -> random
    assert main(argv) == 2  # an existing output is refused
    assert "already exists; use --force" in capsys.readouterr().err


def test_cli_passes_seed_batch_trace_and_the_auto_hole_to_the_evaluation(tmp_path: Path, capsys) -> None:
    """``pih eval --seed --batch --trace failures`` reach the record (episode i resets with
    ``episode_seed(seed, i)``), ``--hole auto`` is fixed for the expert (told the hole: not goal
    independent), and ``--force`` overwrites (an option the CLI drops, or a refusal despite
    ``--force``, fails)."""
    from pih.sim.scene import SceneConfig

    out = tmp_path / "eval.json"
    argv = ["eval", "--expert", "--episodes", "2", "--seed", "5", "--batch", "1", "--max-steps", "3",
            "--trace", "failures", "--workers", "1", "--json", str(out), "--no-progress"]
    assert main(argv) == 0
    record = json.loads(out.read_text())
    assert record["seed"] == 5 and [e["seed"] for e in record["episodes"]] == [episode_seed(5, i) for i in range(2)]
    assert record["hole"] == "fixed" and record["goal_independent"] is False
    assert all(e["hole_position"][:2] == pytest.approx(SceneConfig().train_hole_xy) for e in record["episodes"])
    assert (record["settings"]["batch"], record["settings"]["trace"]) == (1, "failures")
    assert all(e["outcome"] != "full" and len(e["trace"]["tip"]) == e["steps"] + 1 == 4 for e in record["episodes"])
    out.write_text("an earlier record")
    assert main([*argv, "--force"]) == 0
    assert json.loads(out.read_text())["episodes"] == record["episodes"]
    assert capsys.readouterr().out.startswith("expert: 2 episodes, hole fixed, seed 5: full 0% ")


def test_cli_keeps_a_record_another_process_wrote_meanwhile_unless_forced(tmp_path: Path, capsys,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A --json file that appears while the evaluation runs (another pih eval of the same path
    finishing first) is never replaced without --force: one line, exit status 2, that record kept
    as it was and no temporary file left; with --force the new record replaces it."""
    import pih.evaluate as evaluate_mod

    out, real = tmp_path / "eval.json", evaluate_mod.evaluate

    def another_process_finishes_first(*args, **kwargs):
        record = real(*args, **kwargs)
        out.write_text("the other record")
        return record

    monkeypatch.setattr(evaluate_mod, "evaluate", another_process_finishes_first)
    argv = ["eval", "--expert", "--episodes", "1", "--max-steps", "2", "--workers", "1", "--json", str(out),
            "--no-progress"]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "appeared while it was being written" in err, err
    assert out.read_text() == "the other record" and [p.name for p in tmp_path.iterdir()] == ["eval.json"]
    out.unlink()
    assert main([*argv, "--force"]) == 0
    assert json.loads(out.read_text())["policy"] == "expert"


def test_cli_defaults_are_the_ones_its_help_states_and_the_librarys(cli_help: dict) -> None:
    """``pih eval`` without options runs 20 insertions (the paper's), seed 0, lockstep chunks of 10 (results
    depend on it), the env's 150-step limit, no traces, hole auto, as its help says, and these are
    EvalSettings' defaults (catches a default changed on one side only, or a help left behind)."""
    from pih.cli import build_parser
    from pih.envs import MAX_EPISODE_STEPS

    args = build_parser().parse_args(["eval", "--expert"])
    lib = EvalSettings()
    assert (args.episodes, args.seed, args.batch, args.max_steps, args.trace) == \
        (lib.episodes, lib.seed, lib.batch, lib.max_steps, lib.trace) == (20, 0, 10, None, "off")
    assert args.hole == "auto" and "auto (default:" in cli_help["eval"]["hole"]
    assert f"(default {lib.episodes}," in cli_help["eval"]["episodes"]
    assert f"(default {lib.batch};" in cli_help["eval"]["batch"]
    assert f"(default: {MAX_EPISODE_STEPS})" in cli_help["eval"]["max_steps"]
    assert "default off" in cli_help["eval"]["trace"]


def _one_line_error(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_missing_checkpoint_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    err = _one_line_error(["eval", "--checkpoint", str(tmp_path / "nope"), "--no-progress"], capsys)
    assert "does not exist" in err


def test_folder_that_is_not_a_checkpoint_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    (tmp_path / "config.json").write_text("{not json")
    err = _one_line_error(["eval", "--checkpoint", str(tmp_path), "--no-progress"], capsys)
    assert "not valid JSON" in err


def test_checkpoint_not_matching_the_env_is_a_one_line_error(checkpoint: Path, tmp_path: Path, capsys) -> None:
    env = json.loads((checkpoint / "config.json").read_text())["env_config"]
    env["scene"]["image_size"] = 64
    env["scene"]["render_buffer"] = 64
    (tmp_path / "env.json").write_text(json.dumps(env))
    err = _one_line_error(["eval", "--checkpoint", str(checkpoint), "--env-config", str(tmp_path / "env.json"),
                           "--no-progress"], capsys)
    assert "does not match the environment" in err and "'image'" in err and "(60, 60, 3)" in err


def test_checkpoint_with_a_foreign_env_config_is_a_one_line_error(checkpoint: Path, tmp_path: Path, capsys) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(checkpoint, run)
    config = json.loads((run / "config.json").read_text())
    config["env_config"]["warp_drive"] = True
    (run / "config.json").write_text(json.dumps(config))
    err = _one_line_error(["eval", "--checkpoint", str(run), "--no-progress"], capsys)
    assert "warp_drive" in err


def test_cli_evaluates_an_exported_onnx_file(checkpoint: Path, tmp_path: Path, capsys) -> None:
    """``eval --onnx`` rolls out the file and records its controller and the training seed of its
    checkpoint (here a copy whose config says seed 4), as a checkpoint's own record does."""
    import shutil

    from pih.export import export

    run = tmp_path / "seed4"
    shutil.copytree(checkpoint, run)
    config = json.loads((run / "config.json").read_text())
    config["train_config"]["seed"] = 4
    (run / "config.json").write_text(json.dumps(config))
    assert CheckpointSource(run).training_seed() == 4
    onnx = tmp_path / "policy.onnx"
    export(run, onnx)
    out = tmp_path / "onnx.json"
    assert main(["eval", "--onnx", str(onnx), "--episodes", "2", "--max-steps", "4", "--workers", "1",
                 "--json", str(out), "--no-progress"]) == 0
    record = json.loads(out.read_text())
    assert record["policy"] == "resnet+ft" and record["checkpoint"] == str(onnx) and record["training_seed"] == 4
    assert record["summary"]["n"] == 2 and all(1 <= e["steps"] <= 4 for e in record["episodes"])
    capsys.readouterr()
    err = _one_line_error(["eval", "--onnx", str(tmp_path / "missing.onnx"), "--no-progress"], capsys)
    assert "does not exist" in err


# ------------------------------------------------------------------ traces
def _without_traces(record: dict) -> dict:
    out = strip_timing(record)
    out["episodes"] = [{k: v for k, v in e.items() if k != "trace"} for e in out["episodes"]]
    out["settings"] = {k: v for k, v in out["settings"].items() if k != "trace"}
    return out


def test_traces_record_every_step_and_change_no_outcome() -> None:
    traced = _expert(trace="all")
    assert _without_traces(traced) == _without_traces(_expert())
    for episode in traced["episodes"]:
        trace, steps = episode["trace"], episode["steps"]
        assert set(trace) == set(TRACE_COLUMNS)
        for column, values in trace.items():
            assert len(values) == (steps if column in ("commanded", "applied") else steps + 1), column
        tip, ee = np.asarray(trace["tip"]), np.asarray(episode["ee"]) * 1000.0
        np.testing.assert_allclose(tip, ee, atol=2e-3)  # mm; the observation is float32
        hole = np.asarray(episode["hole_position"]) * 1000.0
        np.testing.assert_allclose(trace["lateral_error"], np.hypot(*(tip[:, :2] - hole[:2]).T), atol=1e-3)
        applied, setpoint = np.asarray(trace["applied"]), np.asarray(trace["setpoint"])
        np.testing.assert_allclose(applied, np.diff(setpoint, axis=0), atol=2e-4)
        np.testing.assert_allclose(applied, np.clip(trace["commanded"], -2.0, 2.0), atol=2e-4)  # in reach: the clip
        assert trace["contact"][0] == 0 and max(trace["contact"]) == 1
        assert trace["depth"][-1] >= 12.0  # full insertion, mm


@dataclasses.dataclass(frozen=True)
class _FunctionSource:
    """A :class:`pih.evaluate.PolicySource` of a stateless function of ``ft`` and ``ee``."""

    fn: object

    def describe(self) -> str:
        return "function"

    def name(self) -> str:
        return "function"

    def env_config(self):
        from pih.envs.peg_in_hole import EnvConfig

        return EnvConfig()

    def goal_independent(self) -> bool:
        return False

    def keys(self) -> tuple[str, ...]:
        return ("ft", "ee")

    def load(self):
        return StatelessPolicy(self.fn, keys=("ft", "ee"))


def test_failures_mode_keeps_every_failure_and_the_first_successes() -> None:
    hole = np.array([0.40, 0.0])  # the training location

    def align_or_push(obs) -> np.ndarray:
        """Starts below y = -1 mm push straight down (and fail on the surface); the others align
        in the air, then descend (and insert)."""
        ee = np.asarray(obs["ee"], dtype=float)
        error = hole - ee[:, :2]
        aligned = np.linalg.norm(error, axis=1) < 5e-5
        lateral = np.clip(error, -0.002, 0.002) * ((ee[:, 1] >= -0.001) & ~aligned)[:, None]
        down = np.where((ee[:, 1] < -0.001) | aligned, -0.002, 0.0)
        return np.column_stack([lateral, down])

    settings = EvalSettings(episodes=12, hole="fixed", seed=0, batch=12, max_steps=60, trace="failures")
    record = evaluate(_FunctionSource(align_or_push), settings)
    failed = [e for e in record["episodes"] if e["outcome"] != "full"]
    full = [e for e in record["episodes"] if e["outcome"] == "full"]
    assert len(failed) == 6 and len(full) == 6 > TRACE_SUCCESSES  # what seed 0's 12 starts give
    assert all("trace" in e for e in failed)
    assert [("trace" in e) for e in full] == [i < TRACE_SUCCESSES for i in range(len(full))]
    assert sum("trace" in e for e in full) == 3  # the README: each evaluation keeps its first three full insertions'


def _press_down(obs) -> np.ndarray:
    return np.tile([0.0, 0.0, -0.002], (len(obs["ee"]), 1))


def test_a_protective_stop_is_recorded_with_the_papers_grade_and_counted() -> None:
    """Pressing straight down from a corner of the start square trips the stop on the surface: each
    episode records force_abort, ``protective_stop``, the paper's grade ``touch`` (it never entered),
    depth 0 and a peak force over the limit, and the summary counts the stops (a record that drops
    the flag, grades by our outcome or stores another quantity as depth fails)."""
    from pih.envs.peg_in_hole import EnvConfig

    settings = EvalSettings(episodes=2, hole="fixed", seed=0, batch=2, max_steps=40, peg_offset=(0.015, 0.015))
    record = evaluate(_FunctionSource(_press_down), settings)
    for episode in record["episodes"]:
        grades = (episode["outcome"], episode["paper_outcome"], episode["protective_stop"])
        assert grades == ("force_abort", "touch", True)
        assert episode["steps"] < 40 and episode["depth"] == 0.0
        assert episode["peak_force"] > EnvConfig().outcomes.force_limit
    paper = record["summary"]["paper"]
    assert paper["protective_stop"] == 2 and paper["counts"]["touch"] == 2 and paper["percent"]["touch"] == 100.0


def _descend_by_batch(obs) -> np.ndarray:
    """Down 0.5 mm a step per episode in the lockstep batch: actions that show how episodes were chunked."""
    n = len(obs["ee"])
    return np.tile([0.0, 0.0, -0.0005 * n], (n, 1))


def test_chunks_are_cut_by_batch_never_by_the_worker_count() -> None:
    """4 episodes at ``batch=3`` run as chunks of 3 and 1 for any worker count: 2 workers give the
    record of 1, and the first three episodes descend 3x as far as the last (a pool that cuts its
    chunks by the worker count, 2 + 2, fails)."""
    settings = EvalSettings(episodes=4, hole="fixed", seed=2, batch=3, max_steps=3)
    one = evaluate(_FunctionSource(_descend_by_batch), settings, workers=1)
    two = evaluate(_FunctionSource(_descend_by_batch), settings, workers=2)
    assert strip_timing(two) == strip_timing(one)
    dz = [e["ee"][-1][2] - e["ee"][0][2] for e in one["episodes"]]
    assert dz == pytest.approx([-0.0045] * 3 + [-0.0015], abs=5e-4)


def test_unknown_trace_mode_is_a_pih_error() -> None:
    from pih.errors import PihError

    with pytest.raises(PihError, match="trace 'some'"):
        EvalSettings(trace="some")


# ------------------------------------------------------------------ env reuse within a process
def test_reused_envs_give_the_records_of_fresh_ones() -> None:
    """Evaluation takes its envs from the process's pool: episodes run in envs that already ran
    others (tilted, randomised, with the sensor chain) record exactly what fresh envs record."""
    from pih.envs.conditions import env_config_for
    from pih.envs.pool import PROCESS_POOL

    config = dataclasses.replace(env_config_for("tilt"), domain_randomization=True)
    config = dataclasses.replace(config, ft_realism=env_config_for("noise").ft_realism)
    settings = EvalSettings(episodes=2, hole="random", seed=5, batch=2, max_steps=40, trace="all")
    PROCESS_POOL.clear()
    fresh = evaluate(ExpertSource(), settings, env_config=config)
    built = list(PROCESS_POOL._idle)
    assert len(built) == 2, "the chunk's envs wait in the pool"
    evaluate(ExpertSource(), dataclasses.replace(settings, seed=6, hole="fixed"), env_config=config)
    assert sorted(map(id, PROCESS_POOL._idle)) == sorted(map(id, built)), "the second chunk reused them"
    again = evaluate(ExpertSource(), settings, env_config=config)
    assert strip_timing(again) == strip_timing(fresh)
    evaluate(ExpertSource(), dataclasses.replace(settings, episodes=1))  # another configuration
    assert not set(map(id, PROCESS_POOL._idle)) & set(map(id, built)), "the other configuration's envs were closed"
    PROCESS_POOL.clear()


class _FakeEnv:
    def __init__(self) -> None:
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_env_pool_reuses_one_configuration_and_closes_the_rest() -> None:
    from pih.envs.conditions import env_config_for
    from pih.envs.pool import EnvPool

    pool, a, b = EnvPool(), env_config_for("ideal"), env_config_for("tilt")
    first = pool.take(a, None, 3, _FakeEnv)
    pool.give(a, None, first)
    again = pool.take(a, None, 4, _FakeEnv)
    assert len(again) == 4 and len(set(map(id, again)) & set(map(id, first))) == 3 and len(pool) == 0
    pool.give(a, None, again)
    assert pool.take(a, "rgb_array", 1, _FakeEnv)[0] not in again, "a video env is another configuration"
    assert all(env.closed for env in again), "taking another configuration closed the idle envs"
    late = [_FakeEnv()]
    pool.give(b, None, late)
    assert late[0].closed and len(pool) == 0, "envs of a configuration the pool moved on from are closed"


@dataclasses.dataclass(frozen=True)
class _ImageSource(_FunctionSource):
    """A :class:`_FunctionSource` whose policy reads the wrist image too: its envs render."""

    def keys(self) -> tuple[str, ...]:
        return ("image", "ft", "ee")

    def load(self):
        return StatelessPolicy(self.fn, keys=self.keys())


def test_an_evaluation_in_another_thread_records_what_the_main_thread_does() -> None:
    """An env that rendered holds an OpenGL context EGL refuses to any other thread: an evaluation
    run in a worker thread after one in the main thread gets envs of its own (it was handed the
    main thread's idle envs and raised EGL_BAD_ACCESS) and records the same episodes."""
    from concurrent.futures import ThreadPoolExecutor

    settings = EvalSettings(episodes=2, hole="fixed", seed=2, batch=2, max_steps=3)
    here = evaluate(_ImageSource(_press_down), settings)
    with ThreadPoolExecutor(1) as pool:
        there = pool.submit(evaluate, _ImageSource(_press_down), settings).result()
    assert strip_timing(there) == strip_timing(here)


def test_settings_take_numpy_integers_and_refuse_other_types() -> None:
    """A numpy integer (``for seed in np.arange(3)``) becomes a plain int, so the record's JSON can be
    written; a fractional episode count, a string or a bool is refused at once, not deep in the loop."""
    from pih.errors import PihError

    s = EvalSettings(episodes=np.int64(3), seed=np.int32(2), batch=np.int64(2), max_steps=np.int16(5))
    assert [type(v) for v in (s.episodes, s.seed, s.batch, s.max_steps)] == [int] * 4
    assert json.loads(json.dumps(s.to_dict()))["seed"] == 2
    for name, value in (("episodes", 2.5), ("seed", "1"), ("batch", True), ("max_steps", 3.0)):
        with pytest.raises(PihError, match=f"invalid eval setting: {name} must be an integer"):
            EvalSettings(**{name: value})


# ------------------------------------------------------------------ worker processes
_LONG_EVALUATION = """
from pih.evaluate import EvalSettings, ExpertSource, evaluate
evaluate(ExpertSource(), EvalSettings(episodes=400, hole="fixed", seed=0, batch=2, max_steps=150), workers=2)
"""


def _children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
        except (OSError, IndexError, ValueError):
            pass
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_evaluation_workers_exit_when_the_evaluating_process_is_killed() -> None:
    """A ``pih eval --workers 2`` killed by SIGTERM leaves no worker behind: its workers (about
    1 GB each with a checkpoint loaded) waited on their queue forever as orphans."""
    import os
    import signal
    import subprocess
    import sys
    import time

    parent = subprocess.Popen([sys.executable, "-c", _LONG_EVALUATION], env=os.environ.copy())
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(workers) < 2 and time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.2)
            workers = [p for p in _children(parent.pid)
                       if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
        assert len(workers) == 2, "the evaluation started its two workers"
        time.sleep(1.0)  # past the workers' initialiser
        parent.send_signal(signal.SIGTERM)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while (alive := [p for p in workers if Path(f"/proc/{p}").exists()]) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not alive, "the workers outlived the killed evaluation"
    finally:
        parent.kill()
        for pid in workers:
            if Path(f"/proc/{pid}").exists():
                os.kill(pid, signal.SIGKILL)
