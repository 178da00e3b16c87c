"""``pih pretrain``: train (or find in the cache) the project's own ResNet18 encoder weights.

``--objective sim`` (default): the supervised pretext of :mod:`pih.policies.pretrain` (hole
position relative to the peg tip). ``--objective ssl``: the label-free SimCLR objective of
:mod:`pih.policies.pretrain_ssl`, on the same kind of rendered wrist images. Prints the weights
file on stdout and a one-line summary on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

OBJECTIVES = ("sim", "ssl")
"""Values of ``--objective``: the ``--encoder-weights`` names of the encoders this command builds."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pretrain", help="pre-train the 'sim' or 'ssl' ResNet18 encoder on rendered wrist images (cached)")
    p.add_argument("--objective", default="sim", metavar="|".join(OBJECTIVES),
                   help="sim: regress the hole position relative to the peg tip; ssl: self-supervised SimCLR, "
                        "no label (default sim)")
    p.add_argument("--seed", type=int, default=0, help="seed of the poses, the initial weights and the shuffling (default 0)")
    p.add_argument("--images", type=int, default=None, help="number of rendered training images (default 6000)")
    p.add_argument("--epochs", type=int, default=None, help="passes over the training images (default 5 sim, 2 ssl)")
    p.add_argument("--conditions", default=None, metavar="NAME",
                   help="sim only: render the pretext images under this condition set (pih.envs.conditions); a set "
                        "that randomises the look (visual, real) gets its own encoder, each image its own look, as "
                        "pih reproduce --conditions pre-trains it; the others use the ideal images (default: ideal)")
    p.add_argument("--force", action="store_true", help="retrain even when the weights are cached")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class Objective:
    """What ``pih pretrain`` needs of one objective's module."""

    default_config: Any
    ensure: Callable[..., Path]
    encoder_path: Callable[..., Path]
    read_sidecar: Callable[[Path], dict]
    summary_line: Callable[[dict], str]


def objective(name: str) -> Objective:
    """The functions of ``--objective name`` (:mod:`pih.policies.pretrain` or :mod:`pih.policies.pretrain_ssl`)."""
    from pih.errors import PihError

    if name == "sim":
        from pih.policies import pretrain as m

        return Objective(m.PretrainConfig(), m.ensure_sim_encoder, m.encoder_path, m.read_sidecar, m.summary_line)
    if name == "ssl":
        from pih.policies import pretrain_ssl as m

        return Objective(m.SslConfig(), m.ensure_ssl_encoder, m.encoder_path, m.read_sidecar, m.summary_line)
    raise PihError(f"--objective {name!r}: use one of {', '.join(OBJECTIVES)}")


def config_from_args(args: argparse.Namespace, chosen: Objective):
    """The objective's default config (:class:`PretrainConfig` or :class:`SslConfig`) with the given
    options applied (validated: PihError)."""
    changes = {k: getattr(args, k) for k in ("images", "epochs") if getattr(args, k) is not None}
    return dataclasses.replace(chosen.default_config, **changes)


def run(args: argparse.Namespace) -> int:
    from pih.policies.pretrain import is_cached

    chosen = objective(args.objective)
    config = config_from_args(args, chosen)
    where: dict[str, Any] = {}
    if args.conditions is not None:
        from pih.envs.conditions import get_conditions, pretext_env_config
        from pih.errors import PihError

        if args.objective != "sim":
            raise PihError("--conditions is for --objective sim (the ssl encoder is pre-trained on ideal images)")
        get_conditions(args.conditions)  # an unknown name is one line naming the valid ones
        where["env_config"] = pretext_env_config(args.conditions)
    cached = not args.force and is_cached(chosen.encoder_path(args.seed, config, **where))
    path = chosen.ensure(args.seed, progress=True, config=config, force=args.force, **where)
    if cached:
        print(f"cached {chosen.summary_line(chosen.read_sidecar(path))}", file=sys.stderr)
    print(path)
    return 0
