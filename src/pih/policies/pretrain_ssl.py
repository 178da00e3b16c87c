"""The ``ssl`` image-encoder weights: a ResNet18 pre-trained self-supervised on rendered wrist images.

The ``sim`` encoder (:mod:`pih.policies.pretrain`) learns to regress the hole position relative
to the peg tip, a label the paper's ImageNet encoder never had. ``ssl`` is its control: the same
network, pre-trained on the same kind of rendered wrist images (the same pose distribution and
seeded streams, :func:`pih.policies.pretrain.render_datasets`; with equal image counts and seed,
the very same images), with no label at all. Comparing controllers on ``sim`` and ``ssl`` measures
how much of ``sim``'s success comes from its supervision rather than from seeing the scene.

Objective (and why this one)
----------------------------
SimCLR (Chen et al., 2020): two independently augmented views of every image in a batch go
through the ResNet18 trunk and a projection MLP (512 -> 512 -> BN -> ReLU -> 128); the NT-Xent
loss (cross-entropy over cosine similarities / ``temperature``) makes each view pick its partner
out of the other ``2B - 2`` views. The projection head is discarded; the 512-d pooled features,
the ones the controllers consume, are what is kept (SimCLR found them better for downstream use
than the projection's output).

- Negatives rule out collapse by construction, so a run of a few minutes cannot end in a
  constant encoder; SimSiam and BYOL avoid collapse only through their asymmetric architecture
  and predictor dynamics, which need longer training to settle, and BYOL adds an EMA target.
- With ``B = 64`` there are 126 negatives per view, enough at this image size; the loss is
  a plain function of the projections, easy to test and to reproduce bit for bit.
- The training function (:func:`fit`) takes images only: the rendered targets never reach it.
  They are used after training, by the linear probe, to measure the representation.

Augmentations, and the invariances they impose
----------------------------------------------
The wrist camera is rigid on the end effector: the peg sits at a fixed place in every image and
the hole's image position (about 2 mm of offset per pixel near the tip; the hole itself is a blob
3 to 4 px wide) and the platform's edges carry exactly what a controller needs. Every augmentation
that moves content in the image therefore trades away some of that information, and is kept small:

- Shift: the whole image moves by up to ``max_shift_pixels`` (2 px, about 3 % of the frame, about
  4 mm equivalent at the tip) per axis, edges replicated. Peg and hole move together, so their
  relative position in the image survives; only the absolute pixel position is blurred by about
  the width of the hole blob. Large crops or shifts (SimCLR's 8-100 % area crops) would make the
  features invariant to the very offset an insertion policy must read, and are not used.
- Zoom: a centred crop of side ``min_zoom`` (0.9) to 1 of the frame, resized back. Apparent
  size carries the height above the platform; 10 % is well under the size change over the pose
  range, and moves content near the border by at most 3 px.
- No flips and no rotations: a mirror image is the same scene with the hole on the other side;
  invariance to it would erase the direction to the hole.
- Colour: brightness, contrast and saturation factors drawn in ``1 +- brightness`` etc. per image
  (no hue shift), then Gaussian pixel noise of standard deviation ``noise_std`` (on the [0, 1]
  scale). The scene's colours and lights are fixed, so invariance to them costs no geometry; it
  makes the views' easiest shared cue the layout of peg, hole and platform rather than raw pixels.

Images enter the trunk with the normalisation the encoder uses downstream
(:func:`pih.policies.pretrain.normalise_images`: ImageNet mean and std after scaling to [0, 1]).

Probe (a measurement, never a training target)
----------------------------------------------
After training, the encoder is frozen (eval mode) and a ridge least-squares read-out of the
standardised hole-relative position (``hole_position - ee``, 3, m, base frame) is fit on the
features of up to ``probe_images`` training images and scored on the held-out images (a separate
random stream), beside the same probe on the ``random`` weights (``--encoder-weights random``,
:func:`pih.policies.encoders.random_encoder` with its fixed seed) and beside predicting the
training mean. Losses are standardised MSE (as in the ``sim`` sidecar), errors in mm. With the
defaults (seed 0, 3000 fit and 600 held-out images) the held-out mean error was 1.8 mm for
``ssl``, 3.6 mm for ``random`` and 21.5 mm for predicting the mean; the same probe on the
``sim`` encoder gave 0.8 mm.

Output, cache and determinism
-----------------------------
``pih.paths.cache_dir("encoders")/resnet18-ssl-seed<S>-<key>.safetensors`` (the trunk's
state_dict without ``fc.*``, fp32, batch-norm statistics included) and a JSON sidecar (``.json``):
config, objective, augmentations, probe, per-epoch loss, seconds, provenance. The key hashes the
config, the seed, the scene fingerprint (:func:`pih.policies.pretrain.scene_fingerprint`) and
:data:`FORMAT_VERSION`. Building runs under an flock on ``<weights>.lock``: two processes asking
at once train once, the second finds the cache. Seeding is the ``sim`` encoder's: poses from
``SeedSequence(seed)``, weights from ``torch.manual_seed(seed)`` inside ``fork_rng``, shuffling
and augmentations from one ``torch.Generator`` seeded with ``seed``, deterministic kernels on.
Same seed, machine and thread count give a byte-identical weights file.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pih.errors import PihError
from pih.policies.pretrain import (
    IMAGENET_MEAN,
    build_cached,
    record_header,
    IMAGENET_STD,
    TARGET,
    PretrainConfig,
    _autocast,
    _deterministic,
    _lr_lambda,
    encoder_state,
    heldout_metrics,
    render_datasets,
    scene_fingerprint,
)

if TYPE_CHECKING:
    import torch

    from pih.policies.encoders import ImageEncoder

FORMAT_VERSION = 1
"""Version of the objective, the augmentations and the file layout; part of the cache key."""

KIND = "pih-ssl-encoder"


@dataclass(frozen=True)
class SslConfig(PretrainConfig):
    """Data, training, augmentations and probe of the ``ssl`` encoder.

    The data and optimiser fields are :class:`PretrainConfig`'s (same poses, same meaning; with the
    same ``images`` and seed, the ``sim`` encoder's very images). Each step runs ``2 * batch_size``
    views, so the defaults train on 24,000 view passes against ``sim``'s 30,000 image passes
    (186 steps; measured 275 s in all, 228 s of it training, on one torch thread of 2 cores
    shared with a study at load 4; the probe adds about 10 % of the training time).
    """

    epochs: int = 2
    """Passes over the training images (each pass sees every image as two views)."""
    temperature: float = 0.2
    """NT-Xent temperature (cosine similarities are divided by it)."""
    projection_dim: int = 128
    """Output width of the projection MLP (512 -> 512 -> ``projection_dim``), discarded after training."""
    max_shift_pixels: float = 2.0
    """Largest shift of a view along each image axis, pixels (edges replicated)."""
    min_zoom: float = 0.9
    """Smallest side, as a fraction of the frame, of a view's centred crop (resized back; 1 = no zoom)."""
    brightness: float = 0.3
    """Brightness factor drawn uniformly in ``1 +- brightness``."""
    contrast: float = 0.3
    """Contrast factor (around each image's mean grey) drawn uniformly in ``1 +- contrast``."""
    saturation: float = 0.3
    """Saturation factor (blend with the grey image) drawn uniformly in ``1 +- saturation``."""
    noise_std: float = 0.02
    """Standard deviation of the Gaussian pixel noise, on the [0, 1] scale."""
    probe_images: int = 3000
    """At most this many training images fit the linear probe (all of them when there are fewer)."""
    probe_ridge: float = 1e-3
    """Ridge penalty of the probe, per image, on standardised features."""

    def __post_init__(self) -> None:
        super().__post_init__()
        checks = [
            (self.temperature > 0, "temperature must be positive"),
            (self.projection_dim > 0, "projection_dim must be positive"),
            (0 <= self.max_shift_pixels <= 8, "max_shift_pixels must be in [0, 8]"),
            (0.5 <= self.min_zoom <= 1, "min_zoom must be in [0.5, 1]"),
            (all(0 <= v < 1 for v in (self.brightness, self.contrast, self.saturation)),
             "brightness, contrast and saturation must be in [0, 1)"),
            (self.noise_std >= 0, "noise_std must be >= 0"),
            (self.probe_images > 0, "probe_images must be positive"),
            (self.probe_ridge > 0, "probe_ridge must be positive"),
        ]
        for ok, message in checks:
            if not ok:
                raise PihError(f"invalid pretrain setting: {message}")


# --------------------------------------------------------------------------- cache
def cache_key(config: SslConfig, seed: int) -> str:
    """SHA-256 of everything the weights depend on: objective, config, seed, scene, format version."""
    blob = {"kind": KIND, "format_version": FORMAT_VERSION, "seed": int(seed), "config": config.to_dict(),
            "scene": scene_fingerprint()}
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()


def encoder_path(seed: int = 0, config: SslConfig | None = None) -> Path:
    """Where the weights for (seed, config) live, trained or not; the sidecar is ``.with_suffix('.json')``."""
    from pih.paths import cache_dir

    config = config or SslConfig()
    return cache_dir("encoders") / f"resnet18-ssl-seed{int(seed)}-{cache_key(config, seed)[:16]}.safetensors"


def read_sidecar(weights: Path) -> dict:
    """The JSON record written beside a weights file (config, objective, probe, provenance)."""
    from pih.io import read_json

    return read_json(Path(weights).with_suffix(".json"), what="ssl encoder record")


def ensure_ssl_encoder(seed: int = 0, progress: bool = True, config: SslConfig | None = None,
                       *, force: bool = False) -> Path:
    """The path of the ``ssl`` ResNet18 weights (safetensors, no ``fc.*``), training them if not cached.

    A cache hit (weights and sidecar present) returns at once. ``force`` retrains and overwrites.
    With ``progress``, tqdm bars for rendering and training and a one-line summary go to stderr.
    Training holds an flock on ``<weights>.lock``; a caller that waited on it finds the cache.
    """
    config = config or SslConfig()
    if not isinstance(config, SslConfig):
        raise PihError(f"invalid pretrain setting: the ssl encoder needs an SslConfig, got {type(config).__name__}")
    if int(seed) != seed or seed < 0:
        raise PihError(f"invalid pretrain setting: seed must be a non-negative integer, got {seed}")
    path = encoder_path(seed, config)
    return build_cached(path, cache_key(config, seed), lambda: pretrain(seed, config, progress), force,
                        summary_line if progress else None, KIND)


def summary_line(record: dict) -> str:
    """One line: images, epochs, loss, probe error against random init and the mean, seconds."""
    c, p, h = record["config"], record["probe"], record["history"]
    return (f"ssl encoder: {c['images']} images x {c['epochs']} epochs, NT-Xent {h[0]['first_step_loss']:.3f} -> "
            f"{h[-1]['train_loss']:.3f}; linear probe held-out error {p['ssl']['mean_error_mm']:.1f} mm "
            f"(random init {p['random']['mean_error_mm']:.1f} mm, predict-the-mean "
            f"{p['ssl']['baseline_mean_error_mm']:.1f} mm), {record['seconds']['total']:.0f} s")


# --------------------------------------------------------------------------- augmentations
def augment(images: torch.Tensor, config: SslConfig, generator: torch.Generator) -> torch.Tensor:
    """One random view per image: uint8 ``(B, H, W, 3)`` RGB -> normalised float32 ``(B, 3, H, W)``.

    Shift and zoom (one affine resampling, bilinear, edges replicated), then brightness, contrast
    and saturation, then Gaussian noise, clamped to [0, 1] and ImageNet-normalised. All draws come
    from ``generator``.
    """
    import torch

    x = images.permute(0, 3, 1, 2).float().div(255.0)
    x = _shift_and_zoom(x, config, generator)
    x = _colour_jitter(x, config, generator)
    if config.noise_std > 0:
        x = x + config.noise_std * torch.randn(x.shape, generator=generator)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x.clamp(0.0, 1.0) - mean) / std


def _uniform(n: int, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    import torch

    return low + (high - low) * torch.rand(n, generator=generator)


def _shift_and_zoom(x: torch.Tensor, config: SslConfig, generator: torch.Generator) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] -> the same, each image zoomed by its own factor and shifted."""
    import torch
    import torch.nn.functional as F

    b, _, h, w = x.shape
    zoom = _uniform(b, config.min_zoom, 1.0, generator)  # side of the sampled window, fraction of the frame
    shift = (2 * torch.rand(b, 2, generator=generator) - 1) * config.max_shift_pixels
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = zoom
    theta[:, 0, 2] = shift[:, 0] * 2 / w  # pixels -> normalised coordinates ([-1, 1] spans the frame)
    theta[:, 1, 2] = shift[:, 1] * 2 / h
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def _colour_jitter(x: torch.Tensor, config: SslConfig, generator: torch.Generator) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1]: brightness, then contrast, then saturation, one factor of each per image."""
    b = x.shape[0]

    def factor(strength: float):
        return _uniform(b, 1 - strength, 1 + strength, generator).view(b, 1, 1, 1)

    x = x * factor(config.brightness)
    grey_mean = _grey(x).mean(dim=(2, 3), keepdim=True)
    x = (x - grey_mean) * factor(config.contrast) + grey_mean
    grey = _grey(x)
    return grey + (x - grey) * factor(config.saturation)


def _grey(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB -> (B, 1, H, W) luma (ITU-R 601 weights, as torchvision's rgb_to_grayscale)."""
    return 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]


# --------------------------------------------------------------------------- objective and training
def nt_xent(z: torch.Tensor, temperature: float) -> torch.Tensor:
    """SimCLR's NT-Xent loss of projections ``z`` (2B, D): rows ``i`` and ``i + B`` are two views of
    one image; each row must pick its partner out of the other ``2B - 1`` rows. Scalar, nats."""
    import torch
    import torch.nn.functional as F

    z = F.normalize(z.float(), dim=1)
    n = z.shape[0] // 2
    logits = z @ z.T / temperature
    logits = logits.masked_fill(torch.eye(2 * n, dtype=torch.bool), float("-inf"))
    partner = torch.cat([torch.arange(n, 2 * n), torch.arange(0, n)])
    return F.cross_entropy(logits, partner)


def make_model(config: SslConfig) -> torch.nn.Module:
    """ResNet18 (torchvision's layout and random init, from the global RNG) whose ``fc`` is the projection MLP."""
    from torch import nn

    from pih.policies.resnet import resnet18

    model = resnet18()
    model.fc = nn.Sequential(nn.Linear(512, 512, bias=False), nn.BatchNorm1d(512), nn.ReLU(inplace=True),
                             nn.Linear(512, config.projection_dim))
    return model


def train_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
               batch: torch.Tensor, config: SslConfig, generator: torch.Generator) -> float:
    """One SimCLR step on uint8 images ``(B, H, W, 3)``: two views each, NT-Xent, AdamW; returns the loss."""
    import torch

    with torch.no_grad():
        views = torch.cat([augment(batch, config, generator), augment(batch, config, generator)])
    with _autocast(config.bf16):
        z = model(views)
    loss = nt_xent(z, config.temperature)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    scheduler.step()
    return loss.item()


def fit(seed: int, config: SslConfig, images: np.ndarray, progress: bool) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """Train the encoder self-supervised on uint8 images ``(N, H, W, 3)`` (no labels: none are passed).

    Returns (trunk state_dict without ``fc.*``, per-epoch history of the mean training loss, with
    the first step's loss in the first entry).
    """
    import torch
    from tqdm import tqdm

    data = torch.from_numpy(np.ascontiguousarray(images))
    steps_per_epoch = len(data) // config.batch_size
    history = []
    with _deterministic(seed):
        model = make_model(config)
        generator = torch.Generator().manual_seed(int(seed))
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(config.epochs * steps_per_epoch,
                                                                            config.warmup_fraction))
        model.train()
        with tqdm(total=config.epochs * steps_per_epoch, desc="pretrain ssl", unit="step", file=sys.stderr,
                  disable=not progress, leave=False) as bar:
            for epoch in range(config.epochs):
                order = torch.randperm(len(data), generator=generator)
                losses = []
                for s in range(steps_per_epoch):
                    idx = order[s * config.batch_size:(s + 1) * config.batch_size]
                    losses.append(train_step(model, optimizer, scheduler, data[idx], config, generator))
                    bar.update(1)
                    bar.set_postfix(loss=f"{losses[-1]:.3f}")
                entry = {"epoch": epoch + 1, "train_loss": float(np.mean(losses))}
                history.append({**entry, "first_step_loss": losses[0]} if epoch == 0 else entry)
        state = encoder_state(model)
    return state, history


# --------------------------------------------------------------------------- probe
def features(encoder: ImageEncoder, images: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """Frozen 512-d features ``(N, 512)`` float64 of uint8 images ``(N, H, W, 3)``, as the feature
    cache computes them (:func:`pih.policies.encoders.inference_encoder`)."""
    import torch

    from pih.policies.encoders import inference_encoder

    fn, _ = inference_encoder(encoder.eval(), tuple(images.shape[1:]))
    data = torch.from_numpy(np.ascontiguousarray(images))
    with torch.inference_mode():
        out = [fn(data[i:i + batch_size]) for i in range(0, len(data), batch_size)]
    return torch.cat(out).double().numpy()


def linear_probe(train_features: np.ndarray, train_targets: np.ndarray, held_features: np.ndarray,
                 held_targets: np.ndarray, ridge: float) -> dict:
    """Ridge least squares from standardised features (N, F) to standardised targets (N, 3) m, fit on
    train and scored on held-out: :func:`pih.policies.pretrain.heldout_metrics` (loss, mm errors,
    the predict-the-mean baseline)."""
    f_mean, f_std = train_features.mean(axis=0), train_features.std(axis=0) + 1e-6
    t_mean, t_std = train_targets.mean(axis=0), train_targets.std(axis=0) + 1e-6

    def design(f: np.ndarray) -> np.ndarray:
        return np.hstack([(f - f_mean) / f_std, np.ones((len(f), 1))])

    x, y = design(train_features), (train_targets - t_mean) / t_std
    penalty = ridge * len(x) * np.eye(x.shape[1])
    penalty[-1, -1] = 0.0  # the bias is not penalised
    weights = np.linalg.solve(x.T @ x + penalty, x.T @ y)
    pred = design(held_features) @ weights * t_std + t_mean
    return heldout_metrics(pred, held_targets.astype(np.float64), t_mean, t_std)


def probe(state: dict[str, torch.Tensor], data: dict, config: SslConfig) -> dict:
    """The linear probe of the hole-relative position on these weights and on the ``random`` weights."""
    import torch

    from pih.policies.encoders import RANDOM_INIT_SEED, ImageEncoder, load_trunk_weights, random_encoder

    (train_images, train_targets), (held_images, held_targets) = data["train"], data["held-out"]
    n = min(config.probe_images, len(train_images))
    with torch.random.fork_rng(devices=[]):  # the module's initial weights are overwritten: leave the caller's RNG
        encoder = ImageEncoder()
    load_trunk_weights(encoder, state)
    out = {"target": TARGET, "method": "ridge least squares on frozen 512-d features (eval mode), "
                                       "standardised features and targets; scored on the held-out images",
           "fit_images": n, "heldout_images": len(held_images), "ridge": config.probe_ridge}
    for name, enc in (("ssl", encoder), ("random", random_encoder(RANDOM_INIT_SEED))):
        out[name] = linear_probe(features(enc, train_images[:n]), train_targets[:n].astype(np.float64),
                                 features(enc, held_images), held_targets, config.probe_ridge)
    return out


# --------------------------------------------------------------------------- the whole run
def pretrain(seed: int, config: SslConfig, progress: bool = True) -> tuple[dict, dict[str, torch.Tensor]]:
    """Render, train (images only), probe; returns (JSON record without file names, encoder state_dict)."""
    import torch

    from pih.envs.peg_in_hole import EnvConfig
    from pih.provenance import provenance

    env_config = EnvConfig()
    t0 = time.perf_counter()
    data = render_datasets(seed, config, env_config, progress)
    t_render = time.perf_counter()
    state, history = fit(seed, config, data["train"][0], progress)
    t_train = time.perf_counter()
    measured = probe(state, data, config)
    t_end = time.perf_counter()
    record = {
        **record_header(KIND, seed, config, env_config, FORMAT_VERSION),
        "objective": {"name": "SimCLR NT-Xent", "temperature": config.temperature, "views_per_image": 2,
                      "projection": f"512 -> 512 -> BatchNorm -> ReLU -> {config.projection_dim}, discarded",
                      "labels": "none (the rendered targets are used by the probe only)"},
        "augmentations": {"shift_pixels": config.max_shift_pixels, "zoom": [config.min_zoom, 1.0],
                          "brightness": config.brightness, "contrast": config.contrast,
                          "saturation": config.saturation, "noise_std": config.noise_std,
                          "flips_rotations": "none (they would erase the direction to the hole)"},
        "input_normalisation": {"scale": 1 / 255, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                                "layout": "(N, 3, H, W) RGB"},
        "probe": measured,
        "history": history,
        "seconds": {"render": t_render - t0, "train": t_train - t_render, "probe": t_end - t_train,
                    "total": t_end - t0},
        "torch_threads": torch.get_num_threads(),
        "provenance": provenance(),
    }
    return record, state

