"""What produced an artefact: package versions, git commit, machine."""

from __future__ import annotations

import functools
import importlib.util
import os
import platform
import re
import subprocess
import sys
from pathlib import Path


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """The commit of the pih source tree, with ``+dirty`` when it has local changes; None outside git."""
    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
        return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


@functools.lru_cache(maxsize=1)
def torch_version() -> str | None:
    """``torch.__version__`` (local build label included, e.g. ``2.14.1+cu130``) without importing
    torch when this process has not; None when torch is not installed.

    A process that never imports torch (a ``pih eval`` parent whose workers run the network, the
    study's report) still records the version its workers used. The package metadata can omit
    the local label, so the version is read from ``torch/version.py`` like ``import torch`` would.
    """
    if "torch" in sys.modules:
        return str(sys.modules["torch"].__version__)
    spec = importlib.util.find_spec("torch")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        try:
            text = (Path(folder) / "version.py").read_text()
        except OSError:
            continue
        match = re.search(r"^__version__\s*=\s*['\"]([^'\"]+)['\"]", text, re.MULTILINE)
        if match:
            return match.group(1)
    from importlib import metadata

    try:
        return metadata.version("torch")
    except metadata.PackageNotFoundError:
        return None


def provenance(include_torch: bool = True) -> dict:
    """Versions and origin to record beside every artefact: ``pih_version``, ``mujoco_version``,
    ``git_commit`` (None outside a git checkout), ``python``, ``machine``, ``cpu`` (model and
    vector class, :func:`pih.cpu.describe`: float results' last bits depend on it) and, unless
    ``include_torch`` is off, ``torch_version`` (found without importing torch)."""
    import mujoco

    import pih
    from pih.cpu import describe

    info = {
        "pih_version": pih.__version__,
        "mujoco_version": mujoco.__version__,
        "git_commit": git_commit(),
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "cpu": describe(),
    }
    if include_torch:
        info["torch_version"] = torch_version()
    return info
