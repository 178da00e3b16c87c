"""``pih train``: fit one controller to a demonstration file (see :mod:`pih.train`).

Parsing imports no torch (the CLI stays quick for every command); flags left out take
:class:`pih.train.TrainConfig`'s defaults, which the help text quotes from :data:`DEFAULTS`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pih.train import TrainConfig

DEFAULTS = {"horizon": 1, "seed": 0, "encoder_weights": "sim", "epochs": 100, "batch_size": 256, "lr": 1e-3,
            "patience": 20, "select": "horizon", "augment": "none", "augment_copies": 4, "augment_pad": 4,
            "chunk": 1, "chunk_exec": "ensemble", "chunk_decay": 0.1}
"""TrainConfig's defaults as quoted by ``--help`` (a test keeps them equal)."""

_OPTIONAL = ("horizon", "seed", "encoder_weights", "eef", "epochs", "batch_size", "lr", "patience", "select",
             "input_conditioning", "augment", "augment_copies", "augment_pad", "chunk", "chunk_exec", "chunk_decay")
"""Flags passed to TrainConfig only when given."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a controller with the multi-step-ahead loss",
                       description="Train a behavioural-cloning controller on a pih demonstration file.")
    p.add_argument("--out", type=Path, required=True, help="run folder to write")
    add_training_options(p)
    p.add_argument("--conditions", default=None, metavar="NAME",
                   help="testbed conditions (pih.envs.conditions) the data must have been collected under; the run "
                        "inherits its data's set whether given or not (recorded in config.json's env_config), and "
                        "under a set that randomises the look (visual, real) --encoder-weights sim is the encoder "
                        "pre-trained on that set's images, as in `pih reproduce --conditions` (default: the data's)")
    p.add_argument("--finetune", action="store_true", help="train the image encoder end to end (CUDA when available)")
    p.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    p.add_argument("--force", action="store_true", help="replace an existing run in --out")
    p.set_defaults(func=run)


def add_training_options(p: argparse.ArgumentParser) -> None:
    """The flags that describe a training run (data, controller, loss, encoder, optimiser,
    threads), shared by ``pih train`` and ``pih dagger``."""
    from pih import recipe
    from pih.policies.registry import controller_names

    p.add_argument("--data", type=Path, required=True, help="demonstration file (HDF5) from `pih collect`")
    p.add_argument("--controller", default=recipe.CONTROLLER, metavar="NAME",
                   help=f"one of: {', '.join(controller_names())} (default: {recipe.CONTROLLER}, the recipe that "
                        "met the remedies study's goal, pih.recipe)")
    p.add_argument("--horizon", type=int, metavar="K",
                   help=f"K of the multi-step-ahead loss; K > 1 needs --eef (default: {DEFAULTS['horizon']})")
    p.add_argument("--seed", type=int,
                   help=f"seed of the initial weights and the shuffling (default: {DEFAULTS['seed']})")
    p.add_argument("--encoder-weights", metavar="WEIGHTS",
                   help="ResNet18 weights: sim, ssl, imagenet, random or a .pth/.safetensors file "
                        f"(default: {DEFAULTS['encoder_weights']})")
    p.add_argument("--eef", type=Path, metavar="DIR", help="run folder of a trained eef controller (needed for K > 1)")
    p.add_argument("--encoder-store", type=Path, metavar="DIR",
                   help="folder that keeps the frozen encoder once, as <sha256>.safetensors, for every run that "
                        "names it (default: the run folder itself)")
    p.add_argument("--epochs", type=int,
                   help=f"most epochs; the learning rate decays over them (default: {DEFAULTS['epochs']})")
    p.add_argument("--batch-size", type=int, help=f"samples per step (default: {DEFAULTS['batch_size']})")
    p.add_argument("--lr", type=float, help=f"initial Adam learning rate (default: {DEFAULTS['lr']})")
    p.add_argument("--patience", type=int,
                   help=f"stop after this many epochs without a better valid loss (default: {DEFAULTS['patience']})")
    p.add_argument("--select", choices=("horizon", "one_step"),
                   help="checkpoint selection: best valid loss under the run's K-step loss (horizon) or under the "
                        f"1-step loss (one_step) (default: {DEFAULTS['select']})")
    p.add_argument("--input-conditioning", choices=("none", "clip"),
                   help="clip: clamp each normalised F/T and tip input to the training split's range, so an unseen "
                        "force saturates instead of extrapolating (default: none, the paper's recipe)")
    p.add_argument("--augment", metavar="NAME",
                   help="shift: random shift of the training images (replicate padding, random crop back to the "
                        "image size, as DrQ); with the frozen encoder the features of --augment-copies shifted copies "
                        "of the training split are cached once and each sample uses, each epoch, its clean features "
                        "or one copy; with --finetune every batch is shifted afresh; validation, test and the "
                        f"trained policy see clean images (default: {DEFAULTS['augment']}, the paper's recipe)")
    p.add_argument("--augment-copies", type=int, metavar="C",
                   help="shifted copies of the training split whose features are cached, frozen encoder only; each "
                        f"costs one feature pass over the training images; needs --augment shift "
                        f"(default: {DEFAULTS['augment_copies']})")
    p.add_argument("--augment-pad", type=int, metavar="P",
                   help=f"largest shift in pixels, 1 to 30; needs --augment shift (default: {DEFAULTS['augment_pad']})")
    p.add_argument("--chunk", type=int, metavar="H",
                   help="action chunking (ACT-style): the head predicts the next H actions from one observation, "
                        "trained on the demonstration's next H labels (masked past its end); refused with "
                        "--horizon K > 1 (the chunk is its own window, no EEf) "
                        f"(default: {DEFAULTS['chunk']}, the paper's one-action head)")
    p.add_argument("--chunk-exec", choices=("ensemble", "receding"),
                   help="how a chunk is executed: ensemble (ACT's temporal ensembling: the network runs every step "
                        "and the step's action is the weighted mean of every still-valid prediction of it) or "
                        "receding (execute one prediction's H actions, then predict again: the network runs every "
                        f"H steps); needs --chunk > 1 (default: {DEFAULTS['chunk_exec']})")
    p.add_argument("--chunk-decay", type=float, metavar="M",
                   help="ACT's weight of temporal ensembling: w_i = exp(-M*i), i = 0 the oldest prediction "
                        "(positive M favours the older ones); needs --chunk > 1 and --chunk-exec ensemble "
                        f"(default: {DEFAULTS['chunk_decay']})")
    p.add_argument("--threads", type=int, metavar="N",
                   help="torch intra-op threads (default: 1 with the frozen encoder, where the small MLPs train "
                        "fastest on one thread and a busy machine does not slow them down, while features not yet "
                        "cached are computed on every core; torch's default with --finetune)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace) -> "TrainConfig":
    """The :class:`pih.train.TrainConfig` the parsed flags describe."""
    from pih.train import TrainConfig

    given = {k: getattr(args, k) for k in _OPTIONAL if getattr(args, k) is not None}
    if given.get("augment", "none") == "none" and ({"augment_copies", "augment_pad"} & given.keys()):
        from pih.errors import PihError

        raise PihError("--augment-copies and --augment-pad need --augment shift (without it nothing is shifted)")
    if given.get("input_conditioning") == "clip":
        from pih.errors import PihError
        from pih.policies.registry import get_controller

        spec = get_controller(args.controller)
        if not (spec.raw or spec.features):  # (a study's clip row for it is that network, bit for bit)
            raise PihError(f"--input-conditioning clip clamps the F/T and tip inputs, and {spec.name} reads neither "
                           "(it would train the same network); drop it or choose a controller that reads ft or ee")
    return TrainConfig(data=args.data, controller=args.controller, out=args.out,
                       finetune=getattr(args, "finetune", False), resume=getattr(args, "resume", False),
                       force=getattr(args, "force", False), encoder_store=args.encoder_store, **given)


def training_thread_limit(args: argparse.Namespace):
    """The training's thread count (``--threads``, else :func:`pih.threads.training_threads`) as a
    context manager for the command's work; the caller's count and environment come back after it."""
    import torch  # noqa: F401  (imported first, so the limit reaches its pool)

    from pih.errors import PihError
    from pih.threads import thread_limit, training_threads

    threads = args.threads if args.threads is not None else training_threads(getattr(args, "finetune", False))
    if threads is not None and threads < 1:
        raise PihError("--threads must be >= 1")
    return thread_limit(threads)


def feature_threads(args: argparse.Namespace) -> int | None:
    """Every core for the feature pass (large convolutions) unless ``--threads`` says otherwise."""
    from pih.threads import available_cores

    return None if args.threads is not None else available_cores()


def check_data_conditions(data: Path, name: str) -> None:
    """:class:`PihError` unless the demonstration file ``data`` was collected under the set ``name``."""
    from pih.data.demos import open_demos
    from pih.envs.conditions import check_collected_under, get_conditions

    get_conditions(name)  # an unknown name first, whatever the data
    with open_demos(data) as demos:
        env_config = demos.env_config
    check_collected_under(env_config, name, str(data))


def run(args: argparse.Namespace) -> int:
    """Train as ``args`` say; print the one-line summary; exit status 0."""
    from pih.io import read_json
    from pih.train import SUMMARY_FILE, train

    cfg = config_from_args(args)
    if args.conditions is not None:
        check_data_conditions(cfg.data, args.conditions)
    with training_thread_limit(args):
        out = train(cfg, progress=not args.quiet, feature_threads=feature_threads(args))
    s = read_json(out / SUMMARY_FILE, what="run summary")
    chunk = s.get("chunking")
    label = f"K={s['horizon']}" + (f" H={chunk['size']} ({chunk['execution']})" if chunk else "")
    print(f"trained {s['controller']} {label}: best epoch {s['best_epoch']}/{s['epochs_run']}, "
          f"valid {s['valid_loss']:.4g} {s['loss_unit']}, test {s['test_loss']:.4g} {s['loss_unit']} "
          f"(1-step {s['test_loss_1step']:.4g}), {s['train_seconds']:.1f} s -> {out}")
    return 0
