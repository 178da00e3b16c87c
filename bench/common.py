"""Shared by the benchmarks: timing helpers and the results file.

Each benchmark returns a list of :class:`Figure` rows; ``run.py`` prints them and appends them,
with the machine, package versions and commit, to ``bench/results.json``.
"""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads)
import json
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator

RESULTS = Path(__file__).with_name("results.json")


@dataclass
class Figure:
    name: str
    value: float
    unit: str
    target: str = ""
    """Human-readable target, e.g. '<= 1.3'."""
    ok: bool | None = None
    """Whether the target is met (None when the figure has no target)."""
    note: str = ""


def machine() -> dict:
    """Cores and the provenance record (its ``cpu``: model and vector class, :func:`pih.cpu.describe`)."""
    from pih.provenance import provenance

    return {"cores": os.cpu_count(), **provenance()}


def best_rate(fn: Callable[[], int], repeats: int = 3) -> float:
    """Largest items/s over ``repeats`` calls of ``fn`` (which returns how many items it did)."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - start))
    return max(rates)


def append_results(figures: list[Figure], benchmark: str) -> None:
    history = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
    history.append({
        "benchmark": benchmark,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": machine(),
        "figures": [asdict(f) for f in figures],
    })
    tmp = RESULTS.with_suffix(".tmp")
    tmp.write_text(json.dumps(history, indent=1) + "\n")
    os.replace(tmp, RESULTS)


def percentiles_ms(seconds: "list[float]", qs: tuple[float, ...] = (50, 99)) -> dict[float, float]:
    """Percentiles ``qs`` of durations given in seconds, in milliseconds."""
    import numpy as np

    ms = np.asarray(seconds) * 1e3
    return {q: float(np.percentile(ms, q)) for q in qs}


def load_average() -> float:
    """The 1-minute load average (other processes on a shared machine make timings noisy)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


@contextmanager
def temporary_cache() -> Iterator[Path]:
    """Point ``PIH_CACHE_DIR`` at a fresh temporary folder for the block (restored after)."""
    import tempfile

    saved = os.environ.get("PIH_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="pih-bench-cache-") as tmp:
        os.environ["PIH_CACHE_DIR"] = tmp
        try:
            yield Path(tmp)
        finally:
            if saved is None:
                os.environ.pop("PIH_CACHE_DIR", None)
            else:
                os.environ["PIH_CACHE_DIR"] = saved


def tiny_dataset(root: Path, episodes: int = 5, seed: int = 0) -> Path:
    """A real demonstration file of ``episodes`` expert episodes under ``root`` (one worker)."""
    from pih.data.demos import collect

    out = root / "demos.hdf5"
    collect(out, episodes, seed=seed, workers=1, progress=False)
    return out


def tiny_checkpoint(demos: Path, controller: str, out: Path) -> Path:
    """A run folder of ``controller`` trained one epoch on ``demos`` with the fixed ``random`` encoder."""
    from pih.train import TrainConfig, train

    return train(TrainConfig(data=demos, controller=controller, out=out, encoder_weights="random", epochs=1),
                 progress=False)
