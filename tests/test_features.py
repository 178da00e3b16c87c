"""The image-feature cache: one pass per (file, weights), hits never recompute, keys change with content."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from pih.data import features
from pih.data.demos import load_split, open_demos
from pih.errors import PihError
from pih.policies.encoders import resolve_encoder_weights


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demos(real_demos: Path) -> Path:
    """The session's real expert demonstrations (tests/conftest.py)."""
    return real_demos


def test_features_are_the_encoders_output_per_demo(demos: Path) -> None:
    weights = resolve_encoder_weights("random")
    encoder = weights.build()
    got = features.image_features(demos, weights, encoder, progress=False, batch_size=7)
    with open_demos(demos) as f, torch.no_grad():
        assert sorted(got) == sorted(f.demos)
        for name in f.demos:
            expected = encoder(torch.from_numpy(f.array(name, "image")))
            assert got[name].shape == (f.num_samples(name), 512) and got[name].dtype == torch.float32
            torch.testing.assert_close(got[name], expected, rtol=1e-4, atol=1e-5)


def test_second_call_reads_the_cache(demos: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    weights = resolve_encoder_weights("random")
    calls = []
    compute = features.compute_image_features
    monkeypatch.setattr(features, "compute_image_features", lambda *a, **k: calls.append(1) or compute(*a, **k))
    target = features.feature_cache_path(features.dataset_fingerprint(demos), weights)
    target.unlink(missing_ok=True)
    first = features.image_features(demos, weights, progress=False)
    mtime = target.stat().st_mtime_ns
    second = features.image_features(demos, weights, progress=False)
    assert len(calls) == 1 and target.stat().st_mtime_ns == mtime
    assert all(torch.equal(first[k], second[k]) for k in first)


def test_cache_key_follows_the_file_content_and_the_weights(demos: Path, tmp_path: Path) -> None:
    random = resolve_encoder_weights("random")
    other_weights = tmp_path / "w.safetensors"
    from safetensors.torch import save_file

    save_file({k: v.clone() for k, v in random.build().trunk.state_dict().items()}, str(other_weights))
    from_file = resolve_encoder_weights(str(other_weights))
    fp = features.dataset_fingerprint(demos)
    assert features.feature_cache_path(fp, random) != features.feature_cache_path(fp, from_file)
    other = tmp_path / "other.hdf5"  # the same file with one action changed by 1 um
    shutil.copyfile(demos, other)
    with h5py.File(other, "r+") as f:
        f["data/demo_0/actions"][0, 0] += 1e-6
    assert features.dataset_fingerprint(other) != fp
    assert features.feature_cache_path(features.dataset_fingerprint(other), random) != features.feature_cache_path(fp, random)
    again = tmp_path / "again.safetensors"  # another weights file: other contents, another key
    trunk = random.build().trunk.state_dict()
    save_file({k: (v + 1 if v.is_floating_point() else v).clone() for k, v in trunk.items()}, str(again))
    keys = {features.feature_cache_path(fp, w) for w in (random, from_file, resolve_encoder_weights(str(again)))}
    assert len(keys) == 3
    moved = tmp_path / "elsewhere" / "renamed.safetensors"  # the same bytes under another name: the same key
    moved.parent.mkdir()
    shutil.copyfile(again, moved)
    assert features.feature_cache_path(fp, resolve_encoder_weights(str(moved))) == \
        features.feature_cache_path(fp, resolve_encoder_weights(str(again)))


def test_read_dataset_matches_load_split(demos: Path) -> None:
    dataset = features.read_dataset(demos, ["ee", "actions"])
    assert dataset.env_config["max_step"] == 0.002
    for name, split in dataset.splits.items():
        reference = load_split(demos, name, ["ee", "actions"])
        assert split.demos == reference.demos
        for attr in ("starts", "episode", "step"):
            np.testing.assert_array_equal(getattr(split, attr), getattr(reference, attr))
        for key in ("ee", "actions"):
            np.testing.assert_array_equal(split[key], reference[key])


def test_read_dataset_is_remembered_for_the_file_as_it_is_on_disk(demos: Path, tmp_path: Path) -> None:
    """A second read of an unchanged file gives equal arrays, each call its own copies; a file
    rewritten in place (new content, new modification time) is read again."""
    import os

    path = tmp_path / "demos.hdf5"
    shutil.copyfile(demos, path)
    first = features.read_dataset(path, ["actions"])
    first.splits["train"]["actions"][:] = 7.0  # a caller scribbling on its copy
    second = features.read_dataset(path, ["actions"])
    reference = load_split(path, "train", ["actions"])
    np.testing.assert_array_equal(second.splits["train"]["actions"], reference["actions"])
    with h5py.File(path, "r+") as f:
        f[f"data/{reference.demos[0]}/actions"][0, 0] += 1.0
    os.utime(path, ns=(os.stat(path).st_atime_ns, os.stat(path).st_mtime_ns + 10**9))
    third = features.read_dataset(path, ["actions"])
    assert third.splits["train"].demos == reference.demos
    changed = load_split(path, "train", ["actions"])["actions"]
    np.testing.assert_array_equal(third.splits["train"]["actions"], changed)
    assert changed[0, 0] == reference["actions"][0, 0] + np.float32(1.0)


def test_read_dataset_opens_the_file_again_only_for_keys_not_read_yet(demos: Path, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Controllers ask for different keys of one file: each key is read (and the file validated)
    once per process, and every answer equals a fresh read of exactly the keys asked for."""
    path = tmp_path / "demos.hdf5"
    shutil.copyfile(demos, path)
    opened: list[int] = []
    real_open = features.open_demos
    monkeypatch.setattr(features, "open_demos", lambda p: opened.append(1) or real_open(p))
    asks = (["ee", "actions"], ["ft", "actions"], ["actions", "ee"], ["ft", "ee", "actions"])
    for keys in asks:
        dataset = features.read_dataset(path, keys)
        for name, split in dataset.splits.items():
            reference = load_split(path, name, keys)
            assert list(split.arrays) == list(keys) and split.demos == reference.demos
            for key in keys:
                np.testing.assert_array_equal(split[key], reference[key])
    assert len(opened) == 2, "ee and actions once, then ft once"
    with pytest.raises(PihError):
        features.read_dataset(path, ["no_such_key"])
    np.testing.assert_array_equal(features.read_dataset(path, ["ft"]).splits["test"]["ft"],
                                  load_split(path, "test", ["ft"])["ft"])


def test_checkpoints_with_one_encoder_share_its_frozen_function() -> None:
    """The frozen oneDNN encoder is built once per process for the same weights (an evaluation
    worker loads one checkpoint after another) and gives the features a fresh one gives."""
    from pih.policies.encoders import inference_encoder, random_encoder, shared_inference_encoder

    encoder, twin = _encoder_with_trained_statistics(), _encoder_with_trained_statistics()
    fast, name = shared_inference_encoder(encoder)
    assert name == "onednn-frozen" and shared_inference_encoder(twin)[0] is fast, "equal weights share it"
    other = shared_inference_encoder(random_encoder(0))[0]
    assert other is not fast, "other weights get their own"
    statistics = _encoder_with_trained_statistics()  # the same parameters, one batch-norm buffer apart
    statistics.trunk.layer3[1].bn2.running_mean[7] += 0.25
    assert shared_inference_encoder(statistics)[0] is not fast, "running statistics are weights too"
    images = torch.randint(0, 256, (5, 60, 60, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        torch.testing.assert_close(fast(images), inference_encoder(twin)[0](images), rtol=0, atol=0)


def test_split_features_concatenate_in_mask_order(demos: Path) -> None:
    cached = features.image_features(demos, resolve_encoder_weights("random"), progress=False)
    split = features.read_dataset(demos, ["actions"]).splits["train"]
    stacked = features.split_features(cached, split.demos)
    assert stacked.shape == (len(split), 512)
    torch.testing.assert_close(stacked[: split.starts[1]], cached[split.demos[0]])
    with pytest.raises(PihError, match="feature cache has no demo_99"):
        features.split_features(cached, ["demo_99"])


def _encoder_with_trained_statistics() -> torch.nn.Module:
    """A random encoder whose batch norms hold non-trivial statistics, as trained weights do
    (the fresh init's mean 0 / var 1 would hide a wrong batch-norm folding)."""
    from pih.policies.encoders import random_encoder

    encoder = random_encoder(0)
    g = torch.Generator().manual_seed(1)
    for m in encoder.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.3)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)
    return encoder.eval()


@pytest.mark.parametrize("batch", [1, 5, 64])
def test_optimised_inference_path_equals_eager(batch: int) -> None:
    from pih.policies.encoders import inference_encoder

    encoder = _encoder_with_trained_statistics()
    fast, name = inference_encoder(encoder)
    images = torch.randint(0, 256, (batch, 60, 60, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        want, got = encoder(images), fast(images)
    assert name == "onednn-frozen"
    assert got.shape == (batch, 512) and got.dtype == torch.float32
    # fp32 reassociation (frozen batch norm, oneDNN's blocking): measured against the features'
    # scale, as the path's own start-up check does; 1e-6 to 2e-6 on both the AVX-512 and the AVX2
    # machine, while an element near zero can differ by 1e-3 of itself
    scale = float(want.abs().max())
    assert scale > 1.0
    assert float((got - want).abs().max()) <= 1e-5 * scale


def _broken_trace(module, example, **kwargs):
    """``torch.jit.trace`` of a torch without a working ``torch.jit``."""
    raise RuntimeError("tracing is gone")


def test_optimised_inference_path_falls_back_to_eager(monkeypatch: pytest.MonkeyPatch) -> None:
    from pih.policies.encoders import inference_encoder

    encoder = _encoder_with_trained_statistics()
    monkeypatch.setattr(torch.jit, "trace", _broken_trace)
    with pytest.warns(RuntimeWarning, match="tracing is gone"):
        fast, name = inference_encoder(encoder)
    assert name == "eager" and fast is encoder


@pytest.mark.parametrize("error, used", [(2e-4, False), (float("nan"), False), (1e-6, True)])
def test_optimised_inference_path_that_disagrees_is_not_used(monkeypatch: pytest.MonkeyPatch, error: float,
                                                             used: bool) -> None:
    """The start-up check keeps the fast path only within ``INFERENCE_TOLERANCE`` (1e-4 of the
    features' scale): an error of twice that, or a NaN, gives eager with a warning; 1e-6 keeps it."""
    import warnings

    from pih.policies.encoders import INFERENCE_TOLERANCE, inference_encoder

    assert INFERENCE_TOLERANCE == 1e-4
    encoder = _encoder_with_trained_statistics()

    def off_by(m):
        def run(x: torch.Tensor) -> torch.Tensor:
            y = m(x).clone()
            y[0, 3] = float("nan") if math.isnan(error) else y[0, 3] + error * float(y.abs().max())
            return y
        return run

    monkeypatch.setattr(torch.jit, "optimize_for_inference", off_by)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fast, name = inference_encoder(encoder)
    refused = [w for w in caught if "differs from eager" in str(w.message)]
    assert (name, fast is encoder, len(refused)) == (("onednn-frozen", False, 0) if used else ("eager", True, 1))


def test_the_shared_frozen_encoders_keep_the_last_two_and_never_an_eager_fallback(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import pih.policies.encoders as encoders

    monkeypatch.setattr(encoders, "_FROZEN", {})
    assert encoders._FROZEN_KEEP == 2
    a, b, c = (encoders.random_encoder(seed) for seed in (10, 11, 12))
    fa, fb, fc = (encoders.shared_inference_encoder(e)[0] for e in (a, b, c))
    assert len(encoders._FROZEN) == 2
    assert encoders.shared_inference_encoder(c)[0] is fc and encoders.shared_inference_encoder(b)[0] is fb
    assert encoders.shared_inference_encoder(a)[0] is not fa, "the oldest was dropped and is built again"

    monkeypatch.setattr(encoders, "_FROZEN", {})
    monkeypatch.setattr(torch.jit, "trace", _broken_trace)
    with pytest.warns(RuntimeWarning, match="tracing is gone"):
        fast, name = encoders.shared_inference_encoder(a)
    assert name == "eager" and fast is a and encoders._FROZEN == {}


def test_two_processes_needing_the_same_features_compute_them_once(demos: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The cache entry's lock (an flock, per open file: threads stand in for processes here)."""
    import threading
    import time

    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path / "cache"))
    weights = resolve_encoder_weights("random")
    calls = []
    compute = features.compute_image_features

    def slow(*args, **kwargs):
        calls.append(1)
        time.sleep(0.3)  # the other caller arrives while this one computes
        return compute(*args, **kwargs)

    monkeypatch.setattr(features, "compute_image_features", slow)
    results: list[dict] = []
    threads = [threading.Thread(target=lambda: results.append(features.image_features(demos, weights, progress=False)))
               for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len(results) == 2
    assert all(torch.equal(results[0][k], results[1][k]) for k in results[0])


def _with_masks(source: Path, target: Path, drop: list[str]) -> Path:
    """A copy of ``source`` whose masks no longer name ``drop`` (the demos stay in the file)."""
    shutil.copyfile(source, target)
    with h5py.File(target, "r+") as f:
        for split in ("train", "valid", "test"):
            names = [n for n in f[f"mask/{split}"][()] if n.decode() not in drop]
            del f[f"mask/{split}"]
            f.create_dataset(f"mask/{split}", data=np.array(names, dtype="S16"), shape=(len(names),))
    return target


def test_the_feature_pass_encodes_the_masked_demos_only(demos: Path, tmp_path: Path) -> None:
    """A demo in the file but in no mask (a failed episode) is not encoded: the pass covers the demos that can be
    trained on, each the encoder's output. Catches ``_masked_demos`` returning every demo of the file."""
    with open_demos(demos) as f:
        dropped = [f.split("test")[-1]]
    path = _with_masks(demos, tmp_path / "masked.hdf5", dropped)
    encoder = resolve_encoder_weights("random").build()
    with open_demos(path) as f:
        masked = sorted(n for s in ("train", "valid", "test") for n in f.split(s))
        assert dropped[0] in f.demos and dropped[0] not in masked
        names = [n for n in f.demos if n != dropped[0]][:1]
        images = f.array(names[0], "image")
    # every masked demo but one through as no images (the names are the point; encoding them all costs seconds)
    got = features.compute_image_features(path, encoder, progress=False, names=None, batch_size=64,
                                          transform=lambda name, x: x[:0] if name not in names else x)
    assert sorted(got) == masked
    with torch.no_grad():
        torch.testing.assert_close(got[names[0]], encoder(torch.from_numpy(images)), rtol=1e-4, atol=1e-5)


def test_each_demo_gets_its_own_rows_features_at_any_batch_size(demos: Path) -> None:
    """A demo's features are its own images' in order whatever the batching: batch 5 with demo k cut to 6 - k
    rows (no two lengths match) yields whole demos alone, then several demos mid-pass (4 + 3) and a last partial
    batch of several (2 + 1); batch 1000 is one batch larger than all the data. Catches a batch's rows handed
    to the wrong demos (owners out of order, the offset not advanced), a row dropped or repeated at a boundary,
    and the last partial batch lost; at batch 7 every demo of the file fills a batch alone, so none showed."""
    from pih.policies.encoders import inference_encoder

    encoder = resolve_encoder_weights("random").build()
    with open_demos(demos) as f:
        names = f.demos[:6]
        cut = {name: 6 - k for k, name in enumerate(names)}
        images = {name: f.array(name, "image")[:cut[name]] for name in names}
    assert len(set(cut.values())) == len(names) == 6 and all(len(images[n]) == cut[n] for n in names)
    fn = inference_encoder(encoder, images[names[0]].shape[1:])[0]  # traced once for both passes
    with torch.no_grad():
        expected = {name: encoder(torch.from_numpy(images[name])) for name in names}
    for batch_size in (5, 1000):
        got = features.compute_image_features(demos, encoder, progress=False, batch_size=batch_size, names=names,
                                              transform=lambda name, x: x[:cut[name]], inference=fn)
        assert sorted(got) == sorted(names), batch_size
        for name in names:
            torch.testing.assert_close(got[name], expected[name], rtol=1e-4, atol=1e-5,
                                       msg=lambda m, b=batch_size, n=name: f"batch {b}, {n}: {m}")


def test_an_aggregate_reuses_its_base_features_and_encodes_only_its_new_demos(demos: Path, tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """``extended_image_features(base, path)``: the base's cached features for its demos, only the demos new in
    ``path`` encoded, the union cached under ``path``'s own key with metadata ``extends`` = the base's
    fingerprint, and a later ``image_features(path)`` reads that entry. Catches recomputing the whole aggregate,
    the new demos taken from the base's entry or ignored, and a cache entry under the base's key."""
    import json

    from safetensors import safe_open

    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path / "cache"))
    weights = resolve_encoder_weights("random")
    encoder = weights.build()
    with open_demos(demos) as f:
        new = [f.split("train")[-1], f.split("valid")[-1]]
        masked = sorted(n for s in ("train", "valid", "test") for n in f.split(s))
        new_images = {n: f.array(n, "image") for n in new}
    base = _with_masks(demos, tmp_path / "base.hdf5", new)
    aggregate = tmp_path / "aggregate.hdf5"
    shutil.copyfile(demos, aggregate)
    known = features.image_features(base, weights, encoder, progress=False)
    assert sorted(known) == sorted(set(masked) - set(new))
    asked: list[list[str] | None] = []
    compute = features.compute_image_features
    monkeypatch.setattr(features, "compute_image_features",
                        lambda *a, **k: asked.append(k.get("names")) or compute(*a, **k))
    got = features.extended_image_features(base, aggregate, weights, encoder, progress=False)
    assert [sorted(n) for n in asked] == [sorted(new)], "only the new demos are encoded"
    assert sorted(got) == masked
    assert all(torch.equal(got[n], known[n]) for n in known), "the base's features as cached"
    with torch.no_grad():
        for n in new:
            torch.testing.assert_close(got[n], encoder(torch.from_numpy(new_images[n])), rtol=1e-4, atol=1e-5)
    fingerprint = features.dataset_fingerprint(aggregate)
    target = features.feature_cache_path(fingerprint, weights)
    with safe_open(str(target), "pt") as f:
        info = json.loads(f.metadata()["pih"])
    assert info["dataset_fingerprint"] == fingerprint and info["extends"] == features.dataset_fingerprint(base)
    again = features.image_features(aggregate, weights, progress=False)
    assert len(asked) == 1 and sorted(again) == masked and all(torch.equal(again[n], got[n]) for n in got)
