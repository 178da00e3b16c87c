"""``pih export-dataset``: a demonstration file in another dataset format (see :mod:`pih.data.lerobot.writer`)."""

from __future__ import annotations

import argparse
from pathlib import Path

FORMATS = ("lerobot",)
"""Dataset formats ``--format`` accepts."""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``export-dataset`` and its options."""
    p = subparsers.add_parser(
        "export-dataset", help="write a demonstration file as a LeRobotDataset (v3.0)",
        description="Write every demo of a pih demonstration file as a LeRobotDataset v3.0 folder (what LeRobot 0.4 "
                    "reads): tip position as observation.state, F/T as observation.force, the set-point change as "
                    "action, the wrist camera as the lossless video observation.images.wrist, the expert phase per "
                    "frame, outcome and split per episode. Episodes are ordered train, valid, test, then failed, so "
                    "info.json splits are episode ranges. --out must not exist.",
    )
    p.add_argument("--data", type=Path, required=True, help="demonstration file (HDF5) from `pih collect`")
    p.add_argument("--format", choices=FORMATS, default="lerobot", help="dataset format (lerobot, the default)")
    p.add_argument("--out", type=Path, required=True, help="dataset folder to create (must not exist)")
    p.add_argument("--repo-id", default=None, help="Hub repository id for the dataset card (default local/<out name>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Export as ``args`` say; print the summary line; exit status 0."""
    from pih.data.lerobot.writer import export_lerobot

    print(export_lerobot(args.data, args.out, repo_id=args.repo_id, progress=not args.no_progress).line())
    return 0
