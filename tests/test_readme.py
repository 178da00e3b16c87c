"""The README's Python example runs as written: copied out of README.md (not retyped here), run
against a small trained run in a folder of its own, it plays one insertion to an outcome."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

from pih.envs.outcomes import OUTCOMES
from pih.train import TrainConfig, train

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_block(after: str) -> str:
    """The first ```python block of README.md after the line starting with ``after``."""
    text = README.read_text()
    start = text.index(after)
    match = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert match, f"no python block after {after!r}"
    return match.group(1)


def test_the_python_example_plays_one_insertion(real_demos: Path, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """``Policy.load`` of a run, the env it was trained in, ``select_action`` each step until the
    episode ends, and an outcome of the documented set printed (catches a renamed import, a
    property or method the example names, or an observation key it would not accept)."""
    code = _python_block("From Python, one insertion with the trained run")
    assert 'Policy.load("runs/recipe")' in code
    train(TrainConfig(data=real_demos, controller="resnet+ft-feat", out=tmp_path / "runs" / "recipe",
                      encoder_weights="random", epochs=1), progress=False)
    monkeypatch.chdir(tmp_path)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    assert printed.getvalue().strip() in OUTCOMES
