"""``pih import-dataset``: another format's dataset as a demonstration file (see :mod:`pih.data.lerobot.reader`)."""

from __future__ import annotations

import argparse
from pathlib import Path

FORMATS = ("lerobot",)
"""Dataset formats ``--format`` accepts."""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``import-dataset`` and its options."""
    from pih.data.lerobot.layout import IMAGE

    p = subparsers.add_parser(
        "import-dataset", help="write a LeRobotDataset (v3.0) as a pih demonstration file",
        description="Read a LeRobotDataset v3.0 folder with observation.state (3: tip position, m), observation.force "
                    "(6: F/T, N and N*m), action (3: set-point change, m) and a square RGB video feature at 20 fps, "
                    "and write a pih demonstration file that `pih train` and the study read. Keys pih exported "
                    "(phase, outcome, split, pih/*) come back as they were; missing ones get the defaults "
                    "documented in pih.data.lerobot.reader. --out must not exist.",
    )
    p.add_argument("--format", choices=FORMATS, default="lerobot", help="dataset format (lerobot, the default)")
    p.add_argument("--data", type=Path, required=True, help="LeRobotDataset folder (the one holding meta/info.json)")
    p.add_argument("--out", type=Path, required=True, help="demonstration file to create (must not exist)")
    p.add_argument("--image-key", default=IMAGE, help=f"video feature read as the wrist image (default {IMAGE})")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the 60/20/20 split where the dataset has no split column or --resplit "
                        "ignores it (default 0)")
    p.add_argument("--resplit", action="store_true",
                   help="ignore the dataset's split column and draw pih's 60/20/20 split of the full episodes "
                        "(needed when episodes were added after the export and have no split)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Import as ``args`` say; print the summary line; exit status 0."""
    from pih.data.lerobot.reader import import_lerobot

    summary = import_lerobot(args.data, args.out, image_key=args.image_key, seed=args.seed,
                             progress=not args.no_progress, resplit=args.resplit)
    print(summary.line())
    return 0
