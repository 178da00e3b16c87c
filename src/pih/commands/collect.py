"""``pih collect``: record expert demonstrations into one HDF5 file (robomimic layout)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``collect`` and its options."""
    from pih import recipe

    p = subparsers.add_parser(
        "collect", help="collect expert demonstrations into an HDF5 file",
        description="Run the scripted expert (approach, align, insert), by default with DART noise injected into "
                    f"its executed actions ({recipe.NOISE_MM} mm; --noise 0 for the paper's clean demonstrations), "
                    "and record every step "
                    "(wrist image, F/T, tip position, action, phase) into one HDF5 file in robomimic's layout. "
                    "Interrupted runs keep their finished episodes; finish them with --resume.",
    )
    p.add_argument("--episodes", type=int, default=1000, help="number of episodes (default 1000, as the paper)")
    p.add_argument("--out", type=Path, default=Path("data/demos.hdf5"), help="output file (default data/demos.hdf5)")
    p.add_argument("--seed", type=int, default=0, help="collection seed; episode i's seed derives from (seed, i)")
    p.add_argument("--hole", default="fixed", help="fixed (training location, default) or random over the workspace")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--noise", metavar="SIGMA_MM", default=recipe.NOISE_MM,
                   help="inject zero-mean Gaussian noise into the executed actions (DART): one sigma in mm per "
                        "step for every axis, or x,y,z; the recorded actions stay the expert's clean labels "
                        f"(default: {recipe.NOISE_MM}, the recipe that met the remedies study's goal, pih.recipe; "
                        "0: the paper's clean demonstrations)")
    p.add_argument("--noise-episodes", type=float, default=None, metavar="FRACTION",
                   help="fraction of episodes that get noise (default 1)")
    p.add_argument("--noise-steps", type=float, default=None, metavar="FRACTION",
                   help="fraction of a noisy episode's steps that are perturbed (default 1)")
    p.add_argument("--expert", choices=("scripted", "force-aware"), default="scripted",
                   help="scripted: the paper's approach-align-insert demonstrator (default); force-aware: the same "
                        "moves from the measured state, plus backing off, yielding to the wall and re-aligning "
                        "when blocked (pih.force_expert)")
    p.add_argument("--conditions", default="ideal", metavar="NAME",
                   help="testbed conditions (pih.envs.conditions): ideal (default, today's testbed), noise (F/T "
                        "sensor realism), visual (domain randomisation), tilt (tilted peg, compliant grip), arm6 "
                        "(the 6-DoF arm), real (all of them); recorded in the env config")
    p.add_argument("--resume", action="store_true", help="finish an interrupted collection with the same settings")
    p.add_argument("--force", action="store_true", help="start over, replacing an existing output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Collect as ``args`` say; print the summary line; exit status 0."""
    from pih.data.demos import collect
    from pih.data.noise import NoiseInjection
    from pih.envs.conditions import IDEAL, env_config_for
    from pih.errors import PihError
    from pih.force_expert import ForceAwareConfig

    fractions = {"episodes": args.noise_episodes, "steps": args.noise_steps}
    given = {k: v for k, v in fractions.items() if v is not None}
    noise = NoiseInjection.from_cli(args.noise, **given)
    if given and not noise.active:
        if any(s > 0 for s in noise.sigma):
            zero = " and ".join(f"--noise-{k} 0" for k, v in given.items() if v == 0)
            raise PihError(f"{zero} perturbs no step; give a fraction above 0, or leave --noise out")
        raise PihError("--noise-episodes and --noise-steps need a --noise SIGMA_MM above 0")
    env_config = env_config_for(args.conditions)
    summary = collect(
        out=args.out, episodes=args.episodes, seed=args.seed, hole=args.hole, workers=args.workers,
        resume=args.resume, force=args.force, progress=not args.no_progress, noise=noise,
        expert_config=ForceAwareConfig() if args.expert == "force-aware" else None,
        env_config=None if args.conditions == IDEAL else env_config,
    )
    print(summary.line())
    return 0
