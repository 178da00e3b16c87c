"""Behavioural-cloning training of one controller with the multi-step-ahead loss (``pih train``).

:func:`train` takes a :class:`TrainConfig` and writes a run folder (``docs/ARCHITECTURE.md``):

- ``config.json``: the resolved config, the controller spec, the architecture, the encoder
  weights, the dataset's env config and fingerprint, the EEf used (K > 1), the ``chunking`` of a
  chunked head (H > 1), provenance.
- ``model.safetensors``: the best-on-validation :class:`~pih.policies.controllers.PolicyModule`
  (feature MLP, head, normalisation buffers; the encoder too when fine-tuned, else a frozen
  encoder is stored once by content, :mod:`pih.policies.encoder_store`), enough to act with
  that encoder file; its metadata repeats the
  train config, dataset fingerprint and provenance (:func:`model_metadata`).
- ``metrics.csv`` (per-epoch train/valid loss, mm^2), ``loss_curve.png``, ``summary.json`` (best
  epoch, valid and test loss; written last, it marks the run as finished).
- ``state.safetensors`` while running: model, best model, optimizer and shuffling RNG state after
  the last finished epoch (JSON bookkeeping in its metadata), written atomically every epoch so
  ``resume=True`` continues exactly where an interrupted run stopped; deleted at the end.

Action chunking (``chunk`` H > 1, :mod:`pih.policies.chunking`): the head predicts a_t .. a_{t+H-1}
from o_t and the loss is their mean squared error (mm^2) against the same demonstration's H
labels, masked past the episode's end (the K-step windows with K = H); it replaces the EEf
rollout, so H > 1 with K > 1 is refused. The 1-step loss is the chunk's first action's.

Training: the file's train split; normalisation statistics from it; Adam on the loss of
:mod:`pih.policies.losses` (mm^2) with a cosine learning-rate decay over ``epochs``; after every
epoch the valid-split loss, keeping the best weights and stopping after ``patience`` epochs
without improvement; the test-split loss of the best weights at the end (and, for comparison
across horizons, their 1-step loss). With the frozen encoder (default) the image features come from the
feature cache (:mod:`pih.data.features`) and training is a small MLP problem on in-memory
tensors; ``finetune=True`` trains the encoder too, on CUDA when available. ``augment="shift"``
randomly shifts the training images (:mod:`pih.data.augment`): with the frozen encoder every
training sample is drawn, each epoch, from its clean features and ``augment_copies`` cached
features of shifted copies; when fine-tuning, every batch is shifted afresh. Validation and test
always see the clean images, and the trained policy is the same kind of module either way.

Same config and data give the same weights (seeded initialisation and shuffling, one thread
count); torch's thread count is the caller's choice.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from pih.data import features as feats
from pih.data.augment import AUGMENTATIONS, DEFAULT_COPIES, DEFAULT_PAD, MAX_PAD, random_shift_torch
from pih.data.demos import SplitArrays
from pih.errors import PihError, is_integer
from pih.io import atomic_path, read_json, write_json, write_safetensors
from pih.optim import LeanAdam
from pih.policies.chunking import CHUNK_EXECUTIONS, DEFAULT_DECAY, ChunkSpec
from pih.policies.conditioning import INPUT_CONDITIONING
from pih.policies.controllers import ControllerNet, ControllerSpec, PolicyModule, build_net, get_controller
from pih.policies.encoder_store import store_encoder
from pih.policies.encoders import WEIGHT_CHOICES, EncoderWeights, ImageEncoder, file_sha256, resolve_encoder_weights
from pih.policies.losses import LOSS_UNIT, RolloutModel, freeze, per_sample_loss, predicted_window, windows
from pih.policies.policy import CONFIG_FILE, MODEL_FILE, RUN_FORMAT, RUN_FORMAT_VERSION, Policy
from pih.provenance import provenance

STATE_FILE = "state.safetensors"
SUMMARY_FILE = "summary.json"
METRICS_FILE = "metrics.csv"
PLOT_FILE = "loss_curve.png"
_RUN_FILES = (CONFIG_FILE, MODEL_FILE, STATE_FILE, SUMMARY_FILE, METRICS_FILE, PLOT_FILE)
_EVAL_BATCH = 4096


_INT_FIELDS = ("horizon", "seed", "epochs", "batch_size", "patience", "hidden", "augment_copies", "augment_pad",
               "chunk")
_REAL_FIELDS = ("lr", "lr_min_ratio", "weight_decay", "chunk_decay")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (the CLI's ``pih train`` flags)."""

    data: Path
    """Demonstration file (HDF5) written by ``pih collect``."""
    controller: str
    """Controller name, e.g. ``resnet+ft-feat`` or ``eef`` (see ``pih.policies.controllers``)."""
    out: Path
    """Run folder to create."""
    horizon: int = 1
    """K of the multi-step-ahead loss; K > 1 needs ``eef``."""
    seed: int = 0
    """Seed of the initial weights and of the shuffling."""
    encoder_weights: str = "sim"
    """ResNet18 weights: ``sim``, ``imagenet``, ``random`` or a .pth/.safetensors path."""
    eef: Path | None = None
    """Run folder of a trained ``eef`` controller, the rollout model for K > 1."""
    epochs: int = 100
    """Largest number of epochs (the learning rate follows a cosine over them)."""
    batch_size: int = 256
    """Samples per optimizer step."""
    lr: float = 1e-3
    """Adam learning rate of the first epoch."""
    lr_min_ratio: float = 0.01
    """Learning rate of the last epoch as a fraction of ``lr`` (cosine decay in between)."""
    weight_decay: float = 0.0
    """Adam L2 weight decay."""
    patience: int = 20
    """Stop after this many epochs without a better valid loss (:data:`pih.recipe.PATIENCE`)."""
    select: str = "horizon"
    """Checkpoint selection: ``horizon`` keeps the epoch with the best valid loss under the run's own
    K-step loss (eq. 2); ``one_step`` the best 1-step valid loss (eq. 1: how well the controller
    fits the demonstrated action a_t, the expert's label, which a noise-injected collection did not
    execute), the same for every K. Early stopping follows it too."""
    hidden: int = 256
    """Hidden width of the 2-layer head."""
    input_conditioning: str = "none"
    """``clip``: clamp each normalised low-dimensional input to the train split's range, so an
    unseen force saturates (:mod:`pih.policies.conditioning`); ``none``: the paper's recipe."""
    augment: str = "none"
    """``shift``: random shift of the training images (replicate padding, random crop back;
    :mod:`pih.data.augment`); with the frozen encoder each training sample is, each epoch, its
    clean features or one of ``augment_copies`` cached shifted copies, drawn from the seed's
    stream; with ``finetune`` every batch is shifted afresh. Evaluation sees clean images.
    ``none``: the paper's recipe."""
    augment_copies: int = DEFAULT_COPIES
    """Shifted copies of the train split whose features are cached (frozen encoder only)."""
    augment_pad: int = DEFAULT_PAD
    """Largest shift of ``augment``, pixels per axis (1 to 30; DrQ's 4; 0 shifts nothing and is refused)."""
    chunk: int = 1
    """Action chunking (ACT-style): the head predicts the next ``chunk`` actions from o_t, trained on
    the demonstration's next ``chunk`` labels (masked past its end); 1: the paper's one-action head.
    Needs ``horizon`` 1 (a chunk is its own window; no EEf rollout)."""
    chunk_exec: str = "ensemble"
    """How a chunk is executed (:mod:`pih.policies.chunking`): ``ensemble`` (ACT's temporal
    ensembling, the network every step) or ``receding`` (H actions, then predict again). Needs ``chunk`` > 1."""
    chunk_decay: float = DEFAULT_DECAY
    """ACT's ``M`` of temporal ensembling: weights ``exp(-M * i)``, i = 0 the oldest prediction.
    Needs ``chunk`` > 1 and ``chunk_exec`` ``ensemble``."""
    finetune: bool = False
    """Train the image encoder end to end (CUDA when available) instead of using cached features."""
    encoder_store: Path | None = None
    """Folder the frozen encoder is written to once, as ``<sha256>.safetensors``, and referenced
    from config.json (:mod:`pih.policies.encoder_store`); None: the run folder itself. A study
    shares ``OUT/encoders`` between its runs."""
    resume: bool = False
    """Continue the interrupted run in ``out`` (starts it when ``out`` does not exist)."""
    force: bool = False
    """Delete an existing run in ``out`` and start again."""

    def __post_init__(self) -> None:
        self._check_numbers()
        object.__setattr__(self, "data", Path(self.data))
        object.__setattr__(self, "out", Path(self.out))
        for name in ("eef", "encoder_store"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, Path(getattr(self, name)))
        checks = [
            (self.horizon >= 1, "horizon must be >= 1"), (self.epochs >= 1, "epochs must be >= 1"),
            (self.seed >= 0, f"seed must be >= 0, got {self.seed}"),
            (self.batch_size >= 1, "batch size must be >= 1"),
            (math.isfinite(self.lr) and self.lr > 0, "learning rate must be a finite number > 0"),
            (0 < self.lr_min_ratio <= 1, "lr_min_ratio must be in (0, 1]"),
            (self.weight_decay >= 0, "weight decay must be >= 0"), (self.patience >= 1, "patience must be >= 1"),
            (self.hidden >= 1, "hidden width must be >= 1"),
            (self.select in SELECTIONS, f"select must be one of {', '.join(SELECTIONS)}"),
            (self.input_conditioning in INPUT_CONDITIONING,
             f"input conditioning must be one of {', '.join(INPUT_CONDITIONING)}"),
            (self.augment in AUGMENTATIONS, f"augment must be one of {', '.join(AUGMENTATIONS)}, not {self.augment!r}"),
            (self.augment_copies >= 1, f"augment copies must be >= 1, not {self.augment_copies}"),
            (0 <= self.augment_pad <= MAX_PAD, f"augment pad must be 1 to {MAX_PAD} pixels, not {self.augment_pad}"),
            (self.augment == "none" or self.augment_pad != 0,
             f"augment pad 0 shifts nothing (every copy is the clean image); give 1 to {MAX_PAD} pixels"),
            *self._chunk_checks(),
            (not (self.resume and self.force), "use either resume or force, not both"),
        ]
        for ok, message in checks:
            if not ok:
                raise PihError(f"invalid training setting: {message}")

    def _check_numbers(self) -> None:
        """Integer fields as ``int`` (a numpy integer converted) and number fields as ``float``; anything
        else (``epochs=2.5``, a string, a bool) is a :class:`PihError`, before training writes a file."""
        for name, cast in (*((n, int) for n in _INT_FIELDS), *((n, float) for n in _REAL_FIELDS)):
            value = getattr(self, name)
            ok = is_integer(value) if cast is int else isinstance(value, numbers.Real) and not isinstance(value, bool)
            if not ok:
                what = "an integer" if cast is int else "a number"
                raise PihError(f"invalid training setting: {name} must be {what}, got {value!r}")
            object.__setattr__(self, name, cast(value))

    def _chunk_checks(self) -> list[tuple[bool, str]]:
        return [
            (self.chunk >= 1, "chunk must be >= 1"),  # an int: _check_numbers
            (self.chunk_exec in CHUNK_EXECUTIONS, f"chunk exec must be one of {', '.join(CHUNK_EXECUTIONS)}"),
            (math.isfinite(self.chunk_decay), "chunk decay must be a finite number"),
            (self.chunk == 1 or self.horizon == 1,
             f"chunk {self.chunk} with horizon {self.horizon} is refused: a chunked head predicts its own "
             "window and takes no EEf rollout (use horizon 1)"),
            (self.chunk != 1 or (self.chunk_exec, self.chunk_decay) == ("ensemble", DEFAULT_DECAY),
             "chunk exec and chunk decay need chunk > 1 (a chunk of 1 is executed as predicted)"),
            (self.chunk_exec == "ensemble" or self.chunk_decay == DEFAULT_DECAY,
             "chunk decay weighs temporal ensembling; receding horizon takes none"),
        ]

    @property
    def window(self) -> int:
        """Steps of the loss window: K of eq. 2, or the chunk H of a chunked head (one of them is 1)."""
        return max(self.horizon, self.chunk)

    @property
    def chunking(self) -> ChunkSpec:
        """The head's chunk and its execution, as config.json records it."""
        return ChunkSpec(self.chunk, self.chunk_exec, self.chunk_decay)

    def to_dict(self) -> dict:
        """JSON-ready dict of every field, paths as strings (config.json's ``train_config`` is this,
        less the options the run does not use)."""
        d = dataclasses.asdict(self)
        return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}


_NOT_COMPARED_ON_RESUME = ("data", "out", "resume", "force", "encoder_store")
SELECTIONS: tuple[str, ...] = ("horizon", "one_step")


# --------------------------------------------------------------------------- data
@dataclass
class SplitTensors:
    """One split in memory. ``x``: image features (N, 512) float32 (frozen encoder), images
    (N, H, W, 3) uint8 (finetune) or None (no image, or kept only as :attr:`net_inputs`);
    ``ft`` (N, 6); ``ee`` (N, 3) m; ``actions`` (N, 3) m;
    ``index`` (N, K) targets' rows and ``mask`` (N, K) their validity (see ``losses.windows``;
    K is the run's loss window, the chunk H for a chunked head)."""

    x: torch.Tensor | None
    ft: torch.Tensor | None
    ee: torch.Tensor | None
    actions: torch.Tensor
    index: torch.Tensor
    mask: torch.Tensor
    net_inputs: tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None] | None = None
    """``(image, ft, ee)`` already through the controller's normalisers (and clamps), (N, w) each,
    None where it reads nothing (:func:`with_net_inputs`); when set, the network is run on these
    rows (:meth:`ControllerNet.forward_normalized`) instead of on ``x``, ``ft``, ``ee``; ``ee`` stays
    the raw position the EEf rollout starts from."""

    def __len__(self) -> int:
        return len(self.actions)

    def to(self, device: torch.device) -> "SplitTensors":
        """The split with every tensor on ``device``."""
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        net_inputs = None if self.net_inputs is None else tuple(move(t) for t in self.net_inputs)
        return dataclasses.replace(self, **{f.name: move(getattr(self, f.name)) for f in dataclasses.fields(self)
                                            if f.name != "net_inputs"}, net_inputs=net_inputs)


def with_net_inputs(split: SplitTensors, net: ControllerNet) -> SplitTensors:
    """``split`` with :attr:`SplitTensors.net_inputs` from ``net``'s normalisers as they are now
    (no gradients), its raw image features dropped (``x`` None; ``ft`` and ``ee`` stay: the EEf
    rollout starts from the raw ee). Normalising a split once instead of every batch of every epoch
    is the same elementwise arithmetic, so the same bits; the split then belongs to ``net``
    (another network's statistics would not be applied)."""
    with torch.no_grad():
        inputs = net.normalize_inputs({"image": split.x, "ft": split.ft, "ee": split.ee})
    return dataclasses.replace(split, x=None, net_inputs=(inputs["image"], inputs["ft"], inputs["ee"]))


@dataclass
class TrainingData:
    splits: dict[str, SplitTensors]
    stats: dict[str, torch.Tensor]
    """Train-split tensors the normalisers are fitted on (``image`` features, ``ft``, ``ee``, ``action``)."""
    train_versions: torch.Tensor | None = None
    """(C + 1, N, 512) float32: the train split's clean features (version 0) and those of its C
    cached shifted copies; None without augmentation of cached features."""
    net_versions: torch.Tensor | None = None
    """:attr:`train_versions` through the controller's image normaliser, which then replaces them
    (:func:`normalise_once`; :func:`epoch_train_split` draws from it when the train split carries
    :attr:`SplitTensors.net_inputs`)."""


def array_keys(spec: ControllerSpec, cfg: TrainConfig) -> list[str]:
    """The per-step arrays a run of ``spec`` under ``cfg`` reads from the file."""
    keys = [k for k in ("ft", "ee") if k in spec.keys]
    if cfg.horizon > 1 and "ee" not in keys:
        keys.append("ee")  # the rollout starts from the measured ee
    return keys + ["actions"] + (["image"] if cfg.finetune and spec.image else [])


def load_data(cfg: TrainConfig, spec: ControllerSpec, dataset: feats.Dataset, weights: EncoderWeights | None,
              encoder: ImageEncoder | None, fingerprint: str, progress: bool,
              feature_threads: int | None = None) -> TrainingData:
    """The three splits as tensors, with cached image features (frozen encoder; computed on
    ``feature_threads`` torch threads when not cached) or raw images (finetune), their K-step
    windows, and the train-split tensors for normalisation."""
    cached = (feats.image_features(cfg.data, weights, encoder, fingerprint, progress, threads=feature_threads)
              if spec.image else None)
    splits = {}
    for name, read in dataset.splits.items():
        features = feats.split_features(cached, read.demos) if cached is not None else None
        splits[name] = _to_split_tensors(read, features, cfg)
    train = splits["train"]
    image_stats = feats.split_features(cached, dataset.splits["train"].demos) if cached is not None else None
    versions = (_train_versions(cfg, dataset, weights, encoder, fingerprint, progress, feature_threads, train.x)
                if augmentation_record(cfg, spec) is not None and not cfg.finetune else None)
    return TrainingData(splits, {"ft": train.ft, "ee": train.ee, "action": train.actions, "image": image_stats},
                        versions)


def _train_versions(cfg: TrainConfig, dataset: feats.Dataset, weights: EncoderWeights, encoder: ImageEncoder | None,
                    fingerprint: str, progress: bool, threads: int | None, clean: torch.Tensor) -> torch.Tensor:
    """:attr:`TrainingData.train_versions`: ``clean`` (N, 512) stacked on the cached features of
    the train split's shifted copies (computed once per file, weights, pad and copy)."""
    copies = feats.augmented_image_features(cfg.data, weights, cfg.augment_copies, cfg.augment_pad, encoder,
                                            fingerprint, progress, threads=threads)
    demos = dataset.splits["train"].demos
    return torch.stack([clean, *(feats.split_features(copy, demos) for copy in copies)])


def epoch_train_split(data: TrainingData, generator: torch.Generator) -> SplitTensors:
    """The train split one epoch trains on: as it is without cached copies; else each sample's
    image features drawn uniformly from its C + 1 versions (one ``randint`` of N from
    ``generator``, the run's shuffling stream, before the epoch's shuffle). A normalised train
    split (:func:`normalise_once`) draws the same rows from :attr:`TrainingData.net_versions`
    into its ``net_inputs``."""
    train = data.splits["train"]
    normalised = train.net_inputs is not None
    if normalised and data.train_versions is not None and data.net_versions is None:
        raise ValueError("a normalised train split draws from net_versions (normalise_once), not raw versions")
    versions = data.net_versions if normalised else data.train_versions
    if versions is None:
        return train
    choice = torch.randint(0, len(versions), (len(train),), generator=generator).to(versions.device)
    drawn = versions[choice, torch.arange(len(train), device=versions.device)]
    if normalised:
        return dataclasses.replace(train, net_inputs=(drawn, *train.net_inputs[1:]))
    return dataclasses.replace(train, x=drawn)


def _to_split_tensors(read: SplitArrays, features: torch.Tensor | None, cfg: TrainConfig) -> SplitTensors:
    arrays = {k: torch.from_numpy(v) for k, v in read.arrays.items()}
    index, mask = windows(torch.from_numpy(np.diff(read.starts)), cfg.window)
    x = arrays.get("image") if cfg.finetune else features
    return SplitTensors(x, arrays.get("ft"), arrays.get("ee"), arrays["actions"].float(), index, mask)


# --------------------------------------------------------------------------- loss
Predictor = Callable[[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None], torch.Tensor]
"""A network on a split's raw ``(x, ft, ee)`` rows; on a split with ``net_inputs`` it must be the
:class:`ControllerNet` they were normalised for (its ``forward_normalized`` is called)."""


ImageAugment = Callable[[torch.Tensor], torch.Tensor]
"""A training batch's images (B, H, W, 3) uint8 -> augmented images of the same shape."""


def batch_loss(model: Predictor, split: SplitTensors, rows: torch.Tensor, horizon: int,
               eef: RolloutModel | None, augment: ImageAugment | None = None) -> torch.Tensor:
    """Per-sample loss (B,) mm^2 of ``rows`` (1-d long, B row indices) of ``split`` over a window
    of ``horizon`` steps: eq. 2 (one predicted action rolled out by ``eef``), or a chunked head's
    first ``horizon`` actions; ``augment`` (training only, raw images) applied to the rows' images."""
    return _window_loss(_predict(model, split, rows, augment), split, rows, horizon, eef)


def _predict(model: Predictor, split: SplitTensors, rows: torch.Tensor | slice,
             augment: ImageAugment | None = None) -> torch.Tensor:
    """The model's output for ``rows`` of ``split``: on its normalised inputs when the split has
    them (``model`` is then the :class:`ControllerNet` they were normalised for), else on the raw
    ones (``augment`` applied to the images)."""
    pick = lambda t: None if t is None else _rows(t, rows)  # noqa: E731
    if split.net_inputs is not None:
        if augment is not None:
            raise ValueError("augment shifts raw images; a normalised split has none")
        image, ft, ee = (pick(t) for t in split.net_inputs)
        return model.forward_normalized({"image": image, "ft": ft, "ee": ee})
    x = pick(split.x)
    return model(augment(x) if augment is not None and x is not None else x, pick(split.ft), pick(split.ee))


def _rows(t: torch.Tensor, rows: torch.Tensor | slice) -> torch.Tensor:
    """``t[rows]``: a slice's view, or a gathered copy of the rows of a 1-d long ``rows``
    (``index_select``: 17 against 51 us for 256 rows of 512 features)."""
    return t[rows] if isinstance(rows, slice) else t.index_select(0, rows)


def _window_loss(prediction: torch.Tensor, split: SplitTensors, rows: torch.Tensor | slice, horizon: int,
                 eef: RolloutModel | None) -> torch.Tensor:
    """Per-sample loss (B,) mm^2 of the model's ``prediction`` for ``rows`` of ``split``."""
    index, mask = _rows(split.index, rows)[:, :horizon], _rows(split.mask, rows)[:, :horizon]
    ee = _rows(split.ee, rows) if horizon > 1 and prediction.dim() == 2 else None
    target = split.actions.index_select(0, index.reshape(-1)).view(*index.shape, split.actions.shape[-1])
    return per_sample_loss(predicted_window(prediction, ee, horizon, eef), target, mask)


def evaluate(model: torch.nn.Module, split: SplitTensors, horizon: int, eef: RolloutModel | None,
             batch: int = _EVAL_BATCH) -> float:
    """Mean per-sample loss (mm^2) over a whole split, in eval mode without gradients."""
    return evaluate_windows(model, split, horizon, eef, batch)[0]


def evaluate_windows(model: torch.nn.Module, split: SplitTensors, horizon: int, eef: RolloutModel | None,
                     batch: int = _EVAL_BATCH) -> tuple[float, float]:
    """Mean per-sample loss (mm^2) over a whole split under the ``horizon``-step window and under
    the 1-step window, from one forward pass per batch (eval mode, no gradients): the same
    numbers as two :func:`evaluate` calls, the network run once."""
    was_training = model.training
    model.eval()
    total, one_step = 0.0, 0.0
    with torch.no_grad():
        for start in range(0, len(split), batch):
            rows = slice(start, min(start + batch, len(split)))
            prediction = _predict(model, split, rows)
            total += float(_window_loss(prediction, split, rows, horizon, eef).sum())
            if horizon > 1:
                one_step += float(_window_loss(prediction, split, rows, 1, None).sum())
    model.train(was_training)
    return total / len(split), (total if horizon == 1 else one_step) / len(split)


def train_epoch(model: torch.nn.Module, optimizer: torch.optim.Optimizer, split: SplitTensors, cfg: TrainConfig,
                eef: RolloutModel | None, generator: torch.Generator, augment: ImageAugment | None = None) -> float:
    """One pass over ``split`` in a seeded random order; returns the mean training loss (mm^2).
    ``augment``: applied to every batch's images (fine-tuning with augmentation)."""
    model.train()
    order = torch.randperm(len(split), generator=generator).to(split.actions.device)
    total = 0.0
    for start in range(0, len(split), cfg.batch_size):
        rows = order[start:start + cfg.batch_size]
        loss = batch_loss(model, split, rows, cfg.window, eef, augment).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += float(loss.detach()) * len(rows)
    return total / len(split)


# --------------------------------------------------------------------------- run folder
def _prepare_out_dir(cfg: TrainConfig) -> bool:
    """Check ``cfg.out`` against resume/force and clean a killed write's leftovers; True when it
    holds a run that ``--force`` replaces (deleted by the caller once every input has loaded, so a
    refused new run never costs the old one)."""
    from pih.io import check_folder, remove_stale_in

    out = cfg.out  # checked by train() before it locked the folder
    if cfg.encoder_store is not None:
        check_folder(cfg.encoder_store, "--encoder-store")
    remove_stale_in(out)  # a kill during a write leaves only temporary files: they hold nothing
    occupied = out.is_dir() and any(out.iterdir())
    if not occupied:
        return False
    if cfg.resume:
        if not (out / CONFIG_FILE).is_file():
            raise PihError(f"cannot resume {out}: it holds no {CONFIG_FILE} (not a pih run folder)")
        return False
    if not cfg.force:
        raise PihError(f"{out} already exists; pass --resume to continue that run or --force to replace it")
    if not any((out / f).exists() for f in _RUN_FILES):
        raise PihError(f"{out} is not a pih run folder; refusing to delete it (choose another --out)")
    return True


def _load_eef(cfg: TrainConfig, env_config: dict) -> tuple[ControllerNet | None, dict | None]:
    """The frozen EEf network (K > 1 only) and its record for config.json."""
    if cfg.horizon == 1:
        return None, None
    if cfg.eef is None:
        raise PihError(f"--horizon {cfg.horizon} needs the EEf model: train `--controller eef --horizon 1` "
                       "first, then pass --eef RUN_DIR")
    if not cfg.eef.is_dir():
        raise PihError(f"--eef {cfg.eef} does not exist; train the rollout model first (`pih train --controller eef "
                       "--horizon 1 --out DIR`) and pass that DIR")
    policy = Policy.load(cfg.eef)
    if policy.chunking.size > 1:
        raise PihError(f"--eef {cfg.eef} has a chunked head (chunk {policy.chunking.size}); the rollout model "
                       "predicts one action (train it without --chunk)")
    if policy.spec.keys != ("ee",):
        raise PihError(f"--eef {cfg.eef} is a {policy.spec.name} controller; the rollout model must read ee only "
                       "(train --controller eef)")
    if policy.env_config != env_config:
        raise PihError(f"--eef {cfg.eef} was trained on data from another environment config than {cfg.data}")
    record = {"run": str(cfg.eef), "controller": policy.spec.name,
              "model_sha256": file_sha256(cfg.eef / MODEL_FILE),
              "dataset_fingerprint": policy.config.get("dataset", {}).get("fingerprint")}
    return freeze(policy.module.net), record


def as_rollout_model(net: ControllerNet | None) -> RolloutModel | None:
    """The EEf network as the rollout model of the loss: ee (B, 3) m -> action (B, 3) m."""
    if net is None:
        return None
    return lambda ee: net(None, None, ee)


def _resolved_config(cfg: TrainConfig, spec: ControllerSpec) -> dict:
    d = cfg.to_dict()
    d["eef"] = d["eef"] if cfg.horizon > 1 else None
    d["encoder_weights"] = cfg.encoder_weights if spec.image else None
    d["finetune"] = cfg.finetune and spec.image
    if cfg.input_conditioning == "none":  # the paper's recipe: configs as before this option
        d.pop("input_conditioning")
    if augmentation_record(cfg, spec) is None:  # likewise; and nothing to augment without an image
        for key in ("augment", "augment_copies", "augment_pad"):
            d.pop(key)
    elif d["finetune"]:  # shifted per batch: no copies
        d.pop("augment_copies")
    if cfg.chunk == 1:  # the one-action head: configs as before chunking
        for key in ("chunk", "chunk_exec", "chunk_decay"):
            d.pop(key)
    elif cfg.chunk_exec != "ensemble":
        d["chunk_decay"] = None
    return d


def augmentation_record(cfg: TrainConfig, spec: ControllerSpec) -> dict | None:
    """The ``augmentation`` block of config.json and summary.json; None when nothing is augmented
    (``augment="none"`` or a controller without an image)."""
    if cfg.augment == "none" or not spec.image:
        return None
    record = {"name": cfg.augment, "pad": cfg.augment_pad, "padding": "replicate", "splits": ["train"]}
    if cfg.finetune:
        return record | {"applied": "per_batch"}
    return record | {"applied": "cached_copies", "copies": cfg.augment_copies}


def _run_header(cfg: TrainConfig, spec: ControllerSpec, fingerprint: str, weights: EncoderWeights | None,
                eef_record: dict | None, env_config: dict) -> dict:
    """The content of config.json (an ``augmentation`` block after ``encoder`` only when augmenting)."""
    augmentation = augmentation_record(cfg, spec)
    return {
        "format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION,
        "train_config": _resolved_config(cfg, spec),
        "controller": spec.to_dict(),
        "architecture": {"hidden": cfg.hidden, "head_layers": 2,
                         **({"input_conditioning": cfg.input_conditioning} if cfg.input_conditioning != "none" else {})},
        "encoder": None if weights is None else {"weights": weights.spec, "weights_id": weights.weights_id,
                                                 "finetune": cfg.finetune},
        **({"augmentation": augmentation} if augmentation is not None else {}),
        "loss": _loss_record(cfg),
        "dataset": {"path": str(cfg.data), "fingerprint": fingerprint},
        "eef": eef_record,
        **({"chunking": cfg.chunking.to_dict()} if cfg.chunk > 1 else {}),
        "env_config": env_config,
        "provenance": provenance(),
    }


def _loss_record(cfg: TrainConfig) -> dict:
    """config.json's ``loss``: the horizon K, the unit and the equation (and the chunk H of a chunked head)."""
    if cfg.chunk == 1:
        return {"horizon": cfg.horizon, "unit": LOSS_UNIT,
                "equation": "paper eq. 2 (K=1: eq. 1), windows masked at episode ends"}
    return {"horizon": cfg.horizon, "chunk": cfg.chunk, "unit": LOSS_UNIT,
            "equation": "chunk: mean over the H-step window of ||a^_{t+k} - a_{t+k}||^2 (all H from o_t, no EEf), "
                        "masked at episode ends"}


_COMPARED_BY_CONTENT = ("encoder_weights", "eef")
"""Paths a resume compares by what they hold (``weights_id``, the EEf's ``model_sha256``), not by
how they are spelled: the same file named from another folder is the same run."""


def _comparable(header: dict) -> dict:
    tc = {k: v for k, v in header["train_config"].items()
          if k not in _NOT_COMPARED_ON_RESUME and k not in _COMPARED_BY_CONTENT}
    eef = header.get("eef") or {}
    return {"train_config": tc, "fingerprint": header["dataset"]["fingerprint"],
            "weights_id": (header.get("encoder") or {}).get("weights_id"), "eef": eef.get("model_sha256")}


class ResumeRefused(PihError):
    """``resume=True`` on a run started with other settings; ``changed`` names them (train config
    keys, ``fingerprint``, ``weights_id``, ``eef``)."""

    def __init__(self, message: str, changed: list[str]) -> None:
        super().__init__(message)
        self.changed = changed


def _check_resumable(out: Path, header: dict) -> None:
    old = read_json(out / CONFIG_FILE, what="run config")
    try:
        before, now = _comparable(old), _comparable(header)
    except (KeyError, TypeError, AttributeError) as exc:
        raise PihError(f"{out / CONFIG_FILE} is not a pih run config; use --force to replace the run") from exc
    if before != now:
        diff = sorted(k for k in {**before["train_config"], **now["train_config"]}
                      if before["train_config"].get(k) != now["train_config"].get(k))
        diff += [k for k in ("fingerprint", "weights_id", "eef") if before[k] != now[k]]
        raise ResumeRefused(f"cannot resume {out}: it was started with other settings ({', '.join(diff)}); "
                            "use --force to restart", diff)


# --------------------------------------------------------------------------- state
@dataclass
class LoopState:
    """Bookkeeping of the epochs done so far."""

    epoch: int = 0
    best_epoch: int = 0
    best_valid: float = math.inf
    history: list[dict] = field(default_factory=list)

    def done(self, cfg: TrainConfig) -> bool:
        """Whether training is over: ``cfg.epochs`` epochs run, or ``cfg.patience`` epochs since the best one."""
        return self.epoch >= cfg.epochs or self.epoch - self.best_epoch >= cfg.patience


def _save_state(out: Path, model: torch.nn.Module, best: dict[str, torch.Tensor], optimizer: torch.optim.Optimizer,
                generator: torch.Generator, loop: LoopState) -> None:
    tensors = {f"model/{k}": v for k, v in model.state_dict().items()}
    tensors.update({f"best/{k}": v for k, v in best.items()})
    opt = optimizer.state_dict()
    for i, slots in opt["state"].items():
        tensors.update({f"optim/{i}/{name}": torch.as_tensor(v) for name, v in slots.items()})
    tensors["rng"] = generator.get_state()
    meta = {"loop": json.dumps(dataclasses.asdict(loop)), "optim_slots": json.dumps(sorted(opt["state"]))}
    write_safetensors(out / STATE_FILE, {k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata=meta)


def _load_state(out: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                generator: torch.Generator) -> tuple[LoopState, dict[str, torch.Tensor]]:
    from safetensors import safe_open

    device = next(model.parameters()).device
    with safe_open(str(out / STATE_FILE), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model/")})
    best = {k[5:]: v.to(device) for k, v in tensors.items() if k.startswith("best/")}
    slots: dict[int, dict[str, torch.Tensor]] = {int(i): {} for i in json.loads(meta["optim_slots"])}
    for k, v in tensors.items():
        if k.startswith("optim/"):
            _, i, name = k.split("/", 2)
            slots[int(i)][name] = v
    optimizer.load_state_dict({"state": slots, "param_groups": optimizer.state_dict()["param_groups"]})
    generator.set_state(tensors["rng"])
    return LoopState(**json.loads(meta["loop"])), best


def _write_metrics(out: Path, history: list[dict]) -> None:
    lines = ["epoch,lr,train_loss,valid_loss,valid_loss_1step,seconds"]
    lines += [f"{h['epoch']},{h['lr']:.6g},{h['train_loss']:.9g},{h['valid_loss']:.9g},"
              f"{h.get('valid_loss_1step', h['valid_loss']):.9g},{h['seconds']:.3f}" for h in history]
    with atomic_path(out / METRICS_FILE) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def plot_loss_curve(out: Path, history: list[dict], best_epoch: int, title: str) -> None:
    """``loss_curve.png``: train and valid loss (mm^2, log scale) per epoch, best epoch marked."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    epochs = [h["epoch"] for h in history]
    ax.plot(epochs, [h["train_loss"] for h in history], label="train")
    ax.plot(epochs, [h["valid_loss"] for h in history], label="valid")
    ax.axvline(best_epoch, color="grey", linestyle=":", label=f"best (epoch {best_epoch})")
    ax.set(xlabel="epoch", ylabel=f"loss ({LOSS_UNIT})", yscale="log", title=title)
    ax.legend()
    fig.tight_layout()
    with atomic_path(out / PLOT_FILE) as tmp:
        fig.savefig(tmp, format="png")


# --------------------------------------------------------------------------- the run
@dataclass
class _Run:
    """What the epoch loop works on."""

    cfg: TrainConfig
    spec: ControllerSpec
    model: torch.nn.Module
    """ControllerNet on cached features, or the whole PolicyModule when fine-tuning."""
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    data: TrainingData
    eef_net: ControllerNet | None
    augment: ImageAugment | None = None
    """The per-batch image augmentation (fine-tuning with ``augment``), else None."""

    @property
    def eef(self) -> RolloutModel | None:
        return as_rollout_model(self.eef_net)

    @property
    def finetune(self) -> bool:
        return isinstance(self.model, PolicyModule)


def _device(cfg: TrainConfig, spec: ControllerSpec) -> torch.device:
    return torch.device("cuda" if cfg.finetune and spec.image and torch.cuda.is_available() else "cpu")


def _build_model(cfg: TrainConfig, spec: ControllerSpec, encoder: ImageEncoder | None,
                 data: TrainingData) -> torch.nn.Module:
    net = build_net(spec, cfg.seed, cfg.hidden, cfg.input_conditioning, cfg.chunk)
    net.fit_normalizers(data.stats)
    if cfg.finetune and spec.image:
        return PolicyModule(spec, encoder, net)
    return net


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig, device: torch.device) -> torch.optim.Optimizer:
    """The run's Adam (``cfg.lr``, L2 ``cfg.weight_decay``) over ``model``'s parameters: the fused
    kernel on CPU and CUDA (one kernel a step, ~1.4x the optimizer step); on CPU it is called
    without Adam's per-step Python bookkeeping (:class:`pih.optim.LeanAdam`: the same bits, 1.07x
    a K = 1 epoch), on CUDA through Adam's own step."""
    return LeanAdam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=device.type in ("cpu", "cuda"))


def _make_run(cfg: TrainConfig, spec: ControllerSpec, dataset: feats.Dataset, weights: EncoderWeights | None,
              encoder: ImageEncoder | None, eef_net: ControllerNet | None, fingerprint: str, progress: bool,
              feature_threads: int | None) -> _Run:
    device = _device(cfg, spec)
    data = load_data(cfg, spec, dataset, weights, encoder, fingerprint, progress, feature_threads)
    model = _build_model(cfg, spec, encoder, data).to(device)
    data.splits = {k: v.to(device) for k, v in data.splits.items()}
    if data.train_versions is not None:
        data.train_versions = data.train_versions.to(device)
    optimizer = make_optimizer(model, cfg, device)
    generator = torch.Generator().manual_seed(cfg.seed)
    return _Run(cfg, spec, model, optimizer, generator, data, eef_net.to(device) if eef_net is not None else None,
                _batch_augment(cfg, spec, generator))


def normalise_once(run: _Run) -> None:
    """A cached-feature run (``run.model`` a :class:`ControllerNet`): every split, and the
    augmentation's versions, through the network's normalisers once (:func:`with_net_inputs`;
    the raw features are dropped). Called once the network's buffers are final for the run, after a
    resume has loaded its state; a fine-tuning run (a :class:`PolicyModule` on images) is left as it is."""
    if not isinstance(run.model, ControllerNet) or run.data.splits["train"].net_inputs is not None:
        return
    data = run.data
    data.splits = {k: with_net_inputs(v, run.model) for k, v in data.splits.items()}
    if data.train_versions is not None:
        with torch.no_grad():
            data.net_versions = run.model.normalize_inputs({"image": data.train_versions, "ft": None, "ee": None})["image"]
        data.train_versions = None


def _batch_augment(cfg: TrainConfig, spec: ControllerSpec, generator: torch.Generator) -> ImageAugment | None:
    """Random shift of each fine-tuning batch, offsets from the run's ``generator``; None otherwise."""
    if not cfg.finetune or augmentation_record(cfg, spec) is None:
        return None
    return lambda images: random_shift_torch(images, cfg.augment_pad, generator)


def learning_rate(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of epoch ``epoch`` (1-based): cosine from ``lr`` to ``lr * lr_min_ratio``."""
    progress = (epoch - 1) / max(1, cfg.epochs - 1)
    return cfg.lr * (cfg.lr_min_ratio + (1 - cfg.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def _epoch(run: _Run, loop: LoopState, best: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Train one epoch, validate, update ``loop``; returns the best weights so far."""
    start = time.perf_counter()
    for group in run.optimizer.param_groups:
        group["lr"] = learning_rate(run.cfg, loop.epoch + 1)
    train = epoch_train_split(run.data, run.generator)
    train_loss = train_epoch(run.model, run.optimizer, train, run.cfg, run.eef, run.generator, run.augment)
    valid = run.data.splits["valid"]
    valid_loss, valid_1step = evaluate_windows(run.model, valid, run.cfg.window, run.eef)
    score = valid_1step if run.cfg.select == "one_step" else valid_loss
    loop.epoch += 1
    loop.history.append({"epoch": loop.epoch, "lr": run.optimizer.param_groups[0]["lr"],
                         "train_loss": train_loss, "valid_loss": valid_loss, "valid_loss_1step": valid_1step,
                         "seconds": time.perf_counter() - start})
    if score < loop.best_valid:
        loop.best_valid, loop.best_epoch = score, loop.epoch
        best = {k: v.detach().clone() for k, v in run.model.state_dict().items()}
    return best


def _checkpoint_epoch(out: Path, run: _Run, loop: LoopState, best: dict[str, torch.Tensor]) -> None:
    """Persist the state after an epoch (atomically) so an interrupted run can resume."""
    _save_state(out, run.model, best, run.optimizer, run.generator, loop)
    _write_metrics(out, loop.history)


def _run_epochs(run: _Run, loop: LoopState, best: dict[str, torch.Tensor], progress: bool) -> dict[str, torch.Tensor]:
    from tqdm import tqdm

    bar = tqdm(total=run.cfg.epochs, initial=loop.epoch, desc=f"train {run.spec.name} {_label(run.cfg)}",
               unit="epoch", disable=not progress, leave=False)
    with bar:
        while not loop.done(run.cfg):
            best = _epoch(run, loop, best)
            _checkpoint_epoch(run.cfg.out, run, loop, best)
            last = loop.history[-1]
            bar.set_postfix(train=f"{last['train_loss']:.4g}", valid=f"{last['valid_loss']:.4g}", best=loop.best_epoch)
            bar.update(1)
    return best


def _final_module(run: _Run, best: dict[str, torch.Tensor], encoder: ImageEncoder | None) -> PolicyModule:
    """The best weights on the CPU as the whole :class:`PolicyModule` (eval mode)."""
    run.model.load_state_dict(best)
    model = run.model.cpu()
    if isinstance(model, PolicyModule):
        return model.eval()
    return PolicyModule(run.spec, encoder, model).eval()


def _test_losses(run: _Run, module: PolicyModule) -> dict[str, float]:
    """Test-split loss of the best weights under the run's window (K or H) and 1-step (mm^2), on the CPU."""
    split = run.data.splits["test"].to(torch.device("cpu"))
    model = module if run.finetune else module.net
    eef = as_rollout_model(run.eef_net.cpu() if run.eef_net is not None else None)
    test_loss, test_1step = evaluate_windows(model, split, run.cfg.window, eef)
    return {"test_loss": test_loss, "test_loss_1step": test_1step}


def model_metadata(spec: ControllerSpec, cfg: TrainConfig, fingerprint: str,
                   content: Mapping[str, str | None] | None = None) -> dict[str, str]:
    """The metadata of ``model.safetensors``: one key, ``pih``, holding sorted JSON of the format,
    the controller, the settings that decide the weights (the resolved train config, seed
    included, without paths and resume/force), the dataset fingerprint and the provenance of the
    process that wrote them, so a weights file copied out of its run folder still says what
    produced it. One key because safetensors writes a metadata map in hash order; so two
    identical runs write identical bytes, wherever their folders are. ``content``: what the
    path-valued settings hold (``encoder_weights``: the weights id, ``eef``: the EEf's SHA-256),
    recorded instead of the paths (a weights file named by its path, the EEf's run folder)."""
    settings = {k: v for k, v in _resolved_config(cfg, spec).items() if k not in _NOT_COMPARED_ON_RESUME}
    content = content or {}
    if settings.get("eef") is not None:
        settings["eef"] = content.get("eef")
    if settings.get("encoder_weights") not in (None, *WEIGHT_CHOICES):
        settings["encoder_weights"] = content.get("encoder_weights")
    info = {"format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION, "controller": spec.name,
            "train_config": settings, "dataset_fingerprint": fingerprint, "provenance": provenance()}
    return {"pih": json.dumps(info, sort_keys=True)}


def _content_ids(header: Mapping[str, Any]) -> dict[str, str | None]:
    """What the run's path-valued inputs hold, from its config.json ``header``: the encoder's
    weights id and the EEf's SHA-256 (None where the run has neither)."""
    return {"encoder_weights": (header.get("encoder") or {}).get("weights_id"),
            "eef": (header.get("eef") or {}).get("model_sha256")}


def _finish(run: _Run, loop: LoopState, best: dict[str, torch.Tensor], encoder: ImageEncoder | None,
            fingerprint: str, content: Mapping[str, str | None]) -> dict:
    """Write model.safetensors, the plot and summary.json (last); returns the summary."""
    out, cfg = run.cfg.out, run.cfg
    module = _final_module(run, best, encoder)
    frozen = not run.finetune  # its encoder lives in the encoder store (config.json says which file)
    write_safetensors(out / MODEL_FILE, {k: v.contiguous() for k, v in module.state_dict().items()
                                         if not (frozen and k.startswith("encoder."))},
                      metadata=model_metadata(run.spec, cfg, fingerprint, content))
    summary = {
        "controller": run.spec.name, "horizon": cfg.horizon, "loss_unit": LOSS_UNIT,
        "best_epoch": loop.best_epoch, "epochs_run": loop.epoch, "stopped_early": loop.epoch < cfg.epochs,
        "select": cfg.select, "valid_loss": loop.best_valid, **_test_losses(run, module),
        "samples": {k: len(v) for k, v in run.data.splits.items()},
        "train_seconds": sum(h["seconds"] for h in loop.history),
        **({"chunking": cfg.chunking.to_dict()} if cfg.chunk > 1 else {}),
    }
    if (augmentation := augmentation_record(cfg, run.spec)) is not None:
        summary["augmentation"] = augmentation
    plot_loss_curve(out, loop.history, loop.best_epoch, f"{run.spec.name}, {_label(cfg).replace(' ', ', ')}")
    write_json(out / SUMMARY_FILE, summary)
    (out / STATE_FILE).unlink(missing_ok=True)
    return summary


def _label(cfg: TrainConfig) -> str:
    """``K=2``, or ``K=1 H=4`` for a chunked head (progress bar, plot title)."""
    return f"K={cfg.horizon}" + (f" H={cfg.chunk}" if cfg.chunk > 1 else "")


def run_encoder_weights(spec: str, env_config: Mapping[str, Any], progress: bool = True) -> EncoderWeights:
    """The encoder weights a run on data of ``env_config`` (``EnvConfig.to_dict()``, as the file
    stores it) uses for ``--encoder-weights spec``: ``sim`` is pre-trained on the images of the
    data's condition set when that set randomises the look (``visual``, ``real``), the encoder a
    study under that set builds (:func:`pih.envs.conditions.pretext_env_config`); everything
    else as :func:`pih.policies.encoders.resolve_encoder_weights` resolves it."""
    from pih.envs.conditions import pretext_env_config

    return resolve_encoder_weights(spec, progress, pretext_env_config(str(env_config.get("conditions", "ideal"))))


def train(cfg: TrainConfig, progress: bool = True, feature_threads: int | None = None) -> Path:
    """Train ``cfg.controller`` on ``cfg.data`` and write the run folder ``cfg.out`` (returned).

    ``feature_threads``: torch threads for computing image features that are not cached yet
    (None: the caller's setting, which training uses too). The results do not depend on it
    beyond fp32 rounding of the features.

    Raises :class:`PihError` for a wrong controller name, a dataset without the keys the
    controller needs, a missing EEf for K > 1, an existing ``out`` without resume/force, an ``out``
    another process is training into (the folder is locked while a run writes it), or unavailable
    encoder weights. A finished run with ``resume=True`` is returned as it is.
    """
    from pih.io import check_folder, locked_folder

    spec = get_controller(cfg.controller)
    if not spec.image and (cfg.augment != "none" or cfg.finetune):
        option = f"augment {cfg.augment}" if cfg.augment != "none" else "finetune"
        raise PihError(f"invalid training setting: {option} acts on the image, and {spec.name} reads none")
    check_folder(cfg.out, "--out")
    with locked_folder(cfg.out) as free:  # held while this run writes the folder
        if not free:
            raise PihError(f"another pih train is writing {cfg.out}; wait for it or choose another --out")
        return _train(cfg, spec, progress, feature_threads)


def _train(cfg: TrainConfig, spec: ControllerSpec, progress: bool, feature_threads: int | None) -> Path:
    """:func:`train`'s work, with the run folder ``cfg.out`` locked."""
    replace = _prepare_out_dir(cfg)
    dataset = feats.read_dataset(cfg.data, array_keys(spec, cfg))
    env_config = dataset.env_config
    eef_net, eef_record = _load_eef(cfg, env_config)
    weights = run_encoder_weights(cfg.encoder_weights, env_config, progress) if spec.image else None
    if replace:  # every input has loaded: only now is the old run given up (the locked folder stays)
        for path in cfg.out.iterdir():
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
    fingerprint = feats.dataset_fingerprint(cfg.data)
    header = _run_header(cfg, spec, fingerprint, weights, eef_record, env_config)
    resuming = cfg.resume and (cfg.out / CONFIG_FILE).is_file()
    if resuming:
        _check_resumable(cfg.out, header)
        if (cfg.out / SUMMARY_FILE).is_file():  # finished; a kill after summary.json can leave the state
            (cfg.out / STATE_FILE).unlink(missing_ok=True)
            return cfg.out
    encoder = weights.build() if weights is not None else None
    if encoder is not None and not cfg.finetune:
        ref = store_encoder(encoder, cfg.encoder_store or cfg.out, cfg.out)
        header["encoder"].update(ref.to_dict())
    if not resuming or read_json(cfg.out / CONFIG_FILE, what="run config").get("encoder") != header["encoder"]:
        write_json(cfg.out / CONFIG_FILE, header)  # (a run started before encoder stores gains its reference)
    run = _make_run(cfg, spec, dataset, weights, encoder, eef_net, fingerprint, progress, feature_threads)
    loop, best = LoopState(), {}
    if resuming and (cfg.out / STATE_FILE).is_file():
        loop, best = _load_state(cfg.out, run.model, run.optimizer, run.generator)
    normalise_once(run)  # with the buffers the run trains under (a resumed state's)
    best = _run_epochs(run, loop, best, progress)
    if not best:
        last = loop.history[-1] if loop.history else {}
        raise PihError(f"training diverged: no epoch of {cfg.out} had a finite validation loss (last valid loss "
                       f"{last.get('valid_loss', float('nan')):.3g} mm^2 at learning rate {cfg.lr:g}); "
                       "rerun with a lower --lr and --force")
    _finish(run, loop, best, encoder, fingerprint, _content_ids(header))
    return cfg.out
