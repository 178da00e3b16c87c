"""``pih reproduce --preset paper``: wall time and peak memory of the whole study.

``make bench`` runs it last (``python bench/run.py``; ``--quick`` leaves it out), or alone by
name: ``python bench/run.py reproduce``. The study runs as a
subprocess (``python -m pih.cli reproduce --preset PRESET --out TMP --no-progress``) into a fresh
temporary folder. By default the cache is fresh too (cold: the ``sim`` encoder is pre-trained, the
features computed), as on a new machine; ``PIH_BENCH_WARM=1`` keeps the user's cache.
``PIH_BENCH_PRESET`` picks another preset (``smoke`` checks this script in a minute);
``PIH_BENCH_OUT=DIR`` keeps the study's output folder there (for the README's table) instead of
a temporary one.

Peak memory, two figures: the largest single process (``ru_maxrss`` of the waited-for children,
which covers grandchildren such as pool workers once they are reaped), and the largest sum of
resident memory over the process tree, sampled every ``SAMPLE_S`` seconds from ``/proc``.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import Figure

PRESET = os.environ.get("PIH_BENCH_PRESET", "paper")
WARM = os.environ.get("PIH_BENCH_WARM") == "1"
OUT = os.environ.get("PIH_BENCH_OUT")
TARGET_MINUTES = {("paper", False): 8.0, ("paper", True): 1.0, ("thorough", False): 45.0}
"""Wall-time targets by (preset, rerun): cold paper <= 8 min, a warm rerun after a code-free change
<= 1 min (``PIH_BENCH_WARM=1 PIH_BENCH_OUT=<a finished study>``: every task cached, the report
alone), cold thorough <= 45 min (second round)."""


def _target(preset: str, warm: bool, given_out: bool) -> float | None:
    """The wall-time target (min) a run is judged by: a cold one in a fresh folder against the cold
    target, a warm one in a given (finished) folder against the rerun's; any other mix (a warm cache
    in a fresh folder, a cold cache in a given one) runs work neither target describes: None."""
    if warm != given_out:
        return None
    return TARGET_MINUTES.get((preset, warm))


SIZE_TARGET_MB = {"paper": 150}
"""Study folder size target (lean artefacts): a ``paper`` folder <= 150 MB."""
SAMPLE_S = 0.5


def _children() -> dict[int, list[int]]:
    """Parent pid -> child pids over every process in /proc."""
    tree: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            tree.setdefault(ppid, []).append(int(entry.name))
    return tree


def tree_rss_bytes(root: int) -> int:
    """Resident memory of ``root`` and all its descendants, bytes."""
    tree, todo, total = _children(), [root], 0
    page = os.sysconf("SC_PAGE_SIZE")
    while todo:
        pid = todo.pop()
        todo += tree.get(pid, [])
        try:
            total += int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * page
        except (OSError, IndexError, ValueError):
            pass
    return total


class TreeSampler(threading.Thread):
    """Samples :func:`tree_rss_bytes` of a process until :meth:`stop`; ``peak`` in bytes."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.peak, self._stop_event = pid, 0, threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(SAMPLE_S):
            self.peak = max(self.peak, tree_rss_bytes(self.pid))

    def stop(self) -> None:
        self._stop_event.set()
        self.join()


def reproduce(out: Path, env: dict) -> tuple[int, float, int, int]:
    """Run the study; returns exit status, wall seconds, largest process and largest tree RSS (bytes)."""
    cmd = [sys.executable, "-m", "pih.cli", "reproduce", "--preset", PRESET, "--out", str(out), "--no-progress"]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env)
    sampler = TreeSampler(proc.pid)
    sampler.start()
    code = proc.wait()
    seconds = time.perf_counter() - start
    sampler.stop()
    largest = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # kB on Linux
    return code, seconds, largest, sampler.peak


def run() -> list[Figure]:
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="pih-bench-reproduce-") as tmp:
        if not WARM:
            env["PIH_CACHE_DIR"] = str(Path(tmp) / "cache")
        out = Path(OUT) if OUT else Path(tmp) / "results"
        code, seconds, largest, tree = reproduce(out, env)
        size = folder_bytes(out)
    if code != 0:
        raise RuntimeError(f"pih reproduce --preset {PRESET} exited with status {code}")
    minutes = seconds / 60
    cache = "warm cache (the user's)" if WARM else "cold cache (a fresh PIH_CACHE_DIR: encoder pre-training and features included)"
    if OUT is not None:
        cache += f"; in {OUT}, whose finished tasks are reused"
    bound = _target(PRESET, WARM, OUT is not None)
    target = f"<= {bound:.0f}" if bound is not None else ""
    return [
        Figure(f"reproduce --preset {PRESET}{' (warm)' if WARM else ''}, wall time", minutes, "min", target,
               minutes <= bound if bound is not None else None, f"{cache}; {os.cpu_count()} cores"),
        Figure(f"reproduce --preset {PRESET}, peak memory of one process", largest / 2**30, "GiB",
               note="ru_maxrss of the children"),
        Figure(f"reproduce --preset {PRESET}, peak memory of the process tree", tree / 2**30, "GiB",
               note=f"sum of RSS over the tree, sampled every {SAMPLE_S} s"),
        Figure(f"reproduce --preset {PRESET}, study folder size", size / 1e6, "MB",
               f"<= {SIZE_TARGET_MB[PRESET]}" if PRESET in SIZE_TARGET_MB else "",
               size / 1e6 <= SIZE_TARGET_MB[PRESET] if PRESET in SIZE_TARGET_MB else None,
               "every file under --out (the frozen encoder stored once, in encoders/)"),
    ]


def folder_bytes(root: Path) -> int:
    """Bytes of every regular file under ``root`` (hard links counted once)."""
    seen, total = set(), 0
    for path in root.rglob("*"):
        if path.is_file() and not path.is_symlink():
            st = path.stat()
            if (st.st_dev, st.st_ino) not in seen:
                seen.add((st.st_dev, st.st_ino))
                total += st.st_size
    return total
