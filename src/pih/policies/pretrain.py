"""The ``sim`` image-encoder weights: a ResNet18 pre-trained by pih on rendered wrist images.

ImageNet weights cannot be downloaded on every machine, and a frozen random ResNet18 is a weak
baseline, so pih pre-trains its own encoder on a pretext task that needs no demonstrations.

Pretext task (and why this one)
-------------------------------
From one wrist image, regress the position of the hole relative to the peg tip,
``hole_position - ee`` (3,), in metres, base frame (``hole_position`` is the hole centre at the
rim; ``ee`` the peg tip; see :mod:`pih.envs.peg_in_hole`).

- It uses only what a real set-up also has at data-collection time: the robot's own end-effector
  position (joint encoders) and the hole location, measured once when the hole base is placed.
  No simulator-only quantity (contact state, penetration, segmentation) is used as a label.
- It is the quantity an insertion policy must read from the image: where the hole is relative to
  the peg. The 512-d pooled features that this task shapes are what the controllers of issue 3
  consume; the held-out loss reported below is a *linear* read-out (``fc``) of exactly those
  features with the encoder in eval mode, so it measures how much goal information they carry.
- Every image is labelled for free; rendering is about 0.5 to 1 ms per frame.

Poses: the hole is placed uniformly over the whole hole workspace (``EnvConfig.hole_workspace_half``
around the training location), so the encoder cannot key on the absolute position. The peg tip
is drawn relative to the hole from four kinds of pose (fractions in :class:`PretrainConfig`):
in free air over the start region and a margin around it (``peg_offset_half``, heights up to
``max_height`` above the rim); resting on the platform surface anywhere in that square; resting
on the surface within ``near_hole_half`` of the hole centre (the align phase); and inside the hole
(lateral offset within the radial clearance, any depth down to the hole's floor). Poses are placed
kinematically (the servo's joints are set, then ``mj_forward``): the image depends only on the
pose, and the peg is never placed inside the platform's material.

Rendering runs in a short-lived child process (``python -c``, so nothing is forked after a GL
context exists and an unguarded calling script is not re-run), which creates its own env and
camera: the calling process never holds a GL context because of pretraining, so it can still
fork workers (OpenGL contexts do not survive ``fork``).

Images enter the network exactly as the ``sim`` encoder expects them downstream, with
torchvision's ImageNet normalisation: ``x / 255``, then ``(x - mean) / std`` per channel with
``mean = (0.485, 0.456, 0.406)``, ``std = (0.229, 0.224, 0.225)``, RGB, channel first (N, 3, H, W).
Targets are standardised per axis with the training set's mean and standard deviation (both kept
in the sidecar); the loss is the mean squared error of the standardised targets.

Output: ``pih.paths.cache_dir("encoders")/resnet18-sim-seed<S>-<key>.safetensors``, a torchvision
``resnet18`` state_dict without the ``fc.*`` keys (batch-norm running statistics included), fp32,
and a JSON sidecar (same name, ``.json``) with the config, provenance, the training history and
the held-out loss beside the predict-the-training-mean baseline, also as errors in mm. The key
hashes (config, seed, the default scene's MJCF text and hole workspace, :data:`FORMAT_VERSION`),
so any change to the scene's geometry, materials, lights or camera retrains; bump the version
when the rendering or the training code changes in a way neither shows.

Determinism: poses come from ``numpy.random.Generator(SeedSequence(seed))``; weights start from
``torch.manual_seed(seed)`` (inside :func:`torch.random.fork_rng`, so the caller's RNG is left
alone); shuffling uses its own ``torch.Generator``; deterministic algorithms are switched on for
the run. Same seed, machine and thread count give a byte-identical weights file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from pih.errors import PihError

if TYPE_CHECKING:
    import torch
    from tqdm import tqdm

    from pih.envs.peg_in_hole import EnvConfig

FORMAT_VERSION = 1
"""Version of the pretext, the rendering recipe and the file layout; part of the cache key."""

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
"""Per-channel (RGB) mean subtracted after scaling pixels to [0, 1] (torchvision's ImageNet values)."""
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
"""Per-channel (RGB) standard deviation divided by after subtracting the mean."""

TARGET = "hole_position - ee (hole centre at the rim minus peg tip), base frame, m"


@dataclass(frozen=True)
class PretrainConfig:
    """Pretext data and training of the ``sim`` encoder (defaults: about 3 minutes on 2 idle CPU cores)."""

    images: int = 6000
    """Number of rendered training images."""
    heldout_images: int = 600
    """Number of rendered held-out images (a separate random stream) for the reported loss."""
    epochs: int = 5
    """Passes over the training images."""
    batch_size: int = 64
    """Images per optimisation step (the last incomplete batch of an epoch is dropped)."""
    lr: float = 1e-3
    """Peak AdamW learning rate (linear warm-up, then cosine decay to zero)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    warmup_fraction: float = 0.05
    """Fraction of all steps spent warming the learning rate up from zero."""
    bf16: bool | None = None
    """Train under CPU bfloat16 autocast (weights stay fp32). None (the default) resolves to
    :func:`pih.cpu.native_bf16`: bf16 where the CPU computes it in hardware (1.3x fp32's step on
    the AMX development VM), fp32 elsewhere (bf16 autocast was 20x slower on an AVX2-only CPU). The
    resolved value is the config's, so it enters the cache key and the sidecar."""
    peg_offset_half: float = 0.030
    """Half side of the square of lateral peg-tip offsets from the hole centre, m (start square + margin)."""
    max_height: float = 0.030
    """Highest peg-tip height above the rim for free-air poses, m."""
    surface_fraction: float = 0.20
    """Fraction of poses resting on the platform surface anywhere in the offset square."""
    near_fraction: float = 0.15
    """Fraction of poses resting on the surface within ``near_hole_half`` of the hole centre."""
    near_hole_half: float = 0.005
    """Half side of the square of near-hole surface offsets, m."""
    inside_fraction: float = 0.15
    """Fraction of poses inside the hole (the rest are in free air)."""

    def __post_init__(self) -> None:
        if self.bf16 is None:
            from pih.cpu import native_bf16

            object.__setattr__(self, "bf16", native_bf16())
        checks = [
            (self.images > 0, "images must be positive"),
            (self.heldout_images > 0, "heldout_images must be positive"),
            (self.epochs > 0, "epochs must be positive"),
            (self.batch_size >= 2, "batch_size must be at least 2 (batch norm needs two images)"),
            (self.images >= self.batch_size, f"images ({self.images}) must be at least batch_size ({self.batch_size})"),
            (self.lr > 0 and math.isfinite(self.lr), "lr must be positive"),
            (self.weight_decay >= 0, "weight_decay must be >= 0"),
            (0 <= self.warmup_fraction < 1, "warmup_fraction must be in [0, 1)"),
            (self.peg_offset_half > 0 and self.max_height > 0 and self.near_hole_half > 0, "pose ranges must be positive"),
            (min(self.surface_fraction, self.near_fraction, self.inside_fraction) >= 0, "pose fractions must be >= 0"),
            (self.surface_fraction + self.near_fraction + self.inside_fraction <= 1, "pose fractions must sum to <= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise PihError(f"invalid pretrain setting: {message}")

    def to_dict(self) -> dict:
        """JSON-ready dict of every field (part of the cache key and the sidecar)."""
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- cache
def scene_fingerprint(env_config: EnvConfig | None = None) -> dict:
    """What of the environment the images depend on: the scene's MJCF text (geometry, materials,
    lights, camera) by SHA-256, and the hole workspace the poses are drawn from."""
    from pih.envs.peg_in_hole import EnvConfig
    from pih.sim.scene import build_mjcf

    env_config = env_config or EnvConfig()
    return {"scene_mjcf_sha256": hashlib.sha256(build_mjcf(env_config.scene).encode()).hexdigest(),
            "hole_workspace_half": env_config.hole_workspace_half}


def cache_key(config: PretrainConfig, seed: int, env_config: EnvConfig | None = None) -> str:
    """SHA-256 of everything the weights depend on: config, seed, scene fingerprint, format version;
    and, for images rendered under domain randomisation (:func:`renders_randomised`), the whole
    env config (so the ideal encoder's key is what it always was)."""
    blob = {"format_version": FORMAT_VERSION, "seed": int(seed), "config": config.to_dict(),
            "scene": scene_fingerprint()}
    if renders_randomised(env_config):
        blob["env_config"] = env_config.to_dict()
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()


def renders_randomised(env_config: EnvConfig | None) -> bool:
    """Whether pretext images rendered in ``env_config`` have a drawn look (domain randomisation):
    each image then gets its own look, and the encoder is the condition's own."""
    return env_config is not None and bool(env_config.domain_randomization)


def encoder_path(seed: int = 0, config: PretrainConfig | None = None, env_config: EnvConfig | None = None) -> Path:
    """Where the weights for (seed, config, env config) live, trained or not; the sidecar is
    ``.with_suffix('.json')``. A randomised env config's encoder is ``resnet18-sim-dr-...``."""
    config = config or PretrainConfig()
    from pih.paths import cache_dir

    key = cache_key(config, seed, env_config)[:16]
    kind = "sim-dr" if renders_randomised(env_config) else "sim"
    return cache_dir("encoders") / f"resnet18-{kind}-seed{int(seed)}-{key}.safetensors"


def is_cached(weights: Path) -> bool:
    """Whether a weights file and its sidecar are both present (written sidecar first, weights last)."""
    return Path(weights).is_file() and Path(weights).with_suffix(".json").is_file()


def read_sidecar(weights: Path) -> dict:
    """The JSON record written beside a weights file (config, provenance, losses)."""
    from pih.io import read_json

    return read_json(Path(weights).with_suffix(".json"), what="sim encoder record")


def ensure_sim_encoder(seed: int = 0, progress: bool = True, config: PretrainConfig | None = None,
                       *, force: bool = False, env_config: EnvConfig | None = None) -> Path:
    """The path of the ``sim`` ResNet18 weights (safetensors, no ``fc.*``), training them if not cached.

    A cache hit (weights and sidecar present) returns at once. ``force`` retrains and overwrites.
    With ``progress``, tqdm bars for rendering and training and a one-line summary go to stderr.
    ``env_config``: the environment the pretext images are rendered in (default today's ideal
    one); under domain randomisation each image has its own drawn look, so the encoder is
    pre-trained on the images a study under that condition sees. An env config that does not
    randomise the look renders the ideal images: the cache key holds the env config only under
    randomisation, so any other images (a tilted peg's) would be cached as the ideal encoder.
    """
    config = config or PretrainConfig()
    if int(seed) != seed or seed < 0:
        raise PihError(f"invalid pretrain setting: seed must be a non-negative integer, got {seed}")
    if not renders_randomised(env_config):
        env_config = None
    return build_cached(encoder_path(seed, config, env_config), cache_key(config, seed, env_config),
                        lambda: pretrain(seed, config, progress, env_config), force, summary_line if progress else None)


def build_cached(path: Path, key: str, build: "Callable[[], tuple[dict, dict[str, torch.Tensor]]]", force: bool,
                 line: "Callable[[dict], str] | None", kind: str = "pih-sim-encoder") -> Path:
    """``path`` once cached (weights and sidecar), else ``build()`` -> (record, state) saved there
    under an flock on ``<path>.lock`` (a caller that waited on it finds the cache and returns);
    ``line(record)`` goes to stderr when given. ``force`` rebuilds."""
    from pih.io import locked, remove_stale

    if not force and is_cached(path):
        return path
    with locked(path.with_name(path.name + ".lock")):
        if not force and is_cached(path):
            return path
        remove_stale(path)
        remove_stale(path.with_suffix(".json"))
        record, state = build()
        record["weights_file"] = path.name
        record["key"] = key
        _save(path, state, record, kind)
    if line is not None:
        print(line(record), file=sys.stderr)
    return path


def record_header(kind: str, seed: int, config: PretrainConfig, env_config: EnvConfig,
                  format_version: int = FORMAT_VERSION) -> dict:
    """The first keys of a pre-trained encoder's sidecar record: what it is and what built it."""
    return {"kind": kind, "format_version": format_version,
            "architecture": "torchvision.models.resnet18 (state_dict without fc.*)", "seed": int(seed),
            "config": config.to_dict(), "env_config": env_config.to_dict(), "scene": scene_fingerprint(env_config)}


def summary_line(record: dict) -> str:
    """One line: images, epochs, held-out error against the predict-the-mean baseline, seconds."""
    c, h = record["config"], record["heldout"]
    return (f"sim encoder: {c['images']} images x {c['epochs']} epochs, held-out error "
            f"{h['mean_error_mm']:.1f} mm (predict-the-mean {h['baseline_mean_error_mm']:.1f} mm), "
            f"loss {h['loss']:.4f} vs baseline {h['baseline_loss']:.4f}, {record['seconds']['total']:.0f} s")


def _save(path: Path, state: dict, record: dict, kind: str = "pih-sim-encoder") -> None:
    """Sidecar first, weights last: the weights file's presence means the pair is complete."""
    from pih.io import write_json, write_safetensors

    write_json(path.with_suffix(".json"), record)
    # One metadata key: safetensors writes a metadata map in hash order, which differs between runs.
    info = {"kind": kind, "format_version": FORMAT_VERSION, "architecture": "torchvision resnet18 without fc"}
    write_safetensors(path, state, metadata={"pih": json.dumps(info, sort_keys=True)})


# --------------------------------------------------------------------------- poses and rendering
def sample_poses(rng: np.random.Generator, n: int, config: PretrainConfig, env_config: EnvConfig) -> tuple[np.ndarray, np.ndarray]:
    """Random (hole_xy (n, 2) m, tip_offset (n, 3) m) pairs; the tip offset is from the hole rim centre."""
    train = np.asarray(env_config.scene.train_hole_xy, dtype=float)
    w = env_config.hole_workspace_half
    hole_xy = train + rng.uniform(-w, w, size=(n, 2))
    fractions = [config.surface_fraction, config.near_fraction, config.inside_fraction]
    kind = rng.choice(4, size=n, p=[1 - sum(fractions), *fractions])  # 0 free, 1 surface, 2 near, 3 inside
    offset = np.empty((n, 3))
    offset[:, :2] = rng.uniform(-config.peg_offset_half, config.peg_offset_half, size=(n, 2))
    offset[:, 2] = rng.uniform(0.0, config.max_height, size=n)
    offset[kind == 1, 2] = 0.0
    near = kind == 2
    offset[near, :2] = rng.uniform(-config.near_hole_half, config.near_hole_half, size=(near.sum(), 2))
    offset[near, 2] = 0.0
    inside = kind == 3
    gap = env_config.scene.hole_radius - env_config.scene.peg_radius
    radius = gap * np.sqrt(rng.uniform(0.0, 1.0, size=inside.sum()))
    angle = rng.uniform(0.0, 2 * np.pi, size=inside.sum())
    offset[inside, :2] = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    offset[inside, 2] = -rng.uniform(0.0, env_config.scene.hole_depth, size=inside.sum())
    return hole_xy, offset


def render_poses(hole_xy: np.ndarray, offset: np.ndarray, env_config: EnvConfig, progress: bool,
                 desc: str, first_look: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Wrist images (n, H, W, 3) uint8 and targets ``hole_position - ee`` (n, 3) float32, m, base frame.

    Renders in *this* process (creating a GL context here); :func:`render_isolated` runs it in a
    child process instead.
    """
    import gymnasium
    from tqdm import tqdm

    from pih.sim.render import wrist_camera

    n, size = len(hole_xy), env_config.scene.image_size
    images = np.empty((n, size, size, 3), dtype=np.uint8)
    targets = np.empty((n, 3), dtype=np.float32)
    env = gymnasium.make("pih/PegInHole-v0", config=dataclasses.replace(env_config, observe_image=False))
    camera = None
    try:
        camera = wrist_camera(env.unwrapped.model, size)
        randomised = renders_randomised(env_config)
        for i in tqdm(range(n), desc=desc, unit="img", file=sys.stderr, disable=not progress, leave=False):
            look = first_look + i if randomised else None
            images[i], targets[i] = _render_one(env, camera, hole_xy[i], offset[i], look)
    finally:
        if camera is not None:
            camera.close()
        env.close()
    return images, targets


HELDOUT_LOOKS = 10_000_000
"""First reset seed of the held-out images' looks under domain randomisation (the training images'
start at 0): disjoint ranges, so no held-out image shares a training image's look."""


def render_isolated(poses: dict[str, tuple[np.ndarray, np.ndarray]], env_config: EnvConfig,
                    progress: bool) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """:func:`render_poses` for each named (hole_xy, offset) set, in a fresh child process.

    Why a child: OpenGL contexts do not survive ``fork``, and a caller that pre-trains and then
    forks workers (a data loader, a process pool) must not hold one. Rendering in a short-lived
    ``python -c`` process (not multiprocessing, so an unguarded calling script is not re-run)
    keeps the caller free of GL.
    """
    import os
    import subprocess
    import tempfile

    from pih.errors import RenderingUnavailable
    from pih.sim import gl

    if gl.PROBLEM is not None:
        raise RenderingUnavailable(f"cannot render the pretraining images: {gl.PROBLEM}")
    with tempfile.TemporaryDirectory(prefix="pih-pretrain-") as tmp:
        folder = Path(tmp)
        np.savez(folder / "poses.npz", **{f"{k}.{part}": v for k, (h, o) in poses.items() for part, v in (("hole", h), ("offset", o))})
        (folder / "request.json").write_text(json.dumps({"env_config": env_config.to_dict(), "progress": progress,
                                                         "sets": list(poses)}))
        src = str(Path(__file__).resolve().parents[2])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [src, os.environ.get("PYTHONPATH")]))}
        code = "import sys; from pih.policies.pretrain import _render_worker; sys.exit(_render_worker(sys.argv[1]))"
        result = subprocess.run([sys.executable, "-c", code, tmp], env=env, stdout=subprocess.DEVNULL)
        error = folder / "error.txt"
        if error.is_file():
            raise PihError(error.read_text().strip())
        if result.returncode != 0:
            raise RuntimeError(f"the pretraining render process failed with exit status {result.returncode}; "
                               "its traceback is above")
        with np.load(folder / "rendered.npz") as out:
            return {k: (out[f"{k}.images"], out[f"{k}.targets"]) for k in poses}


def _render_worker(folder: str) -> int:
    """Entry point of the render child: read poses, render them, write ``rendered.npz``."""
    from pih.envs.peg_in_hole import EnvConfig

    path = Path(folder)
    request = json.loads((path / "request.json").read_text())
    env_config = EnvConfig.from_dict(request["env_config"])
    try:
        with np.load(path / "poses.npz") as poses:
            out = {}
            for k in request["sets"]:
                images, targets = render_poses(poses[f"{k}.hole"], poses[f"{k}.offset"], env_config,
                                               request["progress"], f"render {k}",
                                               HELDOUT_LOOKS if k == "held-out" else 0)
                out[f"{k}.images"], out[f"{k}.targets"] = images, targets
    except PihError as exc:
        (path / "error.txt").write_text(str(exc))
        return 2
    np.savez(path / "rendered.npz", **out)
    return 0


def _render_one(env, camera, hole_xy: np.ndarray, offset: np.ndarray,
                look: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One pretext image and its target. ``look``: the reset seed that draws a randomised scene's
    look (and the camera effects, :meth:`PegInHoleEnv.wrist_image`); None: the plain scene."""
    import mujoco

    sim = env.unwrapped
    env.reset(seed=0 if look is None else int(look), options={"hole": tuple(hole_xy), "peg_offset": tuple(offset[:2])})
    sim.robot.reset(sim.data, sim.hole_position + offset)
    mujoco.mj_forward(sim.model, sim.data)
    image = camera.render(sim.data) if look is None else sim.wrist_image()
    return image, sim.hole_position - sim.robot.tip_position(sim.data)


# --------------------------------------------------------------------------- training
def normalise_images(batch: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float32 with ImageNet normalisation (as the encoder uses)."""
    import torch

    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (batch.permute(0, 3, 1, 2).float() / 255.0 - mean) / std


@contextlib.contextmanager
def _deterministic(seed: int) -> Iterator[None]:
    """Seed torch's global RNG and force deterministic kernels
    (``torch.use_deterministic_algorithms``, oneDNN's deterministic mode), restoring both afterwards."""
    import torch

    previous = (torch.are_deterministic_algorithms_enabled(), torch.backends.mkldnn.deterministic)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True)
        torch.backends.mkldnn.deterministic = True
        try:
            yield
        finally:
            torch.use_deterministic_algorithms(previous[0])
            torch.backends.mkldnn.deterministic = previous[1]


def make_model() -> torch.nn.Module:
    """ResNet18 (torchvision's layout and random init, from the global RNG) with a 3-output ``fc``."""
    from pih.policies.resnet import resnet18

    return resnet18(num_classes=3)


def encoder_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The model's state_dict without ``fc.*``, as contiguous fp32/int64 CPU tensors."""
    return {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items() if not k.startswith("fc.")}


def _lr_lambda(total: int, warmup_fraction: float):
    warmup = max(1, int(round(total * warmup_fraction)))

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, total - warmup)))

    return factor


def _autocast(enabled: bool):
    import torch

    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)


def train_epoch(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
                images: torch.Tensor, targets: torch.Tensor, config: PretrainConfig, generator: torch.Generator,
                bar: tqdm) -> float:
    """One pass in shuffled batches of ``images`` (N, H, W, 3) uint8 against ``targets`` (N, 3)
    (``hole_position - ee``, standardised per axis), the order drawn from ``generator``; one
    ``scheduler`` step and one ``bar`` tick per batch. Returns the mean training loss (standardised MSE)."""
    import torch

    model.train()
    order = torch.randperm(len(images), generator=generator)
    steps = len(images) // config.batch_size
    total = 0.0
    for s in range(steps):
        idx = order[s * config.batch_size:(s + 1) * config.batch_size]
        with _autocast(config.bf16):
            pred = model(normalise_images(images[idx]))
        loss = torch.nn.functional.mse_loss(pred.float(), targets[idx])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        total += loss.item()
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.4f}")
    return total / steps


def predict(model: torch.nn.Module, images: torch.Tensor, batch_size: int = 128) -> torch.Tensor:
    """Model outputs (N, 3) in eval mode, fp32 (as a frozen encoder with its head would run), for
    ``images`` (N, H, W, 3) uint8; standardised targets (multiply by the std, add the mean: m)."""
    import torch

    model.eval()
    with torch.no_grad():
        return torch.cat([model(normalise_images(images[i:i + batch_size])) for i in range(0, len(images), batch_size)])


def heldout_metrics(pred_m: np.ndarray, target_m: np.ndarray, mean_m: np.ndarray, std_m: np.ndarray) -> dict:
    """Losses (standardised MSE) and errors in mm of the predictions and of predicting the training mean."""
    base = np.broadcast_to(mean_m, target_m.shape)

    def stats(p: np.ndarray) -> dict:
        err = p - target_m
        return {"loss": float(np.mean((err / std_m) ** 2)),
                "rmse_mm": (np.sqrt(np.mean(err ** 2, axis=0)) * 1e3).tolist(),
                "mean_error_mm": float(np.mean(np.linalg.norm(err, axis=1)) * 1e3)}

    model, baseline = stats(pred_m), stats(base)
    return {**model, **{f"baseline_{k}": v for k, v in baseline.items()}}


def render_datasets(seed: int, config: PretrainConfig, env_config: EnvConfig, progress: bool) -> dict:
    """``{"train": (images, targets), "held-out": (images, targets)}`` from independent seeded streams."""
    train_ss, heldout_ss = np.random.SeedSequence(int(seed)).spawn(2)
    poses = {"train": sample_poses(np.random.default_rng(train_ss), config.images, config, env_config),
             "held-out": sample_poses(np.random.default_rng(heldout_ss), config.heldout_images, config, env_config)}
    return render_isolated(poses, env_config, progress)


def fit(seed: int, config: PretrainConfig, train: tuple[np.ndarray, np.ndarray], heldout: tuple[np.ndarray, np.ndarray],
        progress: bool) -> tuple[dict[str, torch.Tensor], list[dict], dict]:
    """Train on (images, targets m), evaluating on held-out after each epoch.

    Returns (encoder state_dict without fc, per-epoch history, final held-out metrics with the
    target mean and std used for standardisation).
    """
    import torch
    from tqdm import tqdm

    mean, std = train[1].mean(axis=0), train[1].std(axis=0) + 1e-6  # float32, (3,) m
    images, targets = torch.from_numpy(train[0]), torch.from_numpy((train[1] - mean) / std).float()
    held_images, held_targets = torch.from_numpy(heldout[0]), heldout[1].astype(np.float64)
    history = []
    with _deterministic(seed):
        model = make_model()
        generator = torch.Generator().manual_seed(int(seed))
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        steps = config.epochs * (config.images // config.batch_size)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(steps, config.warmup_fraction))
        with tqdm(total=steps, desc="pretrain", unit="step", file=sys.stderr, disable=not progress, leave=False) as bar:
            for epoch in range(config.epochs):
                train_loss = train_epoch(model, optimizer, scheduler, images, targets, config, generator, bar)
                pred = predict(model, held_images).numpy().astype(np.float64) * std + mean
                metrics = heldout_metrics(pred, held_targets, mean, std)
                history.append({"epoch": epoch + 1, "train_loss": train_loss, "heldout_loss": metrics["loss"],
                                "heldout_mean_error_mm": metrics["mean_error_mm"]})
        state = encoder_state(model)
    return state, history, {**metrics, "target_mean_m": mean.tolist(), "target_std_m": std.tolist()}


def pretrain(seed: int, config: PretrainConfig, progress: bool = True,
             env_config: EnvConfig | None = None) -> tuple[dict, dict[str, torch.Tensor]]:
    """Render (in ``env_config``, default today's ideal env), train and evaluate; returns (JSON
    record without file names, encoder state_dict)."""
    import torch

    from pih.envs.peg_in_hole import EnvConfig
    from pih.provenance import provenance

    env_config = env_config or EnvConfig()
    t0 = time.perf_counter()
    data = render_datasets(seed, config, env_config, progress)
    t_render = time.perf_counter() - t0
    state, history, metrics = fit(seed, config, data["train"], data["held-out"], progress)
    total = time.perf_counter() - t0
    record = {
        **record_header("pih-sim-encoder", seed, config, env_config),
        "pretext": {"target": TARGET, "target_mean_m": metrics.pop("target_mean_m"),
                    "target_std_m": metrics.pop("target_std_m"),
                    "loss": "MSE of per-axis standardised targets, encoder in eval mode, linear fc read-out"},
        "input_normalisation": {"scale": 1 / 255, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                                "layout": "(N, 3, H, W) RGB"},
        "heldout": metrics,
        "history": history,
        "seconds": {"render": t_render, "train": total - t_render, "total": total},
        "torch_threads": torch.get_num_threads(),
        "provenance": provenance(),
    }
    return record, state
