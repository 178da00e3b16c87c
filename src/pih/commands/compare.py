"""``pih compare A B``: two finished studies paired cell by cell (did a change move the results?), or two
policies' evaluation records paired episode by episode (:mod:`pih.study.compare_evals`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``compare`` and its options."""
    p = subparsers.add_parser(
        "compare", help="pair two finished studies' (or two policies') evaluations and report what changed (B - A)",
        description="Read two study folders' results.json, pair every (network, protocol, training seed, episode) "
                    "they share from the same initial conditions, and print the paired change B - A in full "
                    "insertion points per row and pooled (two-way bootstrap interval, McNemar's exact test), the "
                    "1-step test losses and how each study's verdicts on the paper's questions moved. Given "
                    "`pih eval --json` records instead (one per training seed, comma-separated; paired by the "
                    "training seed each names, else in the order given), pair them episode by episode: an int8 "
                    "file against its fp32 one, say.",
    )
    p.add_argument("a", type=str, help="study folder A (the baseline), or A's evaluation records: a.json[,a2.json...]")
    p.add_argument("b", type=str, help="study folder B (the change), or B's evaluation records")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.md", help="also write the Markdown to FILE.md")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the comparison as JSON")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Compare, print the Markdown and one summary line."""
    from pih.errors import PihError
    from pih.io import atomic_path, check_file, write_json
    from pih.study.compare import compare_studies, comparison_json, comparison_markdown, load_study

    for flag, path in (("--out", args.out), ("--json", args.json)):
        if path is not None:
            check_file(path, flag)
    from pih.study import compare_evals as evals

    if evals.is_eval_side(args.a) != evals.is_eval_side(args.b):
        raise PihError("compare two study folders, or two sides of `pih eval --json` records, not one of each")
    if evals.is_eval_side(args.a):
        comparison = evals.compare_evaluations(evals.load_evaluations(args.a), evals.load_evaluations(args.b))
        text, as_json = evals.evaluations_markdown(comparison), evals.evaluations_json
    else:
        comparison = compare_studies(load_study(Path(args.a)), load_study(Path(args.b)))
        text, as_json = comparison_markdown(comparison), comparison_json
    print(text)
    for path in (args.out, args.json):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
    if args.out is not None:
        with atomic_path(args.out) as tmp:
            tmp.write_text(text)
    if args.json is not None:
        write_json(args.json, as_json(comparison))
    print(f"compare: {comparison.line()}")
    return 0
