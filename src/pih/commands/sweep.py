"""``pih sweep``: the goal-independent controllers and the paper's pooled questions under each
condition set, side by side (:mod:`pih.study.sweep`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from pih.commands.reproduce import add_run_options

    p = subparsers.add_parser(
        "sweep", help="re-run the goal-independent controllers under each condition set",
        description="One study per condition set (pih.envs.conditions) in OUT/<condition>/, with the networks "
                    "x.1, x.4, x.7 at K = 1, 2, 3, the EEf and the expert, every condition facing the same initial "
                    "conditions; then OUT/sweep.md, sweep.json and figures/conditions.png: full insertion per "
                    "condition, and which of the paper's pooled findings hold, appear, vanish or flip against the "
                    "first condition. Rerun the same command to resume.")
    p.add_argument("--conditions", required=True, metavar="LIST",
                   help="comma-separated condition sets, the first the baseline (e.g. ideal,noise,visual,real)")
    p.add_argument("--preset", default="thorough", help="study size: smoke, quick, paper or thorough (default thorough)")
    p.add_argument("--out", type=Path, default=Path("sweep"), help="sweep folder (default sweep/)")
    p.add_argument("--seeds", type=int, default=None, help="training seeds per network (default: the preset's)")
    p.add_argument("--episodes", type=int, default=None, help="insertions per network and seed (default: the preset's)")
    p.add_argument("--epochs", type=int, default=None, help="controllers' training epochs (default: the preset's)")
    add_run_options(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the sweep; print one summary line."""
    from pih.commands.reproduce import run_options
    from pih.study.sweep import condition_settings, parse_conditions, run_sweep

    run_options(args, args.out)  # every setting checked before any study starts
    conditions = parse_conditions(args.conditions)
    for name in conditions:
        condition_settings(args.preset, name, args.seeds, args.episodes, args.epochs)
    result = run_sweep(args.preset, conditions, args.out, args.seeds, args.episodes,
                       options=lambda folder: run_options(args, folder), epochs=args.epochs)
    print(f"pih sweep ({args.preset}): {result.line()}")
    return 0
