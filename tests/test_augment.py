"""Image augmentation (random shift): the image operation, the cached feature copies of the train
split, training with it (frozen and fine-tuned encoder), its record in the checkpoint and the
export, and the default that leaves every run as it was."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import pih.train as train_mod
from pih.cli import main
from pih.data import augment, features
from pih.data.demos import open_demos
from pih.data.hdf5 import content_hash
from pih.errors import PihError
from pih.policies.encoders import resolve_encoder_weights
from pih.policies.policy import Policy
from pih.policies.registry import get_controller
from pih.train import TrainConfig, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FAST = dict(epochs=2, batch_size=64, encoder_weights="random")
TRAIN_CONFIG_KEYS = ["data", "controller", "out", "horizon", "seed", "encoder_weights", "eef", "epochs",
                     "batch_size", "lr", "lr_min_ratio", "weight_decay", "patience", "select", "hidden",
                     "finetune", "encoder_store", "resume", "force"]
"""config.json's ``train_config`` keys of a default run before augmentation existed."""


PAD = 3
"""The runs' pad: no other test module caches copies at it, so this module computes them."""


@pytest.fixture()
def computed(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the feature passes (each call of ``compute_image_features`` appends its image count)."""
    calls: list[int] = []
    compute = features.compute_image_features

    def counting(path, encoder, progress=True, batch_size=256, names=None, **kw):
        out = compute(path, encoder, progress, batch_size, names=names, **kw)
        calls.append(sum(len(v) for v in out.values()))
        return out
    monkeypatch.setattr(features, "compute_image_features", counting)
    return calls


def _images(n: int = 8, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 60, 60, 3), dtype=np.uint8)


# ------------------------------------------------------------------------------ the image operation
@pytest.mark.parametrize("pad", [1, 4, 30])
def test_random_shift_is_a_crop_of_the_replicate_padded_image(pad: int) -> None:
    images = _images()
    shifted = augment.random_shift(images, pad, np.random.default_rng(1))
    assert shifted.shape == images.shape and shifted.dtype == np.uint8
    padded = np.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    windows = range(2 * pad + 1)
    for image, out in zip(padded, shifted):
        crops = [(dy, dx) for dy in windows for dx in windows if np.array_equal(image[dy:dy + 60, dx:dx + 60], out)]
        assert crops, "not a crop of the padded image"


def test_random_shift_is_seeded_and_differs_across_draws() -> None:
    images = _images()
    a = augment.random_shift(images, 4, np.random.default_rng(3))
    np.testing.assert_array_equal(a, augment.random_shift(images, 4, np.random.default_rng(3)))
    rng = np.random.default_rng(4)
    b, c = augment.random_shift(images, 4, rng), augment.random_shift(images, 4, rng)
    assert not np.array_equal(a, b) and not np.array_equal(b, c)
    moved = [not np.array_equal(x, y) for x, y in zip(images, b)]
    assert sum(moved) >= len(images) - 1, "an 81-offset draw leaves about one image in 81 in place"
    np.testing.assert_array_equal(augment.random_shift(images, 0, rng), images)


def test_every_shift_from_minus_pad_to_pad_is_drawn_rows_then_columns() -> None:
    """An image whose pixel holds its own (row, column) shows each crop's shift at its centre:
    row shift = offsets[:, 0] - pad, column shift = offsets[:, 1] - pad (the docstring's formula),
    and over 900 draws every shift in -pad .. pad occurs on both axes, each about equally often
    (catches swapped axes and a range short of 2 * pad + 1 offsets)."""
    pad, n = 4, 900
    grid = np.stack([*np.meshgrid(np.arange(60), np.arange(60), indexing="ij"), np.zeros((60, 60), int)], -1)
    images = np.repeat(grid.astype(np.uint8)[None], n, axis=0)
    shifted = augment.random_shift(images, pad, np.random.default_rng(7))
    offsets = augment.shift_offsets(n, pad, np.random.default_rng(7))
    shift = shifted[:, 30, 30, :2].astype(int) - 30
    np.testing.assert_array_equal(shift, offsets - pad)
    for axis in (0, 1):
        counts = np.bincount(shift[:, axis] + pad, minlength=2 * pad + 1)
        assert len(counts) == 2 * pad + 1 and counts.min() > 0.6 * n / (2 * pad + 1), counts


def test_each_demo_and_copy_has_its_own_stream() -> None:
    fingerprint = "ab" * 32
    draw = lambda copy, demo: augment.shift_offsets(50, 4, augment.copy_rng(fingerprint, copy, 4, demo))  # noqa: E731
    np.testing.assert_array_equal(draw(0, 3), draw(0, 3))
    assert not np.array_equal(draw(0, 3), draw(0, 4)) and not np.array_equal(draw(0, 3), draw(1, 3))


def test_the_torch_path_is_the_same_shift() -> None:
    images = _images()
    generator = torch.Generator().manual_seed(5)
    offsets = torch.randint(0, 9, (len(images), 2), generator=torch.Generator().manual_seed(5)).numpy()
    got = augment.random_shift_torch(torch.from_numpy(images), 4, generator)
    assert got.dtype == torch.uint8 and got.shape == images.shape
    np.testing.assert_array_equal(got.numpy(), augment.shift_images(images, offsets, 4))


# ------------------------------------------------------------------------------ the feature copies
def test_copies_are_the_train_split_shifted_encoded_once_and_reused(real_demos: Path, computed: list[int]) -> None:
    weights = resolve_encoder_weights("random")
    encoder = weights.build()
    fingerprint = features.dataset_fingerprint(real_demos)
    clean = features.image_features(real_demos, weights, encoder, fingerprint, progress=False)
    clean_file = features.feature_cache_path(fingerprint, weights)
    clean_bytes, pad = clean_file.read_bytes(), 5  # pad 5: copies no other test computes
    computed.clear()
    copies = features.augmented_image_features(real_demos, weights, 1, pad, encoder, fingerprint, progress=False)
    with open_demos(real_demos) as f:
        train_demos, first = f.split("train"), f.split("train")[0]
        images = f.array(first, "image")
    assert sorted(copies[0]) == sorted(train_demos) and len(computed) == 1, "one pass, train split only"
    target = features.augmented_feature_cache_path(fingerprint, weights, pad, 0)
    mtime = target.stat().st_mtime_ns
    again = features.augmented_image_features(real_demos, weights, 1, pad, progress=False)
    assert len(computed) == 1 and target.stat().st_mtime_ns == mtime, "second call computes nothing"
    assert all(torch.equal(copies[0][k], again[0][k]) for k in copies[0])
    more = features.augmented_image_features(real_demos, weights, 2, pad, progress=False)
    assert len(computed) == 2 and torch.equal(more[0][first], copies[0][first]), "more copies reuse the fewer"
    with torch.no_grad():
        expected = encoder(torch.from_numpy(augment.random_shift(
            images, pad, augment.copy_rng(content_hash(real_demos), 1, pad, int(first.removeprefix("demo_"))))))
    torch.testing.assert_close(more[1][first], expected, rtol=1e-4, atol=1e-5)
    assert not torch.equal(more[0][first], more[1][first]) and not torch.equal(more[0][first], clean[first])
    assert clean_file.read_bytes() == clean_bytes, "the clean entry is untouched"


def test_copies_depend_on_the_demonstrations_not_on_the_files_provenance(real_demos: Path, tmp_path: Path) -> None:
    """Two files of the same demonstrations (same ``content_hash``) whose bytes differ only in a root
    provenance attribute (here the git commit, as a collection at another commit writes; a LeRobot
    import's folder is another) get the same shifted copies, so ``--augment shift`` trains the same
    network from either."""
    import h5py

    other = tmp_path / "demos.hdf5"
    shutil.copyfile(real_demos, other)
    with h5py.File(other, "r+") as f:
        f.attrs["git_commit"] = "0" * 40
    assert content_hash(other) == content_hash(real_demos)
    assert features.dataset_fingerprint(other) != features.dataset_fingerprint(real_demos)
    weights, pad = resolve_encoder_weights("random"), 2
    encoder = weights.build()
    ours, theirs = (features.augmented_image_features(p, weights, 1, pad, encoder, progress=False)[0]
                    for p in (real_demos, other))
    assert sorted(ours) == sorted(theirs) and all(torch.equal(ours[k], theirs[k]) for k in ours)


def test_training_draws_versions_of_the_train_split_and_evaluates_on_clean_features(real_demos: Path,
                                                                                     tmp_path: Path) -> None:
    spec = get_controller("resnet+ft-feat")
    cfg = TrainConfig(data=real_demos, controller=spec.name, out=tmp_path / "x", augment="shift",
                      augment_copies=2, augment_pad=PAD, **FAST)
    weights = resolve_encoder_weights("random")
    fingerprint = features.dataset_fingerprint(real_demos)
    dataset = features.read_dataset(real_demos, train_mod.array_keys(spec, cfg))
    data = train_mod.load_data(cfg, spec, dataset, weights, None, fingerprint, progress=False)
    plain = train_mod.load_data(dataclasses.replace(cfg, augment="none"), spec, dataset, weights, None,
                                fingerprint, progress=False)
    assert plain.train_versions is None
    for name in ("train", "valid", "test"):
        assert torch.equal(data.splits[name].x, plain.splits[name].x), f"{name} features are the clean ones"
    assert torch.equal(data.stats["image"], plain.stats["image"]), "normalisation from the clean features"
    versions = data.train_versions
    assert versions.shape == (3, *plain.splits["train"].x.shape) and torch.equal(versions[0], plain.splits["train"].x)
    epoch = train_mod.epoch_train_split(data, torch.Generator().manual_seed(0))
    drawn = (epoch.x[None] == versions).all(-1)  # (3, N): which version each row is
    assert drawn.any(0).all() and drawn.any(1).all(), "every row one version, every version used"
    assert torch.equal(epoch.actions, data.splits["train"].actions)


def test_a_cached_feature_run_draws_the_normalised_versions_of_the_raw_draw(real_demos: Path, tmp_path: Path) -> None:
    """The run normalises the versions once; each epoch's drawn rows are, bit for bit, the
    normalised rows the raw draw (same generator) would give, and only the network's inputs are kept."""
    spec = get_controller("resnet+ft-feat")
    cfg = TrainConfig(data=real_demos, controller=spec.name, out=tmp_path / "x", augment="shift",
                      augment_copies=2, augment_pad=PAD, **FAST)
    weights = resolve_encoder_weights("random")
    dataset = features.read_dataset(real_demos, train_mod.array_keys(spec, cfg))
    run = train_mod._make_run(cfg, spec, dataset, weights, None, None, features.dataset_fingerprint(real_demos),
                              False, None)
    raw = dataclasses.replace(run.data, splits=dict(run.data.splits))
    train_mod.normalise_once(run)
    assert run.data.train_versions is None and run.data.net_versions.shape == raw.train_versions.shape
    assert all(s.x is None and s.net_inputs is not None for s in run.data.splits.values())
    drawn = train_mod.epoch_train_split(run.data, torch.Generator().manual_seed(0))
    plain = train_mod.epoch_train_split(raw, torch.Generator().manual_seed(0))
    with torch.no_grad():
        want = run.model.normalize_inputs({"image": plain.x, "ft": plain.ft, "ee": plain.ee})
    assert not torch.equal(plain.x, raw.splits["train"].x), "a draw, not the clean features"
    assert torch.equal(drawn.net_inputs[0], want["image"]) and torch.equal(drawn.net_inputs[1], want["ft"])
    stale = dataclasses.replace(raw, splits=run.data.splits)  # normalised rows beside raw versions
    with pytest.raises(ValueError, match="net_versions"):
        train_mod.epoch_train_split(stale, torch.Generator().manual_seed(0))


# ------------------------------------------------------------------------------ runs
def test_a_run_records_the_augmentation_loads_exports_and_resumes_only_alike(real_demos: Path,
                                                                              tmp_path: Path) -> None:
    from pih.export import OnnxPolicy, check_inputs

    run = tmp_path / "run"
    flags = ["--epochs", "2", "--batch-size", "64", "--encoder-weights", "random", "--quiet"]
    assert main(["train", "--data", str(real_demos), "--controller", "resnet+ft-feat", "--out", str(run),
                 "--augment", "shift", "--augment-copies", "2", "--augment-pad", str(PAD), *flags]) == 0
    config = json.loads((run / "config.json").read_text())
    record = {"name": "shift", "pad": PAD, "padding": "replicate", "splits": ["train"], "applied": "cached_copies",
              "copies": 2}
    assert config["augmentation"] == record
    assert {k: config["train_config"][k] for k in ("augment", "augment_copies", "augment_pad")} == \
        {"augment": "shift", "augment_copies": 2, "augment_pad": PAD}
    summary = json.loads((run / "summary.json").read_text())
    assert summary["augmentation"] == record
    policy = Policy.load(run)
    clean_cfg = TrainConfig(data=real_demos, controller="resnet+ft-feat", out=run, **FAST)
    dataset = features.read_dataset(real_demos, train_mod.array_keys(policy.spec, clean_cfg))
    clean = train_mod.load_data(clean_cfg, policy.spec, dataset, resolve_encoder_weights("random"), None,
                                features.dataset_fingerprint(real_demos), progress=False)
    assert train_mod.evaluate(policy.module.net, clean.splits["test"], 1, None) == \
        pytest.approx(summary["test_loss_1step"], rel=1e-6), "test loss on the clean features"
    onnx = tmp_path / "policy.onnx"
    assert main(["export", "--checkpoint", str(run), "--out", str(onnx)]) == 0
    exported = OnnxPolicy(onnx, threads=1)
    assert exported.metadata["provenance"]["augmentation"] == record
    obs = check_inputs(policy.spec, (60, 60, 3))
    np.testing.assert_allclose(exported.select_actions(obs), policy.select_actions(obs), rtol=1e-4, atol=1e-7)
    with pytest.raises(PihError, match="augment_pad"):
        train(TrainConfig(data=real_demos, controller="resnet+ft-feat", out=run, resume=True, augment="shift",
                          augment_copies=2, augment_pad=PAD + 1, **FAST), progress=False)


def test_finetuning_shifts_every_training_batch_not_evaluation_and_caches_no_copies(
        real_demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    batches: list[tuple[int, ...]] = []
    shift = train_mod.random_shift_torch

    def counting(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
        batches.append(tuple(images.shape))
        return shift(images, pad, generator)
    monkeypatch.setattr(train_mod, "random_shift_torch", counting)
    monkeypatch.setattr(features, "augmented_image_features", None)  # calling it would fail
    spec = get_controller("resnet")
    cfg = TrainConfig(data=real_demos, controller=spec.name, out=tmp_path / "ft", finetune=True, augment="shift",
                      augment_pad=PAD, **{**FAST, "batch_size": 8})
    weights = resolve_encoder_weights("random")
    dataset = features.read_dataset(real_demos, train_mod.array_keys(spec, cfg))
    run = train_mod._make_run(cfg, spec, dataset, weights, weights.build(), None, "0" * 64, False, None)
    assert run.data.train_versions is None and run.augment is not None
    rows = slice(0, 16)  # K = 1: a prefix of the split is a split
    train_split = run.data.splits["train"]
    small = train_mod.SplitTensors(*(None if (t := getattr(train_split, f.name)) is None else t[rows]
                                     for f in dataclasses.fields(train_mod.SplitTensors)))
    train_mod.train_epoch(run.model, run.optimizer, small, cfg, None, run.generator, run.augment)
    assert batches == [(8, 60, 60, 3)] * 2, "every training batch, shifted"
    train_mod.evaluate(run.model, small, 1, None)
    assert len(batches) == 2, "evaluation sees clean images"
    header = train_mod._run_header(cfg, spec, "0" * 64, weights, None, {})
    assert header["augmentation"] == {"name": "shift", "pad": PAD, "padding": "replicate", "splits": ["train"],
                                      "applied": "per_batch"}
    assert header["train_config"]["augment_pad"] == PAD and "augment_copies" not in header["train_config"]


def test_the_default_leaves_runs_as_they_were(real_demos: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(features, "augmented_image_features", None)  # calling it would fail
    default = train(TrainConfig(data=real_demos, controller="resnet+ft-feat", out=tmp_path / "a", **FAST),
                    progress=False)
    inert = train(TrainConfig(data=real_demos, controller="resnet+ft-feat", out=tmp_path / "b", augment_copies=3,
                              augment_pad=9, **FAST), progress=False)
    a, b = (Policy.load(run).module.state_dict() for run in (default, inert))
    assert all(torch.equal(a[k], b[k]) for k in a), "copies and pad do nothing without --augment"
    config = json.loads((default / "config.json").read_text())
    assert list(config["train_config"]) == TRAIN_CONFIG_KEYS and "augmentation" not in config
    assert "augmentation" not in json.loads((default / "summary.json").read_text())
    with pytest.raises(PihError, match="augment shift acts on the image, and eef reads none"):
        train(TrainConfig(data=real_demos, controller="eef", out=tmp_path / "c", augment="shift", **FAST),
              progress=False)
    assert not (tmp_path / "c").exists(), "the refused image-less run writes nothing"


@pytest.mark.parametrize("setting, message", [
    ({"augment": "crop"}, "augment must be one of none, shift, not 'crop'"),
    ({"augment_copies": 0}, "augment copies must be >= 1"),
    ({"augment_pad": -1}, "augment pad must be 1 to 30 pixels"),
    ({"augment_pad": 31}, "augment pad must be 1 to 30 pixels"),
    ({"augment_pad": 0}, "augment pad 0 shifts nothing"),  # every copy the clean image: a remedy doing nothing
])
def test_bad_settings_are_refused(real_demos: Path, tmp_path: Path, setting: dict, message: str) -> None:
    with pytest.raises(PihError, match=message):
        TrainConfig(data=real_demos, controller="resnet+ft-feat", out=tmp_path / "x",
                    **{**FAST, "augment": "shift", **setting})
