"""Where pih keeps caches: ``$PIH_CACHE_DIR`` or ``~/.cache/pih``."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    """The cache folder (created), optionally a named sub-folder of it."""
    from pih.io import check_folder

    root = Path(os.environ.get("PIH_CACHE_DIR") or Path.home() / ".cache" / "pih")
    path = root.joinpath(*parts)
    check_folder(path, "the cache folder (PIH_CACHE_DIR)")
    path.mkdir(parents=True, exist_ok=True)
    return path
