"""Shared test set-up: caches go to a per-session temporary folder, never the user's home; one
real collection serves every test about behaviour on real demonstrations."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import pih  # noqa: F401  (first: picks the headless GL backend before any test imports MuJoCo)
from pih.errors import PihError
from pih.study import tasks


LONGEST_FIRST = ("test_reproduce.py", "test_crash_train.py", "test_sweep.py", "test_pretrain.py",
                 "test_pretrain_ssl.py", "test_bad_input.py", "test_remedies.py")
"""Test files that run longest, longest first (seconds on the AVX2 VM, 2026-12-17: about 620, 200,
150, 130, 100, 80 and 75). `make test` hands whole files to its workers in collection order
(``--dist loadfile --no-loadscope-reorder``): started first, the longest file no longer runs alone
at the end while the other core idles. The order decides only the schedule, never a result."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    os.environ["PIH_CACHE_DIR"] = str(tmp_path_factory.mktemp("pih-cache"))


REAL_EPISODES = 10
"""Episodes of :func:`real_demos`: masks 6/2/2, about 300 samples."""


@pytest.fixture(scope="session")
def real_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Real expert demonstrations, collected once per test session by ``pih collect``'s own code
    (10 episodes, seed 0, hole fixed, all full insertions; about 60 ms an episode). Read-only:
    a test that needs a changed file copies it (``shutil.copyfile``) first."""
    from pih.data.demos import collect

    path = tmp_path_factory.mktemp("real-demos") / "demos.hdf5"
    summary = collect(path, REAL_EPISODES, seed=0, workers=1, progress=False)
    assert summary.outcomes["full"] == REAL_EPISODES, summary.outcomes
    path.chmod(0o444)
    return path


@pytest.fixture(scope="session")
def cli_help() -> dict[str, dict[str, str]]:
    """Every ``pih`` command's option help as ``--help`` prints it, ``cli_help[command][dest]``
    (whitespace collapsed): for tests that hold a default or range the help states to the code's."""
    import argparse

    from pih.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {a.dest: " ".join(a.help.split()) for a in p._actions if a.help} for name, p in sub.choices.items()}


@pytest.fixture
def ordinary_file_mode() -> int:
    """The permission bits of a file the user writes (0o666 less the umask): what an artefact
    written through a temporary file (mkstemp's 0o600) must end with."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@pytest.fixture(scope="module")
def one_torch_thread():
    """Run a module's torch work on one thread (small MLPs: 2 threads only add contention)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class KindCalls(list):
    """(task name, resume) for each call of :func:`recording_kind`'s kind, in call order; a task
    whose name is in ``fail`` raises (outside the params, so its key stays the same)."""

    def __init__(self) -> None:
        super().__init__()
        self.fail: set[str] = set()


@pytest.fixture()
def recording_kind():
    """A study task kind, ``"record"``, that writes its inputs' text and then its own name and a
    ``;`` to its output (as ``{"text": ...}`` to a ``.json`` one), or, for a task without an output, to the file its ``cache_file`` param
    names (a global cache file, like the features'). It returns ``{"value": params["v"]}`` (with
    ``"path"``, the file written, for a task without an output) and records each call in the
    :class:`KindCalls` it yields."""
    calls = KindCalls()

    def run(ctx: tasks.Context) -> dict:
        calls.append((ctx.run.task.name, ctx.resume))
        if ctx.run.task.name in calls.fail:
            raise PihError("boom")
        inputs = "".join(Path(p).read_text() for p in ctx.run.inputs.values())
        target = ctx.out if ctx.run.task.output else Path(ctx.params["cache_file"])
        target.parent.mkdir(parents=True, exist_ok=True)
        text = inputs + ctx.run.task.name + ";"
        target.write_text(json.dumps({"text": text}) if target.suffix == ".json" else text)
        result = {"value": ctx.params.get("v")}
        return result if ctx.run.task.output else {**result, "path": str(target)}

    tasks.KINDS["record"] = run
    yield calls
    del tasks.KINDS["record"]
