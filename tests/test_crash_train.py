"""``pih train`` killed with SIGKILL at several points, then rerun with ``--resume``.

Each case starts ``pih train`` in a subprocess (its own process group, like a shell job) and kills
it at one point of the run: in the feature extraction, once the features are computed but before
they are cached (an external SIGKILL of the process group, as a user's ``kill -9`` gives), or, for
points too short to hit from outside, by the process itself at that exact line (``os.kill(os.getpid(), SIGKILL)``: the
same abrupt death, no handler or ``finally`` runs). The rerun with ``--resume`` happens in this
process, so it can count what it recomputes. Every case must finish with the weights (tensors,
not file bytes), summary and metrics of an uninterrupted run, train only the epochs that had no
checkpoint, and compute the image features only when none were cached.
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import pih.train as train_mod
from pih.cli import main
from pih.data import features

EPOCHS = 6
CONTROLLER = "resnet+ft"

CHILD = r"""
import fnmatch, os, signal, sys, time
from pathlib import Path

import pih.io
import pih.train as train
from pih.cli import main
from pih.data import features

point = os.environ["PIH_TEST_KILL_AT"]


def die():
    os.kill(os.getpid(), signal.SIGKILL)


def wait_for_the_kill():
    Path(os.environ["PIH_TEST_MARKER"]).write_text("computing image features")
    time.sleep(600)


if point == "features":  # the parent kills the process group once the features are computed, not yet cached
    compute = features.compute_image_features

    def computing(*args, **kwargs):
        result = compute(*args, **kwargs)
        wait_for_the_kill()
        return result

    features.compute_image_features = computing
elif point.startswith("epoch:"):  # right after the checkpoint (state + metrics) of epoch N
    n, done, checkpoint = int(point.split(":")[1]), [], train._checkpoint_epoch

    def checkpoint_then_die(*args):
        checkpoint(*args)
        done.append(1)
        if len(done) == n:
            die()

    train._checkpoint_epoch = checkpoint_then_die
elif point.startswith("write:"):  # write:PATTERN:N:before|after - the Nth atomic write of a matching file
    _, pattern, n, when = point.split(":")
    seen, replace = [], os.replace

    def replace_or_die(src, dst, *args, **kwargs):
        hit = fnmatch.fnmatch(str(dst), pattern)
        if hit:
            seen.append(1)
        last = hit and len(seen) == int(n)
        if last and when == "before":  # the temporary file is complete, the target not yet renamed
            die()
        result = replace(src, dst, *args, **kwargs)
        if last:
            die()
        return result

    pih.io.os.replace = replace_or_die
else:
    raise SystemExit(f"unknown kill point {point}")
sys.exit(main(sys.argv[1:]))
"""

# id: (kill point, epochs in the checkpoint (state.safetensors) when killed, rows in metrics.csv then,
#      whether the feature cache is complete then)
CASES = {
    "features-computed-not-yet-cached": ("features", 0, 0, False),
    "feature-cache-write-before-rename": ("write:*/features/*.safetensors:1:before", 0, 0, False),
    "after-epoch-2-checkpoint": ("epoch:2", 2, 2, True),
    "state-of-epoch-3-renamed-metrics-not-yet": ("write:*/state.safetensors:3:after", 3, 2, True),
    "state-write-of-epoch-4-before-rename": ("write:*/state.safetensors:4:before", 3, 3, True),
    "after-model-written-before-summary": ("write:*/model.safetensors:1:after", EPOCHS, EPOCHS, True),
    "after-summary-before-state-removed": ("write:*/summary.json:1:after", EPOCHS, EPOCHS, True),
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _argv(demos: Path, out: Path) -> list[str]:
    return ["train", "--data", str(demos), "--controller", CONTROLLER, "--out", str(out), "--encoder-weights",
            "random", "--epochs", str(EPOCHS), "--batch-size", "32", "--patience", "50", "--quiet"]


@pytest.fixture(scope="module")
def demos(real_demos: Path) -> Path:
    """The session's real expert demonstrations (tests/conftest.py)."""
    return real_demos


@pytest.fixture(scope="module")
def reference(demos: Path, one_torch_thread: None, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The uninterrupted run (in this process, a fresh cache)."""
    root = tmp_path_factory.mktemp("reference")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PIH_CACHE_DIR", str(root / "cache"))
        assert main(_argv(demos, root / "run")) == 0
    return root / "run"


def _metrics(run: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO((run / "metrics.csv").read_text())))


def _without_seconds(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def _cache_files(cache: Path) -> dict[str, int]:
    """Feature cache entries and temporary files by name (the entries' lock files left out)."""
    folder = cache / "features"
    files = sorted(p for p in folder.iterdir() if not p.name.endswith(".lock")) if folder.is_dir() else []
    return {p.name: p.stat().st_mtime_ns for p in files}


def _state_epoch(run: Path) -> int:
    """Epochs recorded in the run's checkpoint (0 without one)."""
    from safetensors import safe_open

    if not (run / "state.safetensors").is_file():
        return 0
    with safe_open(str(run / "state.safetensors"), framework="pt") as f:
        return int(json.loads(f.metadata()["loop"])["epoch"])


def _kill(argv: list[str], point: str, tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    env = {**os.environ, "PIH_TEST_KILL_AT": point, "PIH_TEST_MARKER": str(marker)}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, *argv], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        if point == "features":
            deadline = time.monotonic() + 120
            while not marker.exists() and time.monotonic() < deadline:
                assert proc.poll() is None, f"train ended before it could be killed: {proc.stderr.read()}"
                time.sleep(0.005)
            assert marker.exists(), "train never reached the feature extraction"
            os.killpg(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=120) == -signal.SIGKILL, proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stderr.close()


@pytest.mark.parametrize("case", list(CASES))
def test_sigkill_then_resume_equals_an_uninterrupted_run_and_recomputes_nothing_finished(
        case: str, demos: Path, reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    point, checkpointed, logged, cached = CASES[case]
    cache, out = tmp_path / "cache", tmp_path / "run"
    monkeypatch.setenv("PIH_CACHE_DIR", str(cache))
    argv = _argv(demos, out)
    _kill(argv, point, tmp_path)

    # what the killed run left
    assert (out / "config.json").is_file(), "config.json is written before any training"
    rows_before = _metrics(out) if (out / "metrics.csv").is_file() else []
    assert len(rows_before) == logged
    assert _state_epoch(out) == checkpointed
    cache_before = {n: t for n, t in _cache_files(cache).items() if not n.startswith(".tmp-")}
    assert len(cache_before) == (1 if cached else 0)
    assert (out / "summary.json").is_file() == case.startswith("after-summary")

    # the rerun, counting what it computes
    calls = {"features": 0, "epochs": 0}
    compute, epoch = features.compute_image_features, train_mod._epoch

    def counting_compute(*args, **kwargs):
        calls["features"] += 1
        return compute(*args, **kwargs)

    def counting_epoch(*args, **kwargs):
        calls["epochs"] += 1
        return epoch(*args, **kwargs)

    monkeypatch.setattr(features, "compute_image_features", counting_compute)
    monkeypatch.setattr(train_mod, "_epoch", counting_epoch)
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    assert capsys.readouterr().out.startswith(f"trained {CONTROLLER} K=1: best epoch")

    # nothing finished was recomputed
    assert calls["epochs"] == EPOCHS - checkpointed, "only epochs without a checkpoint are trained"
    assert calls["features"] == (0 if cached else 1), "cached image features are read, not recomputed"
    for name, mtime in cache_before.items():
        assert _cache_files(cache)[name] == mtime, "the feature cache file is not rewritten"
    rows = _metrics(out)
    assert rows[:logged] == rows_before, "metrics of checkpointed epochs are kept as they were"

    # the result equals the uninterrupted run's
    ref, got = load_file(str(reference / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert got.keys() == ref.keys() and all(torch.equal(got[k], ref[k]) for k in ref)
    assert _without_seconds(rows) == _without_seconds(_metrics(reference))
    summary = json.loads((out / "summary.json").read_text())
    want = json.loads((reference / "summary.json").read_text())
    assert {k: v for k, v in summary.items() if k != "train_seconds"} == {
        k: v for k, v in want.items() if k != "train_seconds"}
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in reference.iterdir()), \
        "no state or temporary file is left in the run folder"


def test_a_temporary_file_left_by_a_killed_feature_cache_write_is_removed_by_the_rerun(
        demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """What the case ``feature-cache-write-before-rename`` leaves in the cache (the full temporary
    file, as large as the features: 60 MB for the paper's 1000 demos) must not stay there forever."""
    from pih.policies.encoders import resolve_encoder_weights

    cache = tmp_path / "cache"
    monkeypatch.setenv("PIH_CACHE_DIR", str(cache))
    target = features.feature_cache_path(features.dataset_fingerprint(demos), resolve_encoder_weights("random"))
    (target.parent / f".tmp-{target.name}.k1ll3d").write_bytes(b"\0" * 4096)
    assert main(_argv(demos, tmp_path / "run")) == 0
    assert target.is_file()
    assert not [n for n in _cache_files(cache) if n.startswith(".tmp-")]
