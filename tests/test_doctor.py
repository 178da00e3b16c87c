"""``pih doctor`` tells what works and, when rendering does not, how to fix it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pih.cli import main


def test_doctor_reports_a_working_render_versions_and_caches(capsys: pytest.CaptureFixture) -> None:
    assert main(["doctor"]) == 0
    out = capsys.readouterr().out
    assert "test render ok" in out
    for needle in ("mujoco", "torch", "gymnasium", "threads", "CUDA", "cache"):
        assert needle in out, needle
    from pih.cpu import describe, native_bf16
    from pih.quantize import int8_weights

    cpu = next(line for line in out.splitlines() if line.startswith("cpu "))
    assert describe() in cpu and f"int8 exports: {int8_weights()} weights" in cpu  # the choices this CPU makes
    assert ("pre-training under bf16 autocast" if native_bf16() else "pre-training in fp32") in cpu
    assert os.environ["PIH_CACHE_DIR"] in out


def test_doctor_fails_with_the_fix_when_rendering_cannot_work() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["MUJOCO_GL"] = "no-such-backend"
    result = subprocess.run([sys.executable, "-m", "pih.cli", "doctor"], env=env, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert "apt-get install libegl1" in result.stderr
    assert "no working OpenGL backend" in result.stdout


def test_doctor_reports_threads_cores_and_each_cache_folders_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture) -> None:
    """The torch line names torch's thread count, the cpu line the core count, and the cache lines the cache's
    total and each folder's size in MB (10^6 bytes) counting files in subfolders. Catches another thread count,
    sizes in other units or of the top level only, and a folder left out."""
    import torch

    from pih.threads import torch_threads

    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path))
    (tmp_path / "features" / "deep").mkdir(parents=True)
    (tmp_path / "features" / "a.bin").write_bytes(b"x" * 1_000_000)
    (tmp_path / "features" / "deep" / "b.bin").write_bytes(b"x" * 1_500_000)
    (tmp_path / "encoders").mkdir()
    (tmp_path / "encoders" / "w.bin").write_bytes(b"x" * 300_000)
    threads = os.cpu_count() + 1  # neither the core count nor this machine's default
    with torch_threads(threads):
        assert main(["doctor"]) == 0
    lines = capsys.readouterr().out.splitlines()
    torch_line = next(line for line in lines if line.startswith("torch "))
    assert f", {threads} threads," in torch_line and torch.get_num_threads() != threads
    assert next(line for line in lines if line.startswith("cpu ")).startswith(f"cpu         {os.cpu_count()} cores,")
    cache = lines.index(next(line for line in lines if line.startswith("cache ")))
    assert lines[cache].endswith(f"{tmp_path} (2.8 MB)")
    folders = [line.split() for line in lines[cache + 1:cache + 3]]
    assert folders == [["encoders", "0.3", "MB"], ["features", "2.5", "MB"]]
