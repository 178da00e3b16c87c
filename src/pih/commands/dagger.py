"""``pih dagger``: train a controller with DAgger (see :mod:`pih.dagger`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from pih.commands.train import add_training_options

    p = sub.add_parser(
        "dagger", help="train a controller with DAgger: roll it out, label with the expert, retrain",
        description="Round 0 trains on --data; each later round rolls out the previous round's controller "
                    "(executing the force-aware expert's action with probability beta), labels every visited "
                    "state with the expert, adds those episodes to the training split and retrains. Run again, "
                    "it keeps the finished rounds and continues an interrupted one.")
    p.add_argument("--out", type=Path, required=True, help="folder for round_<r>/ runs, data_<r>.hdf5 and dagger.json")
    add_training_options(p)
    p.add_argument("--rounds", type=int, default=3, help="rounds after round 0 (default 3)")
    p.add_argument("--episodes", type=int, default=200, help="rollouts per round (default 200)")
    p.add_argument("--beta", type=float, default=0.5,
                   help="probability of executing the expert's action in round 1 (default 0.5)")
    p.add_argument("--beta-decay", type=float, default=0.5, help="factor on beta per later round (default 0.5)")
    p.add_argument("--hole", default="fixed", choices=("fixed", "random"),
                   help="where the hole is in the rollouts (default fixed: at the training location, where demos "
                        "collected with the default --hole fixed were)")
    p.add_argument("--rollout-seed", type=int, default=0, help="seed of the rollouts' starts and mixture draws")
    p.add_argument("--workers", type=int, default=None, help="rollout processes (default: all cores)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the DAgger loop; print one line per round and a summary line; exit status 0."""
    from pih.commands.train import config_from_args, feature_threads, training_thread_limit
    from pih.dagger import DaggerConfig, run_dagger
    from pih.errors import PihError
    from pih.threads import parallel_workers
    from pih.train import train

    if args.workers is not None and args.workers < 1:
        raise PihError(f"--workers must be >= 1, got {args.workers}")
    tc = config_from_args(argparse.Namespace(**{**vars(args), "out": args.out / "round_0"}))
    cfg = DaggerConfig(train=tc, out=args.out, rounds=args.rounds, episodes=args.episodes, beta=args.beta,
                       beta_decay=args.beta_decay, hole=args.hole, seed=args.rollout_seed)
    threads = feature_threads(args)
    with training_thread_limit(args):
        record = run_dagger(cfg, workers=parallel_workers(args.workers), progress=not args.quiet,
                            train_fn=lambda c, progress: train(c, progress=progress, feature_threads=threads))
    for r in record["rounds"]:
        counts = ", ".join(f"{k} {v}" for k, v in r["rollout_outcomes"].items() if v) or "demos only"
        print(f"round {r['round']}: beta {r['beta']:.3g}, rollouts {counts}; "
              f"{r['rollout_samples']} labelled samples; valid {r['valid_loss']:.4g} mm^2 -> {r['run']}")
    print(f"dagger: {cfg.rounds} rounds, {cfg.episodes} rollouts each -> {args.out / f'round_{cfg.rounds}'}")
    return 0
