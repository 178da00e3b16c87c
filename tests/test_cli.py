"""The command line's own promises (pih.cli): a Ctrl-C'ed command exits 130 with one line saying
how to continue, and the way it names is the one that works."""

from __future__ import annotations

from pathlib import Path

import pytest

import pih.train as train_mod
from pih.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_an_interrupted_train_says_rerun_with_resume_and_that_finishes_it(
        real_demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """``pih train`` refuses its own unfinished --out without --resume, so its hint must name
    --resume (a train left out of RESUMABLE would say "rerun the same command", which fails)."""
    argv = ["train", "--data", str(real_demos), "--controller", "eef", "--out", str(tmp_path / "run"),
            "--epochs", "3", "--quiet"]
    checkpoint = train_mod._checkpoint_epoch

    def ctrl_c_after_the_first_epoch(*args):
        checkpoint(*args)
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "_checkpoint_epoch", ctrl_c_after_the_first_epoch)
    capsys.readouterr()
    assert main(argv) == 130
    assert capsys.readouterr().err == "pih train: interrupted; rerun with --resume to continue\n"
    monkeypatch.setattr(train_mod, "_checkpoint_epoch", checkpoint)
    assert main(argv) == 2, "the same command without --resume is refused"
    assert "--resume" in capsys.readouterr().err
    assert main([*argv, "--resume"]) == 0
    assert capsys.readouterr().out.startswith("trained eef K=1: best epoch")
