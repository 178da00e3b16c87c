"""``pih reproduce``: the paper's Table 2 in one command (collect, train 21 networks, evaluate)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pih.study.pipeline import Options


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``reproduce`` and its options."""
    from pih.study.remedies import REMEDIES  # the table itself (no torch, no MuJoCo): every name it holds

    more = ", ".join(f"{name} also at K = {' and '.join(map(str, r.horizons[1:]))}"
                     for name, r in REMEDIES.items() if r.horizons[1:])
    p = subparsers.add_parser(
        "reproduce", help="run the whole study and write Table 2 beside ours",
        description="Collect demonstrations (hole fixed), train EEf and the 21 networks (7 controllers x K = 1, 2, 3), "
                    "evaluate each (goal-independent ones with the hole randomised, ee-based ones at the training "
                    "location and also randomised), and write table.md, table.csv, results.json, figures and report.html "
                    "(one self-contained page, episodes played back). "
                    "Finished work is cached by content: a rerun skips it, a changed setting reruns what depends on it.",
    )
    p.add_argument("--preset", default="paper", help="smoke, quick, paper or thorough (default paper)")
    p.add_argument("--out", type=Path, default=Path("results"), help="study folder (default results/)")
    p.add_argument("--seeds", type=int, default=None,
                   help="training seeds per network (default: the preset's; 1, or 3 in thorough)")
    p.add_argument("--episodes", type=int, default=None,
                   help="insertions per network and protocol (default: the preset's; paper 20, thorough 50)")
    p.add_argument("--epochs", type=int, default=None,
                   help="training epochs of each controller (paper and thorough: 100; the EEf keeps its own); "
                        "changes every result, so use its own --out folder")
    p.add_argument("--networks", default=None, help="comma-separated paper IDs to run (e.g. 2.4,3.7; default all 21)")
    p.add_argument("--imagenet-weights", type=Path, default=None, metavar="FILE",
                   help="torchvision's ImageNet ResNet18 weights (resnet18-f37072fd.pth): adds ImageNet-encoder "
                        "confounder rows to a preset that has confounder rows (thorough)")
    p.add_argument("--remedies", default=None, metavar="LIST",
                   help="remedy rows beyond the paper for the goal-independent controllers (x.1, x.4, x.7), at K = 1 "
                        f"({more}): comma-separated names from {', '.join(REMEDIES)}, or all "
                        "(pih.study.remedies); each is paired with the study's own network on the same starts")
    p.add_argument("--conditions", default="ideal", metavar="NAME",
                   help="testbed conditions of the collection and every evaluation (pih.envs.conditions): ideal "
                        "(default, today's testbed), noise, visual, tilt, arm6, real; use its own --out folder")
    p.add_argument("--force", action="store_true", help="recompute everything, ignoring the cache")
    add_run_options(p)
    p.set_defaults(func=run)
    return p


def add_run_options(p: argparse.ArgumentParser) -> None:
    """How a study runs (none of it changes a result): workers, executor, progress; shared by
    ``pih reproduce`` and ``pih sweep``."""
    p.add_argument("--executor", default="local", help="local (process pool, default) or ray")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--workers", type=int, default=None, help="parallel tasks / cores (default: all cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_options(args: argparse.Namespace, root: Path, **extra: object) -> "Options":
    """The :class:`pih.study.pipeline.Options` of ``args`` for the study folder ``root``;
    :class:`PihError` for a bad ``--workers``."""
    from pih.errors import PihError
    from pih.study.pipeline import Options

    if args.workers is not None and args.workers < 1:
        raise PihError(f"--workers must be >= 1, got {args.workers}")
    return Options(root=root, executor=args.executor, address=args.ray_address, workers=args.workers or 0,
                   progress=not args.no_progress, **extra)


def run(args: argparse.Namespace) -> int:
    """Run the study as ``args`` say; print one summary line."""
    from pih.study.pipeline import reproduce
    from pih.study.presets import resolve
    from pih.study.remedies import parse_remedies

    selection = None if args.networks is None else tuple(s.strip() for s in args.networks.split(",") if s.strip())
    options = run_options(args, args.out, selection=selection, force=args.force, imagenet_weights=args.imagenet_weights)
    settings = resolve(args.preset, seeds=args.seeds, episodes=args.episodes, imagenet_weights=args.imagenet_weights,
                       remedies=parse_remedies(args.remedies), conditions=args.conditions, epochs=args.epochs)
    try:
        outcome = reproduce(settings, options)
    except KeyboardInterrupt:
        print("pih reproduce: interrupted; rerun the same command to continue (finished tasks are kept)",
              file=sys.stderr)
        return 130
    print(f"reproduce ({settings.preset}): {outcome.line()}")
    return 0
