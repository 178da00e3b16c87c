"""The ``ssl`` encoder weights: label-free objective, determinism, cache and lock, probe, resolution and CLI."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from safetensors.torch import load_file
from torchvision.models import resnet18

from pih.cli import main
from pih.envs.peg_in_hole import EnvConfig
from pih.errors import PihError
from pih.policies import encoders
from pih.policies import pretrain as pt
from pih.policies import pretrain_ssl as ps

from pih.threads import torch_threads

TINY = ps.SslConfig(images=32, heldout_images=16, epochs=1, batch_size=16, probe_images=32)
"""Two steps of 32 views: a few seconds. Tests train on one torch thread (on 2 shared cores, two
threads made the steps about 3x slower); bit-for-bit equality holds per thread count."""


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    with torch_threads(1):
        yield


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def tiny_weights(one_thread, tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("PIH_CACHE_DIR", str(tmp_path_factory.mktemp("encoders")))
    try:
        yield ps.ensure_ssl_encoder(seed=0, progress=False, config=TINY)
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def tiny_data():
    """TINY's rendered images and targets, as ``render_datasets`` returns them."""
    return pt.render_datasets(0, TINY, EnvConfig(), progress=False)


def test_file_is_resnet18_without_fc_and_loads_strictly(tiny_weights):
    state = load_file(tiny_weights)
    reference = resnet18(weights=None).state_dict()
    assert set(state) == {k for k in reference if not k.startswith("fc.")}
    assert all(state[k].shape == reference[k].shape and state[k].dtype == reference[k].dtype for k in state)
    assert state["bn1.running_var"].ne(1).any(), "batch-norm statistics were not trained"
    assert not torch.equal(state["conv1.weight"], encoders.random_encoder(0).trunk.conv1.weight)


def test_same_seed_same_bytes_in_another_process(tiny_weights, tmp_path):
    code = ("import torch; torch.set_num_threads(1); from pih.policies import pretrain_ssl as ps; "
            f"print(ps.ensure_ssl_encoder(seed=0, progress=False, config=ps.SslConfig(**{TINY.to_dict()!r})))")
    env = {**os.environ, "PIH_CACHE_DIR": str(tmp_path), "PYTHONHASHSEED": "12345"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    again = pt.Path(out.stdout.strip().splitlines()[-1])
    assert again.parent == tmp_path / "encoders" and again.name == tiny_weights.name
    assert again.read_bytes() == tiny_weights.read_bytes()


def test_second_call_is_a_cache_hit(tiny_weights, monkeypatch):
    before = tiny_weights.stat()
    monkeypatch.setenv("PIH_CACHE_DIR", str(tiny_weights.parents[1]))
    monkeypatch.setattr(ps, "pretrain", lambda *a, **k: pytest.fail("retrained on a cache hit"))
    assert ps.ensure_ssl_encoder(seed=0, progress=False, config=TINY) == tiny_weights
    after = tiny_weights.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)


def test_a_caller_that_waited_on_the_lock_finds_the_cache(tiny_weights, fresh_cache, monkeypatch):
    monkeypatch.setattr(ps, "pretrain", lambda *a, **k: pytest.fail("trained although the lock holder had built it"))
    target = ps.encoder_path(0, TINY)
    result = []
    with _hold(target):
        waiter = threading.Thread(target=lambda: result.append(ps.ensure_ssl_encoder(0, progress=False, config=TINY)))
        waiter.start()
        time.sleep(0.5)
        assert waiter.is_alive() and not result, "did not wait for the lock"
        target.with_suffix(".json").write_bytes(tiny_weights.with_suffix(".json").read_bytes())
        target.write_bytes(tiny_weights.read_bytes())
    waiter.join(timeout=30)
    assert result == [target]


def _hold(target):
    from pih.io import locked

    return locked(target.with_name(target.name + ".lock"))


def test_other_seed_differs_and_caller_rng_is_untouched(tiny_weights, fresh_cache):
    torch.manual_seed(123)
    rng_before = torch.get_rng_state()
    other = ps.ensure_ssl_encoder(seed=1, progress=False, config=TINY)
    assert torch.equal(torch.get_rng_state(), rng_before)
    assert not torch.are_deterministic_algorithms_enabled()
    assert "seed1" in other.name and other.name != tiny_weights.name
    assert not torch.equal(load_file(other)["conv1.weight"], load_file(tiny_weights)["conv1.weight"])


def test_training_takes_images_only():
    assert list(inspect.signature(ps.fit).parameters) == ["seed", "config", "images", "progress"]
    assert list(inspect.signature(ps.train_step).parameters) == ["model", "optimizer", "scheduler", "batch",
                                                                 "config", "generator"]


def test_shuffled_labels_change_the_probe_but_not_the_weights(tiny_weights, tiny_data, monkeypatch):
    (images, targets), held = tiny_data["train"], tiny_data["held-out"]
    shuffled = {"train": (images, targets[np.random.default_rng(0).permutation(len(targets))]), "held-out": held}
    monkeypatch.setattr(ps, "render_datasets", lambda *a, **k: shuffled)
    record, state = ps.pretrain(0, TINY, progress=False)
    original, original_record = load_file(tiny_weights), ps.read_sidecar(tiny_weights)
    assert state.keys() == original.keys() and all(torch.equal(state[k], original[k]) for k in state)
    assert record["history"] == original_record["history"]
    assert record["probe"]["ssl"]["loss"] != original_record["probe"]["ssl"]["loss"]  # the probe does read them


def test_loss_decreases_on_a_tiny_batch(tiny_data):
    images = tiny_data["train"][0][:16]
    config = ps.SslConfig(images=16, batch_size=16, epochs=8, heldout_images=1, probe_images=1, lr=1e-3)
    _, history = ps.fit(0, config, images, progress=False)
    first, last = history[0]["first_step_loss"], history[-1]["train_loss"]
    assert first > 0.5 * np.log(31)  # 32 views: chance is picking 1 partner out of 31 rows
    assert last < 0.6 * first, (first,  # measured 0.35-0.38; with lr 1e-12, 0.92-1.01
                                 [h["train_loss"] for h in history])


def test_nt_xent_prefers_matching_views():
    z = torch.randn(8, 16, generator=torch.Generator().manual_seed(0))
    matched = ps.nt_xent(torch.cat([z, z]), temperature=0.2)
    mismatched = ps.nt_xent(torch.cat([z, z.roll(1, dims=0)]), temperature=0.2)
    assert matched < 0.5 * mismatched
    assert torch.isclose(ps.nt_xent(torch.ones(8, 4), 1.0), torch.log(torch.tensor(7.0)))  # all alike: chance


def test_augmentations_are_small_seeded_and_keep_the_layout(tiny_data):
    batch = torch.from_numpy(tiny_data["train"][0][:8])
    plain = pt.normalise_images(batch)
    a = ps.augment(batch, TINY, torch.Generator().manual_seed(1))
    b = ps.augment(batch, TINY, torch.Generator().manual_seed(1))
    c = ps.augment(batch, TINY, torch.Generator().manual_seed(2))
    assert a.shape == plain.shape and a.dtype == torch.float32
    assert torch.equal(a, b) and not torch.equal(a, c)
    off = ps.SslConfig(max_shift_pixels=0, min_zoom=1, brightness=0, contrast=0, saturation=0, noise_std=0)
    assert torch.allclose(ps.augment(batch, off, torch.Generator().manual_seed(1)), plain, atol=1e-5)
    geometry_only = ps.SslConfig(brightness=0, contrast=0, saturation=0, noise_std=0)
    moved = ps.augment(batch, geometry_only, torch.Generator().manual_seed(1))
    other_images = plain.roll(1, dims=0)
    assert 0 < (moved - plain).abs().mean() < 0.5 * (other_images - plain).abs().mean()


def test_sidecar_has_objective_probe_and_provenance(tiny_weights):
    record = ps.read_sidecar(tiny_weights)
    assert record["kind"] == "pih-ssl-encoder" and record["config"] == TINY.to_dict() and record["seed"] == 0
    assert record["weights_file"] == tiny_weights.name and record["key"] == ps.cache_key(TINY, 0)
    assert record["objective"]["name"] == "SimCLR NT-Xent" and "none" in record["objective"]["labels"]
    assert {"pih_version", "torch_version", "git_commit"} <= set(record["provenance"])
    probe = record["probe"]
    assert probe["fit_images"] == 32 and probe["heldout_images"] == 16
    for name in ("ssl", "random"):
        assert np.isfinite(probe[name]["loss"]) and probe[name]["baseline_mean_error_mm"] > 1.0
    assert probe["ssl"]["baseline_loss"] == probe["random"]["baseline_loss"]
    assert probe["ssl"]["loss"] != probe["random"]["loss"]
    assert [h["epoch"] for h in record["history"]] == [1] and np.isfinite(record["history"][0]["first_step_loss"])


def test_linear_probe_recovers_a_linear_target_and_not_noise():
    rng = np.random.default_rng(0)
    feats, mix = rng.normal(size=(600, 20)), rng.normal(size=(20, 3))
    target = feats @ mix * 1e-3
    good = ps.linear_probe(feats[:400], target[:400], feats[400:], target[400:], ridge=1e-4)
    noise = ps.linear_probe(rng.normal(size=(400, 20)), target[:400], rng.normal(size=(200, 20)), target[400:], 1e-4)
    assert good["loss"] < 0.01 * good["baseline_loss"]
    assert noise["loss"] > 0.9 * noise["baseline_loss"]


def test_cache_key_depends_on_objective_config_and_seed():
    keys = {ps.cache_key(TINY, 0), ps.cache_key(TINY, 1), ps.cache_key(ps.SslConfig(**{**TINY.to_dict(), "temperature": 0.5}), 0),
            pt.cache_key(TINY, 0)}
    assert len(keys) == 4 and ps.cache_key(TINY, 0) == ps.cache_key(ps.SslConfig(**TINY.to_dict()), 0)


def test_config_rejects_impossible_settings():
    for bad in ({"temperature": 0}, {"min_zoom": 0.2}, {"max_shift_pixels": -1}, {"brightness": 1.5}, {"images": 0}):
        with pytest.raises(PihError, match="invalid pretrain setting"):
            ps.SslConfig(**bad)
    with pytest.raises(PihError, match="SslConfig"):
        ps.ensure_ssl_encoder(0, progress=False, config=pt.PretrainConfig())


def test_resolve_encoder_weights_ssl_builds_seed_0(tmp_path, monkeypatch):
    from safetensors.torch import save_file

    path = tmp_path / "ssl.safetensors"
    save_file({k: v.clone() for k, v in encoders.random_encoder(9).trunk.state_dict().items()}, str(path))
    calls = []
    monkeypatch.setattr(ps, "ensure_ssl_encoder", lambda seed=0, progress=True: calls.append(seed) or path)
    weights = encoders.resolve_encoder_weights("ssl", progress=False)
    assert calls == [0] and weights.path == path and weights.weights_id.startswith("ssl-")
    assert torch.equal(weights.build().trunk.conv1.weight, encoders.random_encoder(9).trunk.conv1.weight)
    assert "ssl" in encoders.WEIGHT_CHOICES
    with pytest.raises(PihError, match="sim, ssl, imagenet, random"):
        encoders.resolve_encoder_weights(str(tmp_path / "missing.pth"))


def test_cli_objective_ssl_prints_the_weights_path_then_reports_the_cache_hit(fresh_cache, capsys):
    argv = ["pretrain", "--objective", "ssl", "--images", "64", "--epochs", "1", "--seed", "3"]
    assert main(argv) == 0
    first = capsys.readouterr()
    path = pt.Path(first.out.strip())
    assert path.is_file() and path.parent == fresh_cache / "encoders" and path.name.startswith("resnet18-ssl-seed3-")
    assert "ssl encoder: 64 images x 1 epochs" in first.err and "linear probe" in first.err
    assert ps.read_sidecar(path)["config"]["temperature"] == ps.SslConfig().temperature
    assert main(argv) == 0
    second = capsys.readouterr()
    assert second.out.strip() == str(path) and second.err.startswith("cached ssl encoder:")


@pytest.mark.parametrize("argv", [["--objective", "byol"], ["--objective", "SSL"], ["--objective", "ssl", "--images", "0"]])
def test_bad_objective_or_setting_is_one_line_and_exit_2(argv, capsys, fresh_cache):
    assert main(["pretrain", *argv]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("pih pretrain: error: ") and "\n" not in err and captured.out == ""
    assert ("use one of sim, ssl" in err) if "ssl" not in argv else ("invalid pretrain setting" in err)


def test_probe_is_fit_on_training_images_and_scored_on_held_out_ones(tiny_weights, tiny_data):
    """The sidecar's probe fits on the first ``probe_images`` training images and scores on the
    held-out ones; its ``random`` row is the ``--encoder-weights random`` encoder (catches scoring
    on the training images, fitting on the held-out ones, or another random seed)."""
    (images, targets), (held_images, held_targets) = tiny_data["train"], tiny_data["held-out"]
    probe = ps.read_sidecar(tiny_weights)["probe"]
    fit = targets[:TINY.probe_images].astype(np.float64)
    mean, std = fit.mean(axis=0), fit.std(axis=0) + 1e-6
    assert probe["ssl"]["baseline_loss"] == pytest.approx(np.mean(((held_targets - mean) / std) ** 2), rel=1e-9)
    random = encoders.resolve_encoder_weights("random").build()
    expected = ps.linear_probe(ps.features(random, images[:TINY.probe_images]), fit, ps.features(random, held_images),
                               held_targets, TINY.probe_ridge)
    assert probe["random"]["loss"] == pytest.approx(expected["loss"], rel=1e-6)


def _ramps(n: int, size: int = 60) -> torch.Tensor:
    """``n`` uint8 images: red rises 4 per pixel to the right, green 4 per pixel downwards, blue 128."""
    x = torch.arange(size, dtype=torch.uint8) * 4
    image = torch.stack([x.view(1, size).expand(size, size), x.view(size, 1).expand(size, size),
                         torch.full((size, size), 128, dtype=torch.uint8)], dim=-1)
    return image.expand(n, size, size, 3).contiguous()


def _unit(views: torch.Tensor) -> torch.Tensor:
    """ImageNet-normalised views back on the [0, 1] scale."""
    return views * torch.tensor(pt.IMAGENET_STD).view(1, 3, 1, 1) + torch.tensor(pt.IMAGENET_MEAN).view(1, 3, 1, 1)


def test_geometry_is_a_centred_zoom_in_of_its_range_and_a_shift_of_up_to_max_pixels():
    """On ramp images a view's interior is again a ramp: its slope is the zoom (the crop's side, one factor for
    both axes, in [min_zoom, 1], so content grows) and its value at the centre the shift, in pixels, per axis
    within +-max_shift_pixels and reaching near it. Catches a shift in half or twice the pixels (the [-1, 1]
    scaling), a zoom out instead of in (1 / zoom) and zoom or shift on one axis only."""
    n, size, a = 256, 60, 4 / 255
    config = ps.SslConfig(max_shift_pixels=2.0, min_zoom=0.9, brightness=0, contrast=0, saturation=0, noise_std=0)
    views = _unit(ps.augment(_ramps(n, size), config, torch.Generator().manual_seed(0)))
    inner = torch.arange(6, size - 6, dtype=torch.float64)
    centre = (size - 1) / 2
    fits = []
    for channel, axis in ((0, 1), (1, 2)):  # red along the width (mean over rows), green along the height
        profile = views[:, channel].double().mean(dim=axis)[:, 6:size - 6] / a  # (n, inner), in pixels
        design = torch.stack([inner - centre, torch.ones_like(inner)], dim=1)
        coef = torch.linalg.lstsq(design, profile.T).solution  # (2, n): slope, value at the centre - centre
        assert (design @ coef - profile.T).abs().max() < 0.05, "the view is still a linear ramp"
        fits.append(coef)
    (zoom_x, shift_x), (zoom_y, shift_y) = fits
    torch.testing.assert_close(zoom_x, zoom_y, rtol=0, atol=1e-3)  # one centred square crop per view
    assert zoom_x.min() >= 0.9 - 1e-3 and zoom_x.max() <= 1 + 1e-3 and zoom_x.min() < 0.91 and zoom_x.max() > 0.99
    for shift in (shift_x - centre, shift_y - centre):
        assert shift.abs().max() <= 2.0 + 1e-3 and shift.abs().max() > 1.9 and shift.min() < 0 < shift.max()
    assert (shift_x - shift_y).abs().mean() > 0.3, "each axis draws its own shift"


@pytest.mark.parametrize("name", ["brightness", "contrast", "saturation"])
def test_each_colour_factor_is_drawn_per_image_in_one_plus_minus_its_strength(name):
    """With only one colour augmentation on, each view is the image under one factor f: brightness scales the
    pixels, contrast the distance from the image's mean grey, saturation the distance from each pixel's grey
    (ITU-R 601 luma). f is recovered per image, lies in 1 +- 0.3 and covers that range. Catches a factor that
    is dropped, applied to the wrong quantity or drawn from another range."""
    n = 128
    g = torch.Generator().manual_seed(4)
    image = (torch.rand(1, 20, 20, 3, generator=g) * 100 + 60).round().to(torch.uint8).expand(n, 20, 20, 3)
    off = dict(max_shift_pixels=0, min_zoom=1, brightness=0, contrast=0, saturation=0, noise_std=0)
    view = _unit(ps.augment(image.contiguous(), ps.SslConfig(**(off | {name: 0.3})), torch.Generator().manual_seed(5)))
    x = image[:1].permute(0, 3, 1, 2).double() / 255
    grey = lambda t: 0.299 * t[:, 0:1] + 0.587 * t[:, 1:2] + 0.114 * t[:, 2:3]  # noqa: E731
    reference = {"brightness": x, "contrast": x - grey(x).mean(dim=(2, 3), keepdim=True), "saturation": x - grey(x)}
    base = x - reference[name]
    ref = reference[name].expand(n, -1, -1, -1)
    factor = ((view.double() - base) * ref).sum(dim=(1, 2, 3)) / (ref * ref).sum(dim=(1, 2, 3))
    residual = view.double() - base - factor.view(n, 1, 1, 1) * ref
    assert residual.abs().max() < 1e-4, "the view is the image under one factor"
    assert factor.min() >= 0.7 - 1e-4 and factor.max() <= 1.3 + 1e-4
    assert factor.min() < 0.72 and factor.max() > 1.28 and factor.std() > 0.1


def test_noise_is_gaussian_of_noise_std_on_the_unit_scale():
    """Noise only: a mid-grey image comes back with per-pixel noise of mean 0 and standard deviation noise_std
    (0.02 of the [0, 1] range, not of 255 or of the normalised scale). Catches dropped or rescaled noise."""
    image = torch.full((16, 30, 30, 3), 128, dtype=torch.uint8)
    config = ps.SslConfig(max_shift_pixels=0, min_zoom=1, brightness=0, contrast=0, saturation=0, noise_std=0.02)
    noise = _unit(ps.augment(image, config, torch.Generator().manual_seed(6))) - 128 / 255
    assert abs(float(noise.mean())) < 1e-3 and abs(float(noise.std()) - 0.02) < 5e-4
