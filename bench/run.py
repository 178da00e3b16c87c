"""``make bench``: run the benchmarks, print each figure, append them to bench/results.json.

Usage: python bench/run.py [--quick | NAME ...]   (names: env, encoder, collect, arm6, policy, train, startup, reproduce)
No names: all of them (``make bench``, about 30 minutes, most of it the paper study);
``make bench-quick`` (``--quick``) leaves out ``reproduce`` (about 4 minutes).
Benchmarks never run inside ``make test``; their targets are checked here, not by timed tests.
"""

from __future__ import annotations

import importlib
import sys
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from common import append_results  # noqa: E402

BENCHMARKS = ("env", "encoder", "collect", "arm6", "policy", "train", "startup", "reproduce")
QUICK = ("env", "encoder", "collect", "arm6", "policy", "train", "startup")
"""Everything but ``reproduce`` (the whole paper study, about half an hour)."""


def main(argv: list[str]) -> int:
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0
    names = list(QUICK) if argv == ["--quick"] else argv or list(BENCHMARKS)
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        print(f"bench: unknown benchmark(s) {unknown}; choose from {list(BENCHMARKS)}", file=sys.stderr)
        return 2
    failed = []
    for name in names:
        try:
            figures = importlib.import_module(f"bench_{name}").run()
        except Exception:  # noqa: BLE001 - one broken benchmark must not hide the others' figures
            traceback.print_exc()
            print(f"{name:<10} FAILED (traceback above); nothing recorded", flush=True)
            failed.append(name)
            continue
        for f in figures:
            target = f"  target {f.target}: {'ok' if f.ok else 'MISSED'}" if f.target else ""
            note = f"  ({f.note})" if f.note else ""
            print(f"{name:<10} {f.name}: {f.value:.4g} {f.unit}{target}{note}", flush=True)
        append_results(figures, name)
    if failed:
        print(f"bench: failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
