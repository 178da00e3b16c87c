"""The deployment path: a trained controller as one ONNX graph, and a policy that runs it.

:func:`export` writes the whole :class:`~pih.policies.controllers.PolicyModule` of a run folder
(image encoder with its ImageNet input normalisation, feature MLP, head, the train-split
normalisation buffers) as one ONNX graph (``pih export``). Its inputs are the observation keys
the controller reads, in the order ``image``, ``ft``, ``ee``, with the dtypes and units of the
environment (no preprocessing outside the graph); the batch axis is dynamic:

- ``image`` (B, 60, 60, 3) uint8 RGB, as the wrist camera gives it;
- ``ft`` (B, 6) float32, N and N*m, sensor frame;
- ``ee`` (B, 3) float32, m, peg tip in the base frame;
- output ``action`` (B, 3) float32, m, base frame (the set-point change the env clips to 2 mm);
  for a chunked head (``pih train --chunk H``) the chunk of the next H actions (B, H, 3), executed
  by :mod:`pih.policies.chunking` as the metadata's ``chunking`` says (present only then).

The model's ``metadata_props`` say what it is (:data:`META_KEYS`): the controller spec (name,
keys, goal independence), the environment config of the training data (JSON of
``EnvConfig.to_dict()``), and provenance (checkpoint, weights hash, dataset fingerprint, versions);
a chunked head's ``chunking`` (JSON of :meth:`pih.policies.chunking.ChunkSpec.to_dict`).

:class:`OnnxPolicy` runs the file with ONNX Runtime alone (numpy in, numpy out, no torch) behind
the interface of :class:`pih.policies.policy.Policy`: ``select_action`` / ``select_actions``,
``spec``, ``env_config``, ``chunking``. :class:`OnnxSource` is the same file as a
:class:`pih.evaluate.PolicySource`, for closed-loop evaluation of the exact exported artefact (a
chunked file through the same chunk executor as its checkpoint).
"""

from __future__ import annotations

import copy
import functools
import io
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from pih.errors import PihError
from pih.policies.chunking import ChunkSpec
from pih.policies.registry import ACTION_DIM, LOW_DIM_KEYS, ControllerSpec, observation_array

if TYPE_CHECKING:
    import onnxruntime as ort
    import torch

    from pih.envs.peg_in_hole import EnvConfig
    from pih.evaluate import BatchPolicy
    from pih.policies.policy import Policy

EXPORT_FORMAT = "pih-onnx-policy"
EXPORT_FORMAT_VERSION = 1
OPSET = 17
"""ONNX opset of the exported graph (ONNX Runtime 1.18+ runs it)."""
OUTPUT_NAME = "action"
DTYPES: dict[str, type] = {"image": np.uint8, "ft": np.float32, "ee": np.float32}
"""Input dtype per observation key (the environment's)."""
META_KEYS = ("pih_format", "format_version", "controller", "controller_name", "goal_independent", "inputs",
             "env_config", "provenance", "units")
"""Keys of the model's ``metadata_props`` (values are strings; JSON where structured); a chunked
head's file has :data:`CHUNK_KEY` too."""
CHUNK_KEY = "chunking"
"""Metadata key of a chunked head's :class:`ChunkSpec` (JSON); absent: one action per prediction."""
UNITS = "image uint8 RGB (B,H,W,3); ft float32 N, N*m (B,6); ee float32 m base frame (B,3) -> action float32 m base frame (B,3)"
"""The ``units`` metadata (and the model's ``doc_string``) of a one-action head (:func:`units`: any head)."""
PARITY_TOLERANCE = 1e-5
"""Largest |ONNX Runtime - PyTorch| action difference (m) :func:`export` accepts on its check inputs."""


# ------------------------------------------------------------------------------------ export
@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export` wrote: the file, its controller and inputs, size, and the largest
    difference (m) between ONNX Runtime and PyTorch actions on the check inputs."""

    out: Path
    controller: str
    inputs: tuple[str, ...]
    file_bytes: int
    max_abs_diff: float
    seconds: float

    def line(self) -> str:
        """One line: the file written, its size, the controller and the ONNX/PyTorch parity (m)."""
        size = f"{self.file_bytes / 1e6:.1f} MB" if self.file_bytes >= 1e6 else f"{self.file_bytes / 1e3:.0f} kB"
        return (f"exported {self.controller} (inputs {', '.join(self.inputs)}) -> {self.out} {size}; "
                f"ONNX Runtime vs PyTorch max |diff| {self.max_abs_diff:.2g} m in {self.seconds:.1f} s")


def export(checkpoint: str | Path, out: str | Path, force: bool = False, opset: int = OPSET) -> ExportSummary:
    """Write the controller of run folder ``checkpoint`` as one ONNX graph at ``out`` (atomically).

    The graph is checked with ``onnx.checker`` and run once with ONNX Runtime against PyTorch
    on a few inputs. Raises :class:`PihError` when the checkpoint is missing, invalid or gives
    non-finite actions, ``out`` exists and ``force`` is false, or ``out`` is a folder.
    """
    from pih.io import output_path
    from pih.policies.policy import Policy

    start = time.perf_counter()
    out = Path(out)
    _check_out(out, force)
    policy = Policy.load(checkpoint)
    inputs = check_inputs(policy.spec, _image_shape(policy.env_config))
    if not np.isfinite(policy.select_actions(inputs)).all():
        raise PihError(f"checkpoint {checkpoint} gives non-finite actions on the check inputs; its weights are "
                       "probably not finite (diverged): retrain it")
    model_bytes = onnx_bytes(policy, opset)
    with output_path(out, force) as tmp:  # without force, never over a file another process wrote meanwhile
        tmp.write_bytes(model_bytes)
        diff = max_abs_diff(policy, OnnxPolicy(tmp), inputs)
        if not diff <= PARITY_TOLERANCE:
            raise RuntimeError(f"exported graph disagrees with PyTorch by {diff:.3g} m (> {PARITY_TOLERANCE} m)")
    return ExportSummary(out, policy.spec.name, policy.spec.keys, out.stat().st_size, diff,
                         time.perf_counter() - start)


def _check_out(out: Path, force: bool) -> None:
    if out.is_dir():
        raise PihError(f"--out {out} is a folder; give the path of the .onnx file to write")
    if out.exists() and not force:
        raise PihError(f"{out} already exists; pass --force to replace it")


def keyed_module(module: "torch.nn.Module", keys: tuple[str, ...]) -> "torch.nn.Module":
    """``module`` (image, ft, ee) behind positional inputs that are the controller's ``keys`` only,
    so the graph declares exactly the inputs it reads (the exporter would prune unused ones)."""
    from torch import nn

    class KeyedInputs(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = module

        def forward(self, *tensors: "torch.Tensor") -> "torch.Tensor":
            given = dict(zip(keys, tensors))
            return self.policy(given.get("image"), given.get("ft"), given.get("ee"))

    return KeyedInputs().eval()


def full_size_normalisation(module: "torch.nn.Module", image_shape: tuple[int, int, int]) -> "torch.nn.Module":
    """``module`` (a :class:`~pih.policies.controllers.PolicyModule`), or a copy of it whose image
    encoder subtracts the ImageNet mean and divides by the std with constants of the image's full
    size, (1, 3, H, W), instead of (1, 3, 1, 1): the same operations on the same values, so the
    same bits (``tests/test_export.py``). In an int8 file ONNX Runtime runs the quantised
    convolutions channels-last and folds the image's NHWC -> NCHW transpose away, which leaves
    the mean and std broadcast as (1, 1, 1, 3) over (B, 60, 60, 3): its slow per-element path
    (82 against 17 us for one such node on a 60x60 image). On the AVX2 VM (2026-12-17, the bench's
    checkpoint, 40 alternated blocks of 50 calls) full-size constants took an int8 call's p50 from
    3.55 to 3.26 ms on both cores and 4.67 to 4.41 ms on one thread, faster in 90 and 95 % of the
    blocks; fp32 files stay channels-first and did not move (5.24 / 5.29 ms). Batches broadcast
    over the batch axis only. ``module`` itself is left as it is (returned unchanged when it sees
    no image)."""
    encoder = getattr(module, "encoder", None)
    if encoder is None:
        return module
    module = copy.deepcopy(module)
    height, width, _ = image_shape
    for name in ("mean", "std"):
        setattr(module.encoder, name, getattr(module.encoder, name).expand(1, 3, height, width).contiguous())
    return module


def onnx_bytes(policy: "Policy", opset: int = OPSET) -> bytes:
    """The serialised ONNX model of ``policy.module`` with its metadata, checked by ``onnx.checker``."""
    import onnx
    import torch

    keys = policy.spec.keys
    image_shape = _image_shape(policy.env_config)
    sample = tuple(torch.from_numpy(a) for a in check_inputs(policy.spec, image_shape, 2).values())
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter is deprecated; the dynamo one needs onnxscript
        torch.onnx.export(
            keyed_module(full_size_normalisation(policy.module, image_shape), keys), sample, buffer,
            input_names=list(keys),
            output_names=[OUTPUT_NAME], dynamic_axes={k: {0: "batch"} for k in (*keys, OUTPUT_NAME)},
            opset_version=opset, do_constant_folding=True, dynamo=False,
        )
    model = onnx.load_from_string(buffer.getvalue())
    model.producer_name = "pih"
    model.doc_string = f"pih controller {policy.spec.name}: {units(policy.chunking.size)}"
    onnx.helper.set_model_props(model, metadata(policy))
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()


def units(chunk: int) -> str:
    """:data:`UNITS` for a head of ``chunk`` actions: the inputs as they are, the output ``action``
    (B,3), or for a chunked head the chunk of the next H actions (B,H,3)."""
    if chunk == 1:
        return UNITS
    inputs, arrow, _ = UNITS.partition(" -> ")
    return f"{inputs}{arrow}action float32 m base frame chunk of the next {chunk} actions (B,{chunk},3)"


_LAST_EPOCH = 253402300799
"""9999-12-31T23:59:59Z: the last second with ISO 8601's four-digit year (and within a 64-bit time_t)."""


def exported_at() -> str:
    """The export's time, ISO 8601 with its UTC offset: now, local time; or ``$SOURCE_DATE_EPOCH``
    (whole seconds since 1970, UTC) where it is set, so that two exports of one checkpoint are the
    same bytes (the reproducible-builds convention); :class:`PihError` when it is not such a number
    (ASCII digits, at most :data:`_LAST_EPOCH`)."""
    import os

    given = os.environ.get("SOURCE_DATE_EPOCH")
    if given is None:
        return time.strftime("%Y-%m-%dT%H:%M:%S%z")
    text = given.strip()
    if not (text.isascii() and text.isdigit() and len(text) <= 12) or int(text) > _LAST_EPOCH:
        raise PihError(f"SOURCE_DATE_EPOCH must be whole seconds since 1970 (UTC), got {given!r} "
                       "(ASCII digits, at most 253402300799: 9999-12-31T23:59:59Z)")
    return time.strftime("%Y-%m-%dT%H:%M:%S+0000", time.gmtime(int(text)))


def metadata(policy: "Policy") -> dict[str, str]:
    """The ``metadata_props`` of the exported model (:data:`META_KEYS`)."""
    from pih.policies.encoders import file_sha256
    from pih.policies.policy import MODEL_FILE
    from pih.provenance import provenance

    config = policy.config
    source = {
        "checkpoint": str(policy.run_dir), "model_sha256": file_sha256(Path(policy.run_dir) / MODEL_FILE),
        "dataset_fingerprint": (config.get("dataset") or {}).get("fingerprint"),
        "encoder": config.get("encoder"), "train_config": config.get("train_config"),
        "trained_with": config.get("provenance"), "exported_with": provenance(),
        "exported_at": exported_at(),
    }
    if config.get("augmentation") is not None:  # how the training images were augmented; the graph is the same
        source["augmentation"] = config["augmentation"]
    chunking = policy.chunking
    return {
        "pih_format": EXPORT_FORMAT, "format_version": str(EXPORT_FORMAT_VERSION),
        "controller": json.dumps(policy.spec.to_dict()), "controller_name": policy.spec.name,
        "goal_independent": json.dumps(policy.spec.goal_independent), "inputs": json.dumps(list(policy.spec.keys)),
        "env_config": json.dumps(policy.env_config), "provenance": json.dumps(source), "units": units(chunking.size),
        **({CHUNK_KEY: json.dumps(chunking.to_dict())} if chunking.size > 1 else {}),
    }


def check_inputs(spec: ControllerSpec, image_shape: tuple[int, int, int], batch: int = 5,
                 seed: int = 0) -> dict[str, np.ndarray]:
    """Stacked observations of the controller's keys for export checks: random images and
    F/T and tip positions of the magnitudes the env gives (N; m near the hole)."""
    rng = np.random.default_rng(seed)
    made = {
        "image": rng.integers(0, 256, (batch, *image_shape), dtype=np.uint8),
        "ft": rng.normal(0.0, [2.0, 2.0, 5.0, 0.2, 0.2, 0.05], (batch, 6)).astype(np.float32),
        "ee": (np.array([0.5, 0.0, 0.05]) + rng.uniform(-0.02, 0.02, (batch, 3))).astype(np.float32),
    }
    return {k: made[k] for k in spec.keys}


def max_abs_diff(policy: "Policy", onnx_policy: "OnnxPolicy", batch: Mapping[str, np.ndarray]) -> float:
    """Largest absolute difference (m) between the two policies' actions (or chunks) on ``batch``."""
    return float(np.max(np.abs(policy.select_actions(batch) - onnx_policy.select_actions(batch))))


def _image_shape(env_config: Mapping[str, Any]) -> tuple[int, int, int]:
    size = int((env_config.get("scene") or {}).get("image_size", 60))
    return (size, size, 3)


# ------------------------------------------------------------------------------------ runtime
def deployment_threads() -> int:
    """Intra-op threads of a deployed policy (:func:`pih.threads.deployment_threads`: every core).

    A control loop waits for its action, so the policy may use the whole machine while it runs:
    on the 2-core benchmark machine, batch-1 latency is ~1.7 ms on 2 threads against ~3 ms on one
    (``make bench``, policy). Rollouts in parallel workers pass ``threads=1`` instead.
    """
    from pih.threads import deployment_threads as policy

    return policy()


def session_options(threads: int | None = None, optimization: str = "all") -> "ort.SessionOptions":
    """ONNX Runtime options for a control loop: ``threads`` intra-op threads (None: every core,
    :func:`deployment_threads`), sequential execution, graph optimisation ``all`` / ``extended``
    / ``basic`` / ``none``."""
    import onnxruntime as ort

    levels = {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
              "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
              "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
              "none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL}
    if optimization not in levels:
        raise PihError(f"unknown ONNX Runtime optimisation {optimization!r}; choose one of: {', '.join(levels)}")
    threads = deployment_threads() if threads is None else threads
    if threads < 1:
        raise PihError(f"ONNX Runtime threads must be >= 1, got {threads}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = levels[optimization]
    options.log_severity_level = 3
    return options


class OnnxPolicy:
    """An exported controller run by ONNX Runtime on the CPU, a drop-in for
    :class:`pih.policies.policy.Policy` in a rollout loop.

    ``spec`` (:class:`ControllerSpec`), ``env_config`` (the training data's
    ``EnvConfig.to_dict()``), ``metadata`` (all ``metadata_props``, JSON values decoded),
    ``keys`` (the graph's inputs), ``chunking`` (:class:`ChunkSpec`; a chunked head's
    ``select_actions`` gives chunks (B, H, 3), executed by :mod:`pih.policies.chunking`). Raises
    :class:`PihError` for a missing file, a file that is not ONNX, or an ONNX model that was not
    written by :func:`export`.
    """

    def __init__(self, path: str | Path, threads: int | None = None, optimization: str = "all") -> None:
        self.path = Path(path)
        self._session = _open_session(self.path, session_options(threads, optimization))
        self.metadata = _read_metadata(self._session, self.path)
        try:
            self.spec = ControllerSpec.from_dict(self.metadata["controller"])
        except (KeyError, TypeError, ValueError) as exc:
            raise PihError(f"{self.path}: the controller in its metadata is malformed ({exc}); export it again") from exc
        self.keys: tuple[str, ...] = tuple(i.name for i in self._session.get_inputs())
        if set(self.keys) != set(self.spec.keys):
            raise PihError(f"{self.path}: graph inputs {list(self.keys)} differ from the controller's keys {list(self.spec.keys)}")
        self._image_shape = _image_shape(self.env_config)
        graph_image = next((list(i.shape[1:]) for i in self._session.get_inputs() if i.name == "image"), None)
        if graph_image is not None and graph_image != list(self._image_shape):
            raise PihError(f"{self.path}: the graph's image input is {graph_image} per row and its metadata's "
                           f"env config says {list(self._image_shape)}; export it again")
        self.chunking: ChunkSpec = _read_chunking(self.metadata, self._session, self.path)
        """The head's chunk and its execution (metadata ``chunking``; absent: a chunk of 1)."""
        self.precision: str = str(self.metadata.get("precision", "fp32"))
        """``fp32`` (:func:`export`) or ``int8`` (:mod:`pih.quantize`)."""
        if self.precision == "int8":
            _warn_if_int8_saturates(self.path, self.metadata)
            _warn_if_int8_clamps_forces(self.path, self.metadata)

    @property
    def env_config(self) -> dict:
        """The environment the training data came from (compare before evaluating)."""
        return self.metadata["env_config"]

    @property
    def goal_independent(self) -> bool:
        """Whether the controller reads no ``ee`` (so it can follow a moved hole)."""
        return self.spec.goal_independent

    def select_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Action (3,) float32, metres, for one observation dict (``image``, ``ft``, ``ee``);
        a chunked head's chunk (H, 3)."""
        self._require(obs)
        return self._run({k: np.asarray(obs[k])[None] for k in self.keys}, 1)[0]

    def select_actions(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Actions (B, 3) float32, metres, for stacked observations: ``image`` (B, 60, 60, 3)
        uint8, ``ft`` (B, 6), ``ee`` (B, 3). Only the keys the controller reads are required; an
        image that is not integers 0 to 255, or an ``ft`` or ``ee`` that is not finite, raises
        ``ValueError`` (:func:`~pih.policies.registry.image_array`, :func:`~pih.policies.registry.low_dim_array`).
        A chunked head gives chunks (B, H, 3)."""
        self._require(obs)
        arrays = {k: np.asarray(obs[k]) for k in self.keys}
        return self._run(arrays, len(arrays[self.keys[0]]))

    def _require(self, obs: Mapping[str, np.ndarray]) -> None:
        missing = [k for k in self.keys if k not in obs]
        if missing:
            raise ValueError(f"controller {self.spec.name} needs observation keys {list(self.keys)}; missing {missing}")

    def _run(self, arrays: dict[str, np.ndarray], batch: int) -> np.ndarray:
        feed = {}
        for key, arr in arrays.items():
            feed[key] = observation_array(key, arr, (batch, *(self._image_shape if key == "image"
                                                              else (LOW_DIM_KEYS[key],))))
        return self._session.run(None, feed)[0]


def _open_session(path: Path, options: Any):
    import onnxruntime as ort

    if not path.is_file():
        raise PihError(f"ONNX policy {path} does not exist (write one with `pih export`)")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - ORT raises its own Fail/InvalidProtobuf for foreign files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PihError(f"{path} is not a readable ONNX model ({first[:200]})") from exc


def _warn_if_int8_saturates(path: Path, metadata: Mapping[str, Any]) -> None:
    """Warn when an int8 file with signed 8-bit weights (``int8_weights`` int8; before it,
    ``int8_weight_bits`` 8 or absent) runs on a CPU whose uint8 x int8 kernels sum in saturating
    16-bit lanes (:func:`pih.quantize.int8_weights`)."""
    from pih.quantize import int8_weights

    full_range_signed = metadata.get("int8_weights", "int8") == "int8" and str(metadata.get("int8_weight_bits", "8")) == "8"
    if full_range_signed and int8_weights() == "uint8":
        warnings.warn(f"{path}: signed 8-bit int8 weights on a CPU without VNNI, whose int8 kernels may saturate; "
                      "export it again on this machine (uint8 weights)", RuntimeWarning, stacklevel=3)


def _warn_if_int8_clamps_forces(path: Path, metadata: Mapping[str, Any]) -> None:
    """Warn when an int8 file was quantised as a whole graph (files before ``int8_plan``), which
    clamps its F/T input to the range of the demonstrations it was calibrated on
    (:mod:`pih.quantize`)."""
    if "int8_plan" not in metadata:
        warnings.warn(f"{path}: int8 file quantised as a whole graph, which clamps the F/T input to the "
                      "demonstrations' range (in closed loop it lost 5 points of full insertion on the AVX2 VM); "
                      "export it again (the image trunk alone in int8)", RuntimeWarning, stacklevel=3)


def _read_metadata(session: Any, path: Path) -> dict[str, Any]:
    props = dict(session.get_modelmeta().custom_metadata_map)
    if props.get("pih_format") != EXPORT_FORMAT:
        raise PihError(f"{path} is an ONNX model but not a pih policy (no pih_format={EXPORT_FORMAT!r}); export one with `pih export`")
    try:
        version = int(props["format_version"])
        if version > EXPORT_FORMAT_VERSION:
            raise ValueError(f"format_version {version} is newer than this pih ({EXPORT_FORMAT_VERSION})")
        decoded = {k: json.loads(props[k]) for k in ("controller", "goal_independent", "inputs", "env_config", "provenance")}
        if "controller_name" not in props:  # the name `pih eval` records
            raise KeyError("controller_name")
        if CHUNK_KEY in props:  # a chunked head's file only
            decoded[CHUNK_KEY] = json.loads(props[CHUNK_KEY])
        if not isinstance(decoded["env_config"], dict):
            raise ValueError("env_config is not an object")
    except (KeyError, ValueError, TypeError) as exc:
        raise PihError(f"{path}: malformed pih metadata ({type(exc).__name__}: {exc}); export it again") from exc
    return {**props, **decoded}


def _read_chunking(metadata: Mapping[str, Any], session: Any, path: Path) -> ChunkSpec:
    """The file's :class:`ChunkSpec`, checked against the graph's output shape (H, 3) per row."""
    try:
        spec = ChunkSpec.from_dict(metadata.get(CHUNK_KEY))
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise PihError(f"{path}: malformed chunking metadata ({exc}); export it again") from exc
    want = [ACTION_DIM] if spec.size == 1 else [spec.size, ACTION_DIM]
    have = list(session.get_outputs()[0].shape[1:])
    if all(isinstance(d, int) for d in have) and have != want:  # (symbolic dims: nothing to compare)
        raise PihError(f"{path}: the graph's output {session.get_outputs()[0].shape} does not match its chunking "
                       f"metadata (chunk {spec.size}); export it again")
    return spec


# ------------------------------------------------------------------------------------ evaluation
@functools.lru_cache(maxsize=8)
def _cached_metadata(path: str, version: object) -> dict[str, Any]:
    """Metadata of the file at ``path`` as it is at ``version`` (mtime, size): read once."""
    return OnnxPolicy(path, threads=1, optimization="none").metadata


@dataclass(frozen=True)
class OnnxSource:
    """An exported file as a :class:`pih.evaluate.PolicySource` (picklable; loads in each worker),
    so ``pih eval`` can roll out the exact artefact that goes on the robot."""

    path: Path
    threads: int = 1

    def _metadata(self) -> dict[str, Any]:
        path = Path(self.path)
        stat = path.stat() if path.is_file() else None
        return _cached_metadata(str(path.resolve()), stat and (stat.st_mtime_ns, stat.st_size))

    def describe(self) -> str:
        """The file's path (the record's ``checkpoint``)."""
        return str(self.path)

    def name(self) -> str:
        """The controller's name in the file's metadata."""
        return str(self._metadata()["controller_name"])

    def keys(self) -> tuple[str, ...]:
        """The observation keys the exported controller reads."""
        return ControllerSpec.from_dict(self._metadata()["controller"]).keys

    def env_config(self) -> "EnvConfig":
        """The env config the exported controller was trained in (its metadata's); :class:`PihError`
        when this version does not know it."""
        from pih.envs.peg_in_hole import EnvConfig

        try:
            return EnvConfig.from_dict(dict(self._metadata()["env_config"]))
        except TypeError as exc:
            raise PihError(f"{self.path} has an env config this version does not know ({exc}); export it again") from exc

    def training_seed(self) -> int | None:
        """The seed its checkpoint was trained with (the metadata's ``provenance.train_config.seed``);
        None where not recorded."""
        from pih.evaluate import recorded_seed

        return recorded_seed((self._metadata().get("provenance") or {}).get("train_config"))

    def goal_independent(self) -> bool:
        """Whether the exported controller reads no ``ee`` (its metadata says)."""
        return bool(self._metadata()["goal_independent"])

    def load(self) -> "BatchPolicy":
        """The file under ONNX Runtime (``threads`` intra-op threads) as a :class:`pih.evaluate.BatchPolicy`:
        actions (B, 3) m, base frame; a chunked head through :class:`~pih.policies.chunking.ChunkedPolicy`."""
        from pih.evaluate import StatelessPolicy
        from pih.policies.chunking import ChunkedPolicy

        policy = OnnxPolicy(self.path, self.threads)
        if policy.chunking.size > 1:
            return ChunkedPolicy(policy.select_actions, policy.spec.keys, policy.chunking)
        return StatelessPolicy(policy.select_actions, policy.spec.keys)
