"""``pih eval``: closed-loop insertions of a trained controller, written as a JSON record."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``eval`` and its options."""
    p = subparsers.add_parser(
        "eval", help="evaluate a controller by closed-loop insertions",
        description="Run insertions of a trained controller (a run folder of `pih train`) in pih/PegInHole-v0: "
                    "the peg starts in the 40 mm square 20 mm above the rim, the hole at the training location "
                    "(fixed) or drawn over the workspace (random). Same seed, same results, for any --workers.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="run folder written by `pih train`")
    src.add_argument("--onnx", type=Path, help="policy file written by `pih export` (runs in ONNX Runtime)")
    src.add_argument("--expert", action="store_true", help="evaluate the scripted expert (told the hole position)")
    p.add_argument("--episodes", type=int, default=20, help="number of insertions (default 20, as the paper)")
    p.add_argument("--hole", default="auto",
                   help="fixed, random, or auto (default: random for goal-independent controllers, else fixed)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed; episode i's seed derives from (seed, i)")
    p.add_argument("--json", type=Path, default=None, help="write the record here (default: print the summary only)")
    p.add_argument("--video", type=Path, default=None, help="folder for one video per episode (outside + wrist view)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--batch", type=int, default=10, help="envs stepped in lockstep per chunk (default 10; results depend on it)")
    p.add_argument("--max-steps", type=int, default=None, help="truncate episodes after this many steps (default: 150)")
    p.add_argument("--trace", nargs="?", const="all", default="off", choices=("off", "all", "failures"),
                   help="store per-step traces in the record: all episodes (--trace), only failures and a few "
                        "successes (--trace failures); default off")
    p.add_argument("--env-config", type=Path, default=None,
                   help="JSON of an EnvConfig to evaluate in (default: the checkpoint's); its observations must match")
    p.add_argument("--conditions", default=None, metavar="NAME",
                   help="evaluate under these testbed conditions (pih.envs.conditions: ideal, noise, visual, tilt, "
                        "arm6, real), "
                        "applied to the checkpoint's env config (or --env-config); default: that config as it is")
    p.add_argument("--force", action="store_true", help="overwrite an existing --json file")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def _env_config(path: Path | None):
    if path is None:
        return None
    from pih.envs.peg_in_hole import EnvConfig
    from pih.errors import PihError
    from pih.io import read_json

    d = read_json(path, "env config")
    if not isinstance(d, dict):
        raise PihError(f"--env-config {path} is not an EnvConfig JSON object; write one with EnvConfig.to_dict()")
    try:
        return EnvConfig.from_dict(d)
    except PihError as exc:  # an invalid setting: say which file holds it
        raise PihError(f"--env-config {path}: {exc}") from exc
    except (TypeError, AttributeError) as exc:
        raise PihError(f"{path} is not an EnvConfig JSON ({exc})") from exc


def _source(args: argparse.Namespace):
    from pih.evaluate import CheckpointSource, ExpertSource, read_checkpoint_config

    if args.expert:
        return ExpertSource()
    if args.onnx is not None:
        from pih.errors import PihError
        from pih.export import OnnxSource

        if args.onnx.is_dir():
            raise PihError(f"--onnx {args.onnx} is a folder; pass the .onnx file written by `pih export`")
        if not args.onnx.is_file():
            raise PihError(f"--onnx {args.onnx} does not exist; pass a file written by `pih export`")
        return OnnxSource(args.onnx)
    read_checkpoint_config(args.checkpoint)  # one-line error before anything starts
    return CheckpointSource(args.checkpoint)


def _check_args(args: argparse.Namespace) -> None:
    from pih.errors import PihError

    from pih.io import check_file, check_folder

    if args.workers is not None and args.workers < 1:
        raise PihError(f"--workers must be >= 1, got {args.workers}")
    if args.json is not None:
        check_file(args.json, "--json")
        if args.json.exists() and not args.force:
            raise PihError(f"{args.json} already exists; use --force to overwrite it")
    if args.video is not None:
        check_folder(args.video, "--video")
    if args.hole not in ("auto", "fixed", "random"):
        raise PihError(f"unknown --hole {args.hole!r}; use fixed, random or auto")
    if args.conditions is not None:
        from pih.envs.conditions import get_conditions

        get_conditions(args.conditions)


def run(args: argparse.Namespace) -> int:
    """Evaluate as ``args`` say; write the record; print one summary line."""
    from pih.evaluate import EvalSettings, evaluate, resolve_hole, summary_line
    from pih.io import write_json

    _check_args(args)
    source = _source(args)
    env_config = _env_config(args.env_config)
    if args.conditions is not None:
        from pih.envs.conditions import env_config_for

        env_config = env_config_for(args.conditions, env_config or source.env_config())
    settings = EvalSettings(episodes=args.episodes, hole=resolve_hole(args.hole, source), seed=args.seed,
                            batch=args.batch, max_steps=args.max_steps, trace=args.trace)
    from pih.threads import parallel_workers

    workers = parallel_workers(args.workers)
    record = evaluate(source, settings, workers=workers, env_config=env_config, video_dir=args.video,
                      progress=not args.no_progress)
    if args.json is not None:
        write_json(args.json, record, compact=True, replace=args.force)  # never over another process's file
    where = f" -> {args.json}" if args.json is not None else ""
    print(f"{summary_line(record)} [{record['timing']['wall_s']:.1f} s]{where}")
    if args.video is not None:
        print(f"videos in {args.video}", file=sys.stderr)
    return 0
