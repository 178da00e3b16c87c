"""The image encoder: ResNet18 (torchvision's layout, :mod:`pih.policies.resnet`) without its
classifier, and where its weights come from.

:class:`ImageEncoder` maps a batch of raw wrist images, uint8 ``(B, 60, 60, 3)`` RGB (HWC, as the
environment returns them), to the 512-d feature ``f^I`` ``(B, 512)`` float32 that ResNet18's global
average pool produces. Scaling to [0, 1] and the ImageNet mean/std normalisation happen inside the
module, so a checkpoint takes images exactly as the camera gives them.

Weights (``--encoder-weights``), resolved by :func:`resolve_encoder_weights`:

- ``sim``: a ResNet18 pre-trained by this project on rendered wrist images
  (:func:`pih.policies.pretrain.ensure_sim_encoder`, seed 0, built and cached on first use).
- ``ssl``: the same network pre-trained self-supervised (SimCLR) on the same kind of rendered
  wrist images, with no label (:func:`pih.policies.pretrain_ssl.ensure_ssl_encoder`, seed 0, built
  and cached on first use): the control for the supervision in ``sim``.
- ``imagenet``: torchvision's ``IMAGENET1K_V1``, read from the torch hub cache only (never
  downloaded here).
- ``random``: torchvision's default initialisation drawn with torch seed 0, then frozen.
- a path to a ``.pth`` (a ``state_dict``, loaded with ``weights_only=True``) or ``.safetensors``
  file holding a ResNet18 ``state_dict``; ``fc.*`` keys are ignored.

Each source has a ``weights_id`` that names its exact weights (the file's SHA-256 for files), the
key under which image features are cached.

torchvision itself is not imported (:mod:`pih.policies.resnet` says why). Import order does not
matter: :mod:`pih.sim.render` loads triton (which torchvision and ``torch._dynamo`` import, and
whose bundled LLVM used to segfault a process once Mesa's llvmpipe had created a GL context)
before its first GL context (``tests/test_render.py``).
"""

from __future__ import annotations

import copy
import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import torch
from torch import nn

from pih.errors import PihError
from pih.policies.registry import FEATURE_DIM  # noqa: F401 - re-exported
from pih.policies.resnet import IMAGENET1K_V1_URL, resnet18

if TYPE_CHECKING:
    from pih.envs.peg_in_hole import EnvConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

ENCODER_ARCH = "resnet18-avgpool-imagenetnorm-v1"
"""Names the encoder's computation (architecture and input normalisation) in cache keys."""

RANDOM_INIT_SEED = 0
"""Torch seed of the ``random`` weights: one fixed encoder, shared by every run (and its cache)."""

WEIGHT_CHOICES = ("sim", "ssl", "imagenet", "random")


class ImageEncoder(nn.Module):
    """ResNet18 trunk: uint8 image ``(B, H, W, 3)`` RGB -> feature ``(B, 512)`` float32.

    ``H = W = 60`` in this project (the final feature map is then 2x2 before the average pool).
    ``initialise=False`` leaves the trunk's weights unset (uninitialised memory, no draws from the
    global RNG) for a caller that loads every one of them strictly next: the random
    initialisation of the 11M weights is 0.15 s a load on the AVX2 VM, paid by every evaluation.
    """

    def __init__(self, initialise: bool = True) -> None:
        super().__init__()
        trunk = resnet18(initialise=initialise)
        trunk.fc = nn.Identity()
        self.trunk = trunk
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Features (B, 512) float32 of uint8 RGB images ``image`` (B, H, W, 3), ImageNet-normalised inside."""
        x = image.permute(0, 3, 1, 2).float().div(255.0)
        return self.trunk((x - self.mean) / self.std)


@dataclass(frozen=True)
class EncoderWeights:
    """A resolved weights choice: ``spec`` as given, ``weights_id`` naming the exact weights, and
    ``path`` (None for ``random``)."""

    spec: str
    weights_id: str
    path: Path | None = None

    def build(self) -> ImageEncoder:
        """A new :class:`ImageEncoder` holding these weights, in eval mode."""
        if self.path is None:
            return random_encoder(RANDOM_INIT_SEED)
        encoder = ImageEncoder(initialise=False)
        load_trunk_weights(encoder, read_state_dict(self.path))  # strict: every weight set
        return encoder.eval()


def random_encoder(seed: int) -> ImageEncoder:
    """torchvision's default ResNet18 initialisation drawn from torch seed ``seed`` (eval mode).

    The caller's global RNG state is left untouched.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ImageEncoder().eval()


InferenceFn = Callable[[torch.Tensor], torch.Tensor]
"""uint8 image ``(B, H, W, 3)`` -> feature ``(B, 512)`` float32, under ``torch.inference_mode``."""

INFERENCE_TOLERANCE = 1e-4
"""Largest feature difference (absolute, relative to the features' scale) the optimised path may
show against eager PyTorch on its probe batch; fp32 reassociation gives about 1e-6 here."""


def inference_encoder(encoder: ImageEncoder, image_shape: tuple[int, int, int] = (60, 60, 3)) -> tuple[InferenceFn, str]:
    """A faster function equal to ``encoder`` for frozen-encoder inference, and its name.

    oneDNN's inference path: the module in ``channels_last``, traced, frozen (batch norm folded
    into the convolutions, weights as constants) and ``torch.jit.optimize_for_inference`` (which
    keeps activations in oneDNN's blocked layout between layers instead of reordering around every
    convolution). On 2 cores it extracts ~1.7x the images/s of eager PyTorch at batch 64-256
    (``make bench``, encoder). torch marks ``torch.jit`` deprecated; if tracing fails, or the
    result differs from eager on a probe batch by more than :data:`INFERENCE_TOLERANCE`, the eager
    module is returned (name ``"eager"``) with a warning, so a future torch is slower, never wrong.

    ``image_shape`` (H, W, 3) is the shape traced; other batch sizes work, other image sizes may not.

    Known cost: every call rewrites each convolution's weights into the layout its kernel wants,
    because PyTorch prepacks them for channels-last input while the kernel reads the blocked
    activations (on the AVX2 VM, one thread: 5.8 ms of an 18 ms call at batch 1, 7.4 of 110 ms at
    batch 20). Storing that layout needs an API PyTorch does not offer; any other path runs other
    kernels, hence other features (``docs/performance-history.md``).
    """
    encoder = encoder.eval()
    probe = torch.randint(0, 256, (4, *image_shape), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.jit's deprecation and tracer warnings
            module = copy.deepcopy(encoder).to(memory_format=torch.channels_last)
            # check_trace=False: the tracer's own check re-runs the module (1 s on the AVX2 VM); the
            # comparison with eager below is the check that matters, on the result after freezing
            traced = torch.jit.trace(module, probe[:2], check_trace=False)
            fast = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
        with torch.inference_mode():
            want, got = encoder(probe), fast(probe)
        diff = float((got - want).abs().max()) / max(1.0, float(want.abs().max()))
        if not diff <= INFERENCE_TOLERANCE:
            raise RuntimeError(f"differs from eager PyTorch by {diff:.3g}")
    except Exception as exc:  # noqa: BLE001 - any failure of the optional fast path falls back
        warnings.warn(f"oneDNN inference path unavailable ({type(exc).__name__}: {exc}); using eager PyTorch",
                      RuntimeWarning, stacklevel=2)
        return encoder, "eager"
    return fast, "onednn-frozen"


_FROZEN: dict[tuple[str, tuple[int, int, int]], tuple[InferenceFn, str]] = {}
"""This process's frozen encoders by (digest of the weights, image shape); see :func:`shared_inference_encoder`."""
_FROZEN_KEEP = 2


def weights_digest(module: nn.Module) -> str:
    """SHA-256 (hex) of ``module``'s state (names, dtypes, shapes and bytes, in state-dict order):
    equal digests, equal functions. About 30 ms for a ResNet18."""
    digest = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().data)
    return digest.hexdigest()


def shared_inference_encoder(encoder: ImageEncoder,
                             image_shape: tuple[int, int, int] = (60, 60, 3)) -> tuple[InferenceFn, str]:
    """:func:`inference_encoder` made once per process for the same weights: every checkpoint of
    a study shares its frozen encoder, and tracing and freezing it costs about 0.5 s, so an
    evaluation worker that loads one checkpoint after another reuses the function already built
    (the same graph: the same features, bit for bit). The last :data:`_FROZEN_KEEP` are kept; an
    eager fallback is the caller's own module and is not kept."""
    key = (weights_digest(encoder), tuple(image_shape))
    if key in _FROZEN:
        return _FROZEN[key]
    fast, name = inference_encoder(encoder, image_shape)
    if name == "eager":
        return fast, name  # the module itself, not a copy: not shared
    while len(_FROZEN) >= _FROZEN_KEEP:
        _FROZEN.pop(next(iter(_FROZEN)))
    _FROZEN[key] = (fast, name)
    return fast, name


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def imagenet_cache_path() -> Path:
    """Where torchvision keeps ``IMAGENET1K_V1`` for resnet18 in the torch hub cache."""
    return Path(torch.hub.get_dir()) / "checkpoints" / IMAGENET1K_V1_URL.rsplit("/", 1)[-1]


def resolve_encoder_weights(spec: str, progress: bool = True, pretext_env: "EnvConfig | None" = None) -> EncoderWeights:
    """Turn an ``--encoder-weights`` value into :class:`EncoderWeights` (files must exist).

    ``sim`` and ``ssl`` may build the project's pre-trained encoder on first use (minutes, cached after).
    ``pretext_env``: the env ``sim``'s pretext images are rendered in (None: the ideal one;
    :func:`pih.envs.conditions.pretext_env_config`). Raises :class:`PihError` with a one-line fix
    when the weights are not available.
    """
    if spec == "random":
        return EncoderWeights(spec, f"random-seed{RANDOM_INIT_SEED}")
    if spec == "imagenet":
        return _imagenet_weights()
    if spec == "sim":
        return _sim_weights(progress, pretext_env)
    if spec == "ssl":
        return _ssl_weights(progress)
    path = Path(spec).expanduser()
    if not path.is_file():
        raise PihError(f"--encoder-weights {spec!r}: no such file; use one of {', '.join(WEIGHT_CHOICES)} "
                       "or a .pth/.safetensors path")
    return EncoderWeights(spec, f"file-{file_sha256(path)[:16]}", path.resolve())


def _imagenet_weights() -> EncoderWeights:
    path = imagenet_cache_path()
    if not path.is_file():
        raise PihError(
            f"ImageNet weights for resnet18 are not in the torch hub cache ({path}); on a machine with internet run "
            "`python -c \"import torchvision; torchvision.models.resnet18(weights='IMAGENET1K_V1')\"` and copy "
            f"{path.name} to that folder, or pass --encoder-weights /path/to/{path.name}"
        )
    return EncoderWeights("imagenet", f"imagenet1k-v1-{file_sha256(path)[:16]}", path)


def _sim_weights(progress: bool, pretext_env: "EnvConfig | None" = None) -> EncoderWeights:
    try:
        from pih.policies.pretrain import ensure_sim_encoder
    except ModuleNotFoundError as exc:
        if exc.name != "pih.policies.pretrain":
            raise
        raise PihError("the 'sim' encoder is not available in this version; "
                       "use --encoder-weights imagenet, random or a weights file") from exc
    path = Path(ensure_sim_encoder(seed=0, progress=progress, env_config=pretext_env))
    return EncoderWeights("sim", f"sim-{file_sha256(path)[:16]}", path)


def _ssl_weights(progress: bool) -> EncoderWeights:
    from pih.policies.pretrain_ssl import ensure_ssl_encoder

    path = Path(ensure_ssl_encoder(seed=0, progress=progress))
    return EncoderWeights("ssl", f"ssl-{file_sha256(path)[:16]}", path)


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Tensors of a ``.safetensors`` or ``.pth``/``.pt`` state_dict file (no pickled code is run)."""
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a user error here
        raise PihError(f"cannot read encoder weights {path}: {type(exc).__name__}: {exc}") from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise PihError(f"encoder weights {path} are not a state_dict of tensors")
    return state


def load_trunk_weights(encoder: ImageEncoder, state: dict[str, torch.Tensor]) -> None:
    """Load a torchvision resnet18 ``state_dict`` (``fc.*`` ignored) into ``encoder.trunk``."""
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    try:
        encoder.trunk.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise PihError(f"encoder weights do not fit torchvision's resnet18: {first}") from exc
