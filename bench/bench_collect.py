"""Collection: expert demonstrations per minute with 1 .. all cores (``pih.data.demos.collect``).

Each worker count collects the same ``EPISODES`` episodes (same seed, so the same work) into a
fresh file in a temporary folder; the rate is the wall time of the whole call (worker start-up,
episodes, assembly of the HDF5) as ``CollectSummary.demos_per_minute`` reports it. Scaling is the
rate with n workers over n times the one-worker rate. Then the paper's 1000 demonstrations are
collected with all cores and timed whole (target: 5 minutes); ``PIH_BENCH_COLLECT_PAPER=0`` skips
that run (about 2 minutes) and extrapolates from the all-cores rate instead.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from common import Figure, load_average

EPISODES = int(os.environ.get("PIH_BENCH_COLLECT_EPISODES", "100"))
PAPER_RUN = os.environ.get("PIH_BENCH_COLLECT_PAPER", "1") != "0"
PAPER_DEMOS = 1000
TARGET_MINUTES = 5.0


def rate(root: Path, workers: int, episodes: int = EPISODES) -> tuple[float, float]:
    """Demonstrations per minute and recorded steps per demonstration with ``workers`` processes."""
    from pih.data.demos import collect

    summary = collect(root / f"demos-{workers}-{episodes}.hdf5", episodes, seed=0, workers=workers, progress=False)
    return summary.demos_per_minute, summary.samples / summary.episodes


def run() -> list[Figure]:
    cores = os.cpu_count() or 1
    counts = sorted({1, *range(2, cores + 1)})
    rates: dict[int, float] = {}
    with tempfile.TemporaryDirectory(prefix="pih-bench-collect-") as tmp:
        for n in counts:
            rates[n], steps = rate(Path(tmp), n)
        paper_rate = rate(Path(tmp), cores, PAPER_DEMOS)[0] if PAPER_RUN else rates[cores]
    figures = [Figure(f"collection, {n} worker{'s' if n > 1 else ''}", r, "demos/min",
                      note=f"{EPISODES} episodes, {steps:.0f} steps/demo") for n, r in rates.items()]
    for n in counts[1:]:
        figures.append(Figure(f"collection scaling 1 -> {n} workers", rates[n] / (n * rates[1]), "fraction of linear",
                              note=f"{rates[n] / rates[1]:.2f}x the 1-worker rate"))
    minutes = PAPER_DEMOS / paper_rate
    how = "timed whole" if PAPER_RUN else f"extrapolated from the {EPISODES}-episode rate"
    figures.append(Figure(f"collection of {PAPER_DEMOS} demos, all {cores} cores", minutes, "min",
                          f"<= {TARGET_MINUTES}", minutes <= TARGET_MINUTES,
                          f"{how}; load average {load_average():.1f}"))
    return figures
