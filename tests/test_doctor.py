"""``pih doctor`` tells what works and, when rendering does not, how to fix it."""

from __future__ import annotations

import os
import subprocess
import sys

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
