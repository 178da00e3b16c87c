"""Issue 6, section 3, walked as one table: every kind of bad input through the CLI gets one line
on stderr naming the problem, exit status 2, no traceback, and nothing written or changed.

Each case builds its input in a fresh folder (which also holds this test's cache, via
``PIH_CACHE_DIR``), snapshots every path and file hash under it and under the shared inputs (the
dataset and the trained checkpoint), runs the command, and compares. Cases that need a process of
their own (no OpenGL backend: the backend is chosen at import) run ``python -m pih.cli``; the rest
call :func:`pih.cli.main` in this process. Bad actions are not CLI input: the environment itself
must refuse them without integrating anything, and ``pih eval`` must turn a policy's NaN output
into the same kind of one-line error.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import mujoco
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from pih.cli import main
from test_demos import make_bad

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demos(real_demos: Path) -> Path:
    """The session's real expert demonstrations (tests/conftest.py); every bad file derives from it."""
    return real_demos


@pytest.fixture(scope="module")
def checkpoint(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ``resnet+ft`` run (image and F/T, goal independent) trained at 60x60."""
    from pih.train import TrainConfig, train

    out = tmp_path_factory.mktemp("bad-input-run") / "run"
    return train(TrainConfig(data=demos, controller="resnet+ft", out=out, encoder_weights="random", epochs=1,
                             batch_size=64), progress=False)


@dataclass(frozen=True)
class Inputs:
    tmp: Path
    demos: Path
    checkpoint: Path


def _env_config(inputs: Inputs, name: str, scene: dict | None = None, **env: object) -> str:
    """An env-config JSON file: the checkpoint's with ``scene`` and top-level ``env`` changes."""
    config = json.loads((inputs.checkpoint / "config.json").read_text())["env_config"]
    config["scene"].update(scene or {})
    config.update(env)
    path = inputs.tmp / name
    path.write_text(json.dumps(config))
    return str(path)


def _nan_checkpoint(inputs: Inputs) -> str:
    """A copy of the checkpoint whose head bias is NaN (what a diverged training leaves)."""
    run = inputs.tmp / "nan-run"
    shutil.copytree(inputs.checkpoint, run)
    weights = load_file(str(run / "model.safetensors"))
    bias = next(k for k in weights if k.startswith("net.head") and k.endswith("bias"))
    weights[bias] = torch.full_like(weights[bias], float("nan"))
    save_file(weights, str(run / "model.safetensors"))
    return str(run)


def _nan_forces(inputs: Inputs) -> str:
    """A copy of the dataset with one F/T reading of a training demo NaN (a failed sensor read recorded)."""
    import h5py

    path = inputs.tmp / "nan-forces.hdf5"
    shutil.copyfile(inputs.demos, path)
    with h5py.File(path, "a") as f:
        demo = f["mask/train"][0].decode()
        f[f"data/{demo}/obs/ft"][3, 2] = np.nan
    return str(path)


def _train(data: str, *extra: str, controller: str = "resnet+ft") -> Callable[[Inputs], list[str]]:
    return lambda i: ["train", "--data", data.format(i=i), "--controller", controller, "--out", str(i.tmp / "run"),
                      "--encoder-weights", "random", "--epochs", "1", "--quiet", *extra]


def _bad_data(kind: str) -> Callable[[Inputs], list[str]]:
    return lambda i: _train(str(make_bad(kind, i.demos, i.tmp)))(i)


def _eval(*extra: str, run: Callable[[Inputs], str] = lambda i: str(i.checkpoint),
          workers: int = 1) -> Callable[[Inputs], list[str]]:
    return lambda i: ["eval", "--checkpoint", run(i), "--episodes", "2", "--batch", "1", "--max-steps", "3",
                      "--workers", str(workers), "--json", str(i.tmp / "eval.json"), "--no-progress", *extra]


def _eval_in(name: str, scene: dict | None = None, **env: object) -> Callable[[Inputs], list[str]]:
    return lambda i: _eval("--env-config", _env_config(i, name, scene, **env))(i)


def _file(inputs: Inputs, name: str, text: str) -> str:
    path = inputs.tmp / name
    path.write_text(text)
    return str(path)


def _folder(inputs: Inputs, name: str) -> str:
    path = inputs.tmp / name
    path.mkdir()
    return str(path)


def _fifo(inputs: Inputs, name: str) -> str:
    path = inputs.tmp / name
    os.mkfifo(path)
    return str(path)


def _loop(inputs: Inputs, name: str) -> str:
    """A symbolic link to itself (ELOOP)."""
    path = inputs.tmp / name
    path.symlink_to(name)
    return str(path)


def _dagger(*extra: str) -> Callable[[Inputs], list[str]]:
    return lambda i: ["dagger", "--data", str(i.demos), "--controller", "eef", "--epochs", "1", "--rounds", "1",
                      "--episodes", "1", "--workers", "1", "--quiet", "--out", str(i.tmp / "dag"), *extra]


NO_GL = {"MUJOCO_GL": "no-such-backend"}

# id: (argv builder, text the one line must contain, environment of a subprocess or None: in process)
CASES: dict[str, tuple[Callable[[Inputs], list[str]], str, dict | None]] = {
    # datasets
    "dataset-missing": (_train("{i.tmp}/nowhere.hdf5"), "does not exist", None),
    "dataset-not-hdf5": (_bad_data("not_hdf5"), "not an HDF5 file", None),
    "dataset-truncated": (_bad_data("truncated"), "truncated", None),
    "dataset-other-format-version": (_bad_data("wrong_version"), "format_version 2", None),
    "dataset-missing-key": (_bad_data("missing_key"), "misses key data/demo_1/obs/ft", None),
    "dataset-not-pih": (_bad_data("non_pih"), "not a pih demonstration file", None),
    # it said "training diverged ... rerun with a lower --lr" (a review of bad reads, 2026-12-18)
    "dataset-with-a-nan-force": (lambda i: _train(_nan_forces(i))(i), "obs/ft holds NaN or infinite values", None),
    # checkpoints
    "checkpoint-missing-eval": (lambda i: ["eval", "--checkpoint", str(i.tmp / "nope"), "--no-progress"],
                                "does not exist", None),
    "checkpoint-is-a-file-eval": (lambda i: ["eval", "--checkpoint", _file(i, "run.txt", "x"), "--no-progress"],
                                  "run.txt is a file; pass a run folder written by `pih train`", None),
    "onnx-is-a-folder-eval": (lambda i: ["eval", "--onnx", _folder(i, "policies"), "--no-progress"],
                              "policies is a folder; pass the .onnx file written by `pih export`", None),
    "closed-loop-with-fp32-export": (lambda i: ["export", "--checkpoint", str(i.checkpoint), "--out",
                                                str(i.tmp / "policy.onnx"), "--closed-loop", "10"],
                                     "--closed-loop checks an int8 file against fp32", None),
    "calibration-with-fp32-export": (lambda i: ["export", "--checkpoint", str(i.checkpoint), "--out",
                                                str(i.tmp / "policy.onnx"), "--calibration-data", str(i.demos)],
                                     "--calibration-data calibrates an int8 export", None),
    "checkpoint-missing-export": (lambda i: ["export", "--checkpoint", str(i.tmp / "nope"), "--out",
                                             str(i.tmp / "policy.onnx")], "does not exist", None),
    "checkpoint-missing-eef": (_train("{i.demos}", "--horizon", "2", "--eef", "{nope}"),
                               "--eef {nope} does not exist; train the rollout model first", None),
    "checkpoint-obs-space-differs": (_eval_in("blind.json", observe_image=False),
                                     "does not match the environment: observation 'image'", None),
    "checkpoint-60x60-in-64x64-env": (_eval_in("env64.json", {"image_size": 64, "render_buffer": 64}),
                                      "is (60, 60, 3) for the checkpoint but (64, 64, 3) in the env", None),
    "checkpoint-gives-nan-actions": (_eval(run=_nan_checkpoint), "non-finite action [nan, nan, nan] in episode 0",
                                     None),
    "checkpoint-gives-nan-actions-in-workers": (_eval(run=_nan_checkpoint, workers=2), "non-finite action", None),
    "checkpoint-gives-nan-actions-export": (lambda i: ["export", "--checkpoint", _nan_checkpoint(i), "--out",
                                                       str(i.tmp / "policy.onnx")], "gives non-finite actions", None),
    "env-config-missing": (lambda i: _eval("--env-config", str(i.tmp / "nowhere.json"))(i),
                           "nowhere.json does not exist", None),
    "env-config-not-an-object": (lambda i: _eval("--env-config", _file(i, "env.json", "[60, 60]"))(i),
                                 "env.json is not an EnvConfig JSON object", None),
    # names
    "unknown-controller": (_train("{i.demos}", controller="resnet+foo"), "unknown controller 'resnet+foo'", None),
    "unknown-preset": (lambda i: ["reproduce", "--preset", "huge", "--out", str(i.tmp / "study"), "--no-progress"],
                       "unknown preset 'huge'", None),
    "unknown-conditions-collect": (lambda i: ["collect", "--episodes", "2", "--workers", "1", "--conditions", "foggy",
                                              "--out", str(i.tmp / "d.hdf5"), "--no-progress"],
                                   "unknown conditions 'foggy'; choose one of: ideal, noise, visual, tilt, arm6, real", None),
    "unknown-conditions-eval": (lambda i: ["eval", "--checkpoint", str(i.checkpoint), "--conditions", "foggy",
                                           "--no-progress"], "unknown conditions 'foggy'", None),
    # settings
    "negative-clearance": (_eval_in("negative.json", {"clearance": -0.0007}),
                           "negative.json: invalid scene setting: clearance must be positive", None),
    "zero-episodes-collect": (lambda i: ["collect", "--episodes", "0", "--out", str(i.tmp / "d.hdf5"), "--workers",
                                         "1", "--no-progress"], "episodes must be a positive integer", None),
    "zero-episodes-eval": (lambda i: ["eval", "--expert", "--episodes", "0", "--json", str(i.tmp / "e.json"),
                                      "--no-progress"], "episodes must be >= 1", None),
    "zero-episodes-reproduce": (lambda i: ["reproduce", "--preset", "smoke", "--episodes", "0", "--out",
                                           str(i.tmp / "study"), "--no-progress"], "episodes must be >= 1", None),
    "zero-epochs-reproduce": (lambda i: ["reproduce", "--preset", "smoke", "--epochs", "0", "--out",
                                         str(i.tmp / "study"), "--no-progress"], "epochs must be >= 1", None),
    "zero-seeds-reproduce": (lambda i: ["reproduce", "--preset", "smoke", "--seeds", "0", "--out",
                                        str(i.tmp / "study"), "--no-progress"], "seeds must be >= 1", None),
    "zero-workers-reproduce": (lambda i: ["reproduce", "--preset", "smoke", "--workers", "0", "--out",
                                          str(i.tmp / "study"), "--no-progress"],
                               "--workers must be >= 1, got 0", None),
    "zero-workers-eval": (_eval(workers=0), "--workers must be >= 1, got 0", None),
    "unknown-hole-eval": (_eval("--hole", "diagonal"), "unknown --hole 'diagonal'; use fixed, random or auto", None),
    "zero-threads-train": (_train("{i.demos}", "--threads", "0"), "--threads must be >= 1", None),
    "compare-out-is-a-folder": (lambda i: ["compare", str(i.tmp / "a"), str(i.tmp / "b"), "--out", str(i.tmp)],
                                "is a folder; give a file name", None),
    "horizon-0": (_train("{i.demos}", "--horizon", "0"), "horizon must be >= 1", None),
    "augment-unknown": (_train("{i.demos}", "--augment", "crop"), "augment must be one of none, shift, not 'crop'",
                        None),
    "augment-copies-0": (_train("{i.demos}", "--augment", "shift", "--augment-copies", "0"),
                         "augment copies must be >= 1, not 0", None),
    "augment-pad-negative": (_train("{i.demos}", "--augment", "shift", "--augment-pad", "-1"),
                             "augment pad must be 1 to 30 pixels, not -1", None),
    "augment-pad-31": (_train("{i.demos}", "--augment", "shift", "--augment-pad", "31"),
                       "augment pad must be 1 to 30 pixels, not 31", None),
    "augment-without-an-image": (_train("{i.demos}", "--augment", "shift", controller="eef"),
                                 "augment shift acts on the image, and eef reads none", None),
    "finetune-without-an-image": (_train("{i.demos}", "--finetune", controller="eef"),
                                  "finetune acts on the image, and eef reads none", None),
    "chunk-0": (_train("{i.demos}", "--chunk", "0"), "chunk must be >= 1", None),
    "chunk-exec-without-chunk": (_train("{i.demos}", "--chunk-exec", "receding"),
                                 "chunk exec and chunk decay need chunk > 1", None),
    "chunk-decay-with-receding": (_train("{i.demos}", "--chunk", "3", "--chunk-exec", "receding", "--chunk-decay", "1"),
                                  "receding horizon takes none", None),
    "augment-pad-without-augment": (_train("{i.demos}", "--augment-pad", "8"),
                                    "--augment-copies and --augment-pad need --augment shift", None),
    "chunk-with-horizon-2": (_train("{i.demos}", "--horizon", "2", "--chunk", "3"),
                             "chunk 3 with horizon 2 is refused: a chunked head predicts its own window", None),
    "out-is-a-file-train": (lambda i: _train("{i.demos}", "--out", _file(i, "run", "keep me"))(i),
                            "is a file, not a folder", None),
    "unknown-encoder-weights": (_train("{i.demos}", "--encoder-weights", "simm"),
                                "--encoder-weights 'simm': no such file; use one of sim, ssl, imagenet, random", None),
    "out-is-a-folder-export": (lambda i: ["export", "--checkpoint", str(i.checkpoint), "--out", _folder(i, "onnx")],
                               "is a folder; give the path of the .onnx file to write", None),
    "beta-decay-above-1-dagger": (_dagger("--beta-decay", "1.5"), "beta decay must be in [0, 1]", None),
    # these once ended in a traceback and exit status 1 (a CLI review, 2026-12-18)
    "negative-seed-eval": (_eval("--seed", "-1"), "seed must be >= 0, got -1", None),
    "json-is-a-folder-eval": (lambda i: _eval("--json", _folder(i, "records"), "--force")(i),
                              "records is a folder; give a file name", None),
    "video-is-a-file-eval": (lambda i: _eval("--video", _file(i, "not-a-folder", "x"))(i),
                             "not-a-folder is a file, not a folder", None),
    "encoder-store-is-a-file-train": (lambda i: _train("{i.demos}", "--encoder-store",
                                                       _file(i, "not-a-folder", "x"))(i),
                                      "not-a-folder is a file, not a folder", None),
    "negative-seed-train": (_train("{i.demos}", "--seed", "-1", controller="eef"), "seed must be >= 0, got -1", None),
    "infinite-lr-train": (_train("{i.demos}", "--lr", "inf", controller="eef"),
                          "learning rate must be a finite number > 0", None),
    "out-is-a-file-dagger": (lambda i: _dagger("--out", _file(i, "not-a-folder", "x"))(i),
                             "not-a-folder is a file, not a folder", None),
    "negative-workers-dagger": (_dagger("--workers", "-1"), "--workers must be >= 1, got -1", None),
    "zero-workers-dagger": (_dagger("--workers", "0"), "--workers must be >= 1, got 0", None),
    "negative-rollout-seed-dagger": (_dagger("--rollout-seed", "-1"), "rollout seed must be >= 0, got -1", None),
    "out-is-a-file-sweep": (lambda i: ["sweep", "--conditions", "ideal,noise", "--preset", "smoke", "--no-progress",
                                       "--out", _file(i, "not-a-folder", "x")], "not-a-folder is a file, not a folder",
                            None),
    "out-below-a-file-export-dataset": (lambda i: ["export-dataset", "--data", str(i.demos), "--format", "lerobot",
                                                   "--out", _file(i, "not-a-folder", "x") + "/ds", "--no-progress"],
                                        "not-a-folder is a file, not a folder", None),
    "out-below-a-file-export": (lambda i: ["export", "--checkpoint", str(i.checkpoint), "--out",
                                           _file(i, "not-a-folder", "x") + "/policy.onnx"],
                                "not-a-folder is a file, not a folder", None),
    # what the operating system refuses (an OS review, 2026-12-18): these ended in a traceback, or
    # (a pipe or a device under --json --force or compare --out) were replaced by a regular file
    "json-is-a-fifo-eval": (lambda i: _eval("--json", _fifo(i, "pipe"), "--force")(i),
                            "pipe exists and is not a regular file", None),
    "out-is-a-fifo-compare": (lambda i: ["compare", str(i.tmp / "a.json"), str(i.tmp / "b.json"), "--out",
                                         _fifo(i, "pipe")], "pipe exists and is not a regular file", None),
    "out-name-too-long-train": (lambda i: _train("{i.demos}", "--out", str(i.tmp / ("r" * 300)))(i),
                                "File name too long; use a shorter name", None),
    "json-name-too-long-eval": (lambda i: _eval("--json", str(i.tmp / ("e" * 300 + ".json")))(i),
                                "File name too long; use a shorter name", None),
    "out-below-a-symlink-loop-dagger": (lambda i: _dagger("--out", _loop(i, "loop") + "/dag")(i),
                                        "loop is a symbolic link that leads nowhere (or loops)", None),
    "out-is-a-symlink-loop-reproduce": (lambda i: ["reproduce", "--preset", "smoke", "--out", _loop(i, "loop"),
                                                   "--no-progress"],
                                        "loop is a symbolic link that leads nowhere (or loops)", None),
    "dataset-is-a-symlink-loop": (lambda i: _train(_loop(i, "loop.hdf5"))(i), "loop.hdf5 does not exist", None),
    # no working OpenGL backend (a process of its own: the backend is chosen when pih is imported)
    "no-opengl-collect": (lambda i: ["collect", "--episodes", "2", "--workers", "1", "--out", str(i.tmp / "d.hdf5"),
                                     "--no-progress"], "no working OpenGL backend", NO_GL),
    "no-opengl-eval": (_eval(), "no working OpenGL backend", NO_GL),
}


def snapshot(*roots: Path) -> dict[str, str]:
    """Every path under ``roots`` -> the SHA-256 of its bytes (``dir`` for folders, the file type of
    anything else: a pipe, a symbolic link that leads nowhere)."""
    out = {}
    for root in roots:
        for path in sorted(root.rglob("*")):
            out[str(path)] = ("dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
                              if path.is_file() else oct(stat.S_IFMT(path.lstat().st_mode)))
    return out


def _run(argv: list[str], env: dict | None, capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    if env is None:
        capsys.readouterr()
        status = main(argv)
        captured = capsys.readouterr()
        return status, captured.out, captured.err
    environ = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")} | env
    proc = subprocess.run([sys.executable, "-m", "pih.cli", *argv], env=environ, capture_output=True, text=True,
                          timeout=300)
    return proc.returncode, proc.stdout, proc.stderr


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_exit_2_and_changes_nothing(case: str, demos: Path, checkpoint: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture) -> None:
    build, message, env = CASES[case]
    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path / "cache"))
    inputs = Inputs(tmp_path, demos, checkpoint)
    argv = [a.replace("{nope}", str(tmp_path / "nope")) for a in build(inputs)]
    message = message.replace("{nope}", str(tmp_path / "nope"))
    before = snapshot(tmp_path, demos.parent, checkpoint)
    status, out, err = _run(argv, env, capsys)
    assert status == 2, (out, err)
    assert err.count("\n") == 1 and err.endswith("\n"), f"not exactly one line on stderr: {err!r}"
    assert err.startswith(f"pih {argv[0]}: error: ") and message in err, err
    assert "Traceback" not in out + err
    assert snapshot(tmp_path, demos.parent, checkpoint) == before, "something was written or changed"


def test_a_cache_folder_that_is_a_file_is_one_line(demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture) -> None:
    """PIH_CACHE_DIR naming a file is one line naming it (not a traceback from mkdir), the file untouched."""
    cache = tmp_path / "cache"
    cache.write_text("keep me")
    monkeypatch.setenv("PIH_CACHE_DIR", str(cache))
    argv = _train(str(demos), controller="resnet")(Inputs(tmp_path, demos, Path("unused")))  # resnet caches features
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "PIH_CACHE_DIR" in err and f"{cache} is a file, not a folder" in err, err
    assert cache.read_text() == "keep me"


def test_a_full_disk_under_a_weights_file_is_one_line_naming_it(demos: Path, tmp_path: Path) -> None:
    """The safetensors files (a training's state and model, features, encoders) are written by
    Python: a full disk (here a 16 KiB file-size limit, EFBIG) is one line naming the weights file,
    exit status 2, not safetensors' own error without errno or path."""
    import resource

    out = tmp_path / "run"
    argv = _train(str(demos), controller="eef")(Inputs(tmp_path, demos, Path("unused")))
    env = dict(os.environ, PIH_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-m", "pih.cli", *argv], env=env, capture_output=True, text=True,
                          timeout=300, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (16384, 16384)))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert f"{out}/state.safetensors: File too large" in proc.stderr, proc.stderr
    assert not list(out.glob(".tmp-*")), "the refused write leaves no temporary file"


def test_a_full_disk_is_one_line_and_keeps_the_previous_file(demos: Path, tmp_path: Path) -> None:
    """A write the file system refuses (here a 1 KiB file-size limit: EFBIG, as ENOSPC on a full disk)
    is one line naming the file, exit status 2, and the file an earlier run wrote is still there, intact."""
    import resource

    old = tmp_path / "eval.json"
    old.write_text('{"earlier": "record"}')
    argv = ["eval", "--expert", "--episodes", "2", "--max-steps", "3", "--batch", "1", "--workers", "1",
            "--json", str(old), "--force", "--no-progress"]
    env = dict(os.environ, PIH_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-m", "pih.cli", *argv], env=env, capture_output=True, text=True,
                          timeout=300, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024)))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and f"{old}: File too large" in proc.stderr, proc.stderr
    assert old.read_text() == '{"earlier": "record"}'
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "cache") == ["eval.json"]  # no temporary left


@pytest.mark.parametrize("argv, message", [
    (["dagger", "--data", "d.hdf5", "--out", "dag", "--hole", "bad"], "argument --hole: invalid choice: 'bad'"),
    (["train", "--data", "d.hdf5", "--out", "run", "--epochs", "two"], "argument --epochs: invalid int value: 'two'"),
    (["eval", "--episodes", "2"], "one of the arguments --checkpoint --onnx --expert is required"),
    (["collect", "--episdoes", "2"], "unrecognized arguments: --episdoes 2"),
    (["colect"], "argument COMMAND: invalid choice: 'colect'"),
], ids=["choice", "not-an-int", "missing-required", "unknown-flag", "unknown-command"])
def test_a_flag_argparse_refuses_is_one_line_and_exit_2(argv: list[str], message: str, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture) -> None:
    """What argparse itself refuses has the shape of every other bad input: one line naming the flag
    and pointing to --help, exit status 2, nothing written (not argparse's usage block first)."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2
    assert err.count("\n") == 1 and message in err and err.rstrip().endswith("--help)"), err
    assert not any(tmp_path.iterdir())


def test_debug_shows_the_traceback(demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    inputs = Inputs(tmp_path, demos, Path("unused"))
    argv = CASES["dataset-not-hdf5"][0](inputs)
    assert main(["--debug", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and "PihError" in err
    assert err.splitlines()[-1].startswith("pih train: error: ") and "not an HDF5 file" in err.splitlines()[-1]


# ------------------------------------------------------------------ actions given to the environment
def _full_state(env) -> tuple:
    """Everything a step could change: MuJoCo's integration state (time, qpos, qvel, act, ctrl,
    applied forces, mocap, warm start), the filtered wrench, the episode progress, the RNG."""
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(env.model, spec))
    mujoco.mj_getState(env.model, env.data, state, spec)
    return state, env._wrench.copy(), env.progress, json.dumps(env.np_random.bit_generator.state, default=str)


@pytest.mark.parametrize("action", [
    [float("nan"), 0.0, 0.0], [0.0, float("inf"), 0.0], [0.0, 0.0, -float("inf")],
    np.full(3, np.nan, np.float32), [0.001, 0.0], [0.0] * 4, [[0.0, 0.0, 0.0]], 0.001, None, "down",
], ids=["nan", "inf", "-inf", "nan-float32", "short", "long", "2d", "scalar", "none", "string"])
def test_bad_actions_raise_and_integrate_nothing(action: object) -> None:
    from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv

    env = PegInHoleEnv(EnvConfig(observe_image=False))
    env.reset(seed=0)
    env.step(np.array([0.0, 0.0, -0.002], np.float32))
    before = _full_state(env)
    with pytest.raises(ValueError, match="action"):
        env.step(action)
    after = _full_state(env)
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])
    assert before[2:] == after[2:]
    env.close()
