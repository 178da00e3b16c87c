"""The ``sim`` encoder weights: file contents, cache, determinism, learning, sidecar and CLI errors."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys

from pathlib import Path

import numpy as np
import pytest
import torch

from safetensors.torch import load_file
from torchvision.models import resnet18

from pih.cli import main
from pih.envs.peg_in_hole import EnvConfig
from pih.errors import PihError
from pih.policies import pretrain as pt

TINY = pt.PretrainConfig(images=64, heldout_images=32, epochs=1, batch_size=16)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> "pt.Path":
    mp = pytest.MonkeyPatch()
    mp.setenv("PIH_CACHE_DIR", str(tmp_path_factory.mktemp("encoders")))
    try:
        yield pt.ensure_sim_encoder(seed=0, progress=False, config=TINY)
    finally:
        mp.undo()


def test_file_is_resnet18_without_fc_and_loads_strictly(tiny_weights):
    state = load_file(tiny_weights)
    reference = resnet18(weights=None).state_dict()
    assert set(state) == {k for k in reference if not k.startswith("fc.")}
    model = resnet18(weights=None)
    model.load_state_dict({**state, "fc.weight": model.fc.weight, "fc.bias": model.fc.bias}, strict=True)
    assert all(state[k].shape == reference[k].shape and state[k].dtype == reference[k].dtype for k in state)
    assert state["bn1.running_var"].ne(1).any(), "batch-norm statistics were not trained"


def test_second_call_is_a_cache_hit(tiny_weights, monkeypatch):
    before = tiny_weights.stat()
    monkeypatch.setenv("PIH_CACHE_DIR", str(tiny_weights.parents[1]))
    monkeypatch.setattr(pt, "pretrain", lambda *a, **k: pytest.fail("retrained on a cache hit"))
    assert pt.ensure_sim_encoder(seed=0, progress=False, config=TINY) == tiny_weights
    after = tiny_weights.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)


def test_same_seed_same_bytes_in_another_process(tiny_weights, tmp_path):
    """Same seed, machine and thread count: the same bytes. The other process runs with the thread
    count the fixture's run recorded (this worker's may have been changed since by other tests'
    in-process commands, and the child would otherwise inherit their OMP_NUM_THREADS)."""
    threads = int(pt.read_sidecar(tiny_weights)["torch_threads"])
    code = (f"import torch; torch.set_num_threads({threads}); from pih.policies import pretrain as pt; "
            f"print(pt.ensure_sim_encoder(seed=0, progress=False, config=pt.PretrainConfig(**{TINY.to_dict()!r})))")
    env = {**os.environ, "PIH_CACHE_DIR": str(tmp_path), "PYTHONHASHSEED": "12345"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    again = pt.Path(out.stdout.strip().splitlines()[-1])
    assert again.parent == tmp_path / "encoders" and again.name == tiny_weights.name
    assert pt.read_sidecar(again)["torch_threads"] == threads
    assert again.read_bytes() == tiny_weights.read_bytes()


def test_other_seed_differs_and_caller_rng_is_untouched(tiny_weights, fresh_cache):
    torch.manual_seed(123)
    rng_before = torch.get_rng_state()
    other = load_file(pt.ensure_sim_encoder(seed=1, progress=False, config=TINY))
    assert torch.equal(torch.get_rng_state(), rng_before)
    assert not torch.are_deterministic_algorithms_enabled()
    assert not torch.equal(other["conv1.weight"], load_file(tiny_weights)["conv1.weight"])


def test_sidecar_has_config_provenance_and_losses(tiny_weights):
    record = pt.read_sidecar(tiny_weights)
    assert record["config"] == TINY.to_dict() and record["seed"] == 0
    assert {"pih_version", "mujoco_version", "torch_version", "git_commit"} <= set(record["provenance"])
    held = record["heldout"]
    assert math.isfinite(held["loss"]) and held["baseline_loss"] > 0
    assert len(held["rmse_mm"]) == 3 and held["baseline_mean_error_mm"] > 1.0  # poses spread over cm
    assert [h["epoch"] for h in record["history"]] == [1]
    assert record["input_normalisation"]["mean"] == list(pt.IMAGENET_MEAN)
    assert record["weights_file"] == tiny_weights.name


def test_pretext_learns_beyond_predicting_the_mean(fresh_cache):
    config = pt.PretrainConfig(images=256, heldout_images=64, epochs=3, batch_size=32)
    record = pt.read_sidecar(pt.ensure_sim_encoder(seed=0, progress=False, config=config))
    held = record["heldout"]
    assert held["loss"] < 0.5 * held["baseline_loss"], held  # 0.19 vs 0.92 (fp32, AVX2 VM); 384 images: 0.11-0.16 vs 1.06-1.10
    assert held["mean_error_mm"] < held["baseline_mean_error_mm"]


def test_cache_key_depends_on_config_and_seed():
    keys = {pt.cache_key(TINY, 0), pt.cache_key(TINY, 1), pt.cache_key(dataclasses.replace(TINY, lr=2e-3), 0)}
    assert len(keys) == 3 and pt.cache_key(TINY, 0) == pt.cache_key(pt.PretrainConfig(**TINY.to_dict()), 0)
    other_camera = EnvConfig(scene=EnvConfig().scene.replace(camera_fovy=50.0))
    assert pt.scene_fingerprint(other_camera) != pt.scene_fingerprint() == pt.scene_fingerprint(EnvConfig())


def test_bf16_follows_the_cpu_and_enters_the_key(monkeypatch, tmp_path):
    """The default arithmetic is the CPU's (bf16 autocast only with bf16 in hardware: 20x slower
    than fp32 on an AVX2 CPU); the resolved choice is the config's, so an encoder pre-trained in
    bf16 is never taken for an fp32 one (another key, another file)."""
    import pih.cpu

    from pih.cpu import cpu_flags, native_bf16

    assert native_bf16(frozenset({"avx2", "avx512f", "amx_bf16"})) and native_bf16(frozenset({"avx512_bf16"}))
    assert not native_bf16(frozenset({"avx2", "avx512f", "avx512_vnni"})) and not native_bf16(frozenset())
    assert pt.PretrainConfig().bf16 is native_bf16(cpu_flags())
    for hardware in (True, False):
        monkeypatch.setattr(pih.cpu, "native_bf16", lambda flags=None, answer=hardware: answer)
        assert pt.PretrainConfig().bf16 is hardware and pt.PretrainConfig().to_dict()["bf16"] is hardware
        assert pt.PretrainConfig(bf16=not hardware).bf16 is (not hardware)  # an explicit choice stays
    assert pt.cache_key(dataclasses.replace(TINY, bf16=True), 0) != pt.cache_key(dataclasses.replace(TINY, bf16=False), 0)


def test_a_randomised_condition_has_its_own_encoder_and_the_others_share_the_ideal_one():
    from pih.envs.conditions import env_config_for

    ideal = pt.cache_key(TINY, 0)
    for name in ("ideal", "noise", "tilt", "arm6"):
        assert pt.cache_key(TINY, 0, env_config_for(name)) == ideal, name
        assert pt.encoder_path(0, TINY, env_config_for(name)) == pt.encoder_path(0, TINY)
    visual, real = (pt.cache_key(TINY, 0, env_config_for(n)) for n in ("visual", "real"))
    assert len({ideal, visual, real}) == 3
    assert pt.encoder_path(0, TINY, env_config_for("visual")).name.startswith("resnet18-sim-dr-seed0-")


def test_randomised_pretext_images_draw_a_look_each_and_keep_their_targets():
    """Under ``visual`` the same pose renders differently from image to image (each its own look)
    with the same target; the plain scene renders one pose identically every time."""
    from pih.envs.conditions import env_config_for

    hole = np.tile(np.asarray(EnvConfig().scene.train_hole_xy), (3, 1))
    offset = np.tile([0.004, -0.003, 0.01], (3, 1))
    plain, plain_t = pt.render_poses(hole, offset, EnvConfig(), False, "plain")
    looks, looks_t = pt.render_poses(hole, offset, env_config_for("visual"), False, "visual")
    assert np.array_equal(plain[0], plain[1]) and np.array_equal(plain[1], plain[2])
    np.testing.assert_allclose(looks_t, plain_t, atol=1e-9)
    diffs = [np.abs(looks[i].astype(int) - looks[j]).mean() for i, j in ((0, 1), (1, 2), (0, 2))]
    assert min(diffs) > 5.0, diffs
    again, _ = pt.render_poses(hole[:1], offset[:1], env_config_for("visual"), False, "visual", first_look=1)
    assert np.abs(again[0].astype(int) - looks[1]).mean() < 4.0  # the same look, fresh pixel noise


def test_poses_cover_free_air_surface_and_inside_the_hole():
    env = EnvConfig()
    config = pt.PretrainConfig()
    hole_xy, offset = pt.sample_poses(np.random.default_rng(0), 4000, config, env)
    train = np.asarray(env.scene.train_hole_xy)
    assert np.all(np.abs(hole_xy - train) <= env.hole_workspace_half)
    assert np.ptp(hole_xy, axis=0).min() > 1.5 * env.hole_workspace_half  # spread over the workspace
    inside = offset[:, 2] < 0
    gap = env.scene.hole_radius - env.scene.peg_radius
    assert np.all(np.linalg.norm(offset[inside, :2], axis=1) <= gap)
    assert offset[inside, 2].min() >= -env.scene.hole_depth
    on_surface = offset[:, 2] == 0
    assert abs(inside.mean() - config.inside_fraction) < 0.03
    assert abs(on_surface.mean() - config.surface_fraction - config.near_fraction) < 0.03
    assert np.all(np.abs(offset[:, :2]) <= config.peg_offset_half) and offset[:, 2].max() <= config.max_height


def test_rendering_problem_in_the_child_is_one_pih_error(fresh_cache, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    with pytest.raises(PihError, match="rendering is disabled"):
        pt.ensure_sim_encoder(seed=0, progress=False, config=TINY)


@pytest.mark.parametrize("argv", [["--images", "0"], ["--epochs", "0"], ["--images", "-5"]])
def test_bad_settings_exit_2_with_one_line(argv, capsys, fresh_cache):
    assert main(["pretrain", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pih pretrain: error: invalid pretrain setting") and "\n" not in err


@pytest.mark.parametrize("argv, message", [(["--conditions", "foggy"], "unknown conditions 'foggy'"),
                                           (["--objective", "ssl", "--conditions", "visual"], "for --objective sim")])
def test_bad_conditions_exit_2_with_one_line(argv, message, capsys, fresh_cache):
    assert main(["pretrain", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not list(fresh_cache.rglob("*.safetensors"))


def test_cli_pretrains_a_randomised_conditions_own_encoder(fresh_cache, capsys):
    """``pih pretrain --conditions visual`` writes the encoder a ``visual`` study pre-trains (its
    path and key), distinct from the ideal one; ``--conditions noise`` is the ideal encoder."""
    from pih.envs.conditions import env_config_for

    config = dataclasses.replace(pt.PretrainConfig(), images=64, epochs=1)
    assert main(["pretrain", "--images", "64", "--epochs", "1", "--conditions", "visual"]) == 0
    printed = Path(capsys.readouterr().out.strip())
    assert printed == pt.encoder_path(0, config, env_config_for("visual")) != pt.encoder_path(0, config)
    assert pt.encoder_path(0, config, env_config_for("noise")) == pt.encoder_path(0, config)
    assert printed.name.startswith("resnet18-sim-dr-seed0-") and printed.is_file()
    assert pt.read_sidecar(printed)["env_config"]["domain_randomization"] is True


class _Rendered(Exception):
    """Raised by :func:`_stop_at_the_renderer`'s renderer once it has seen what it was asked to render."""


def _stop_at_the_renderer(monkeypatch) -> list[tuple[dict, EnvConfig]]:
    """Replace the pretext renderer by one that records ``(poses, env_config)`` and raises
    :class:`_Rendered`: what pre-training asks to render, without rendering or training."""
    seen: list[tuple[dict, EnvConfig]] = []

    def stop(poses, env_config, progress):
        seen.append((dict(poses), env_config))
        raise _Rendered

    monkeypatch.setattr(pt, "render_isolated", stop)
    return seen


@pytest.mark.parametrize("via", ["cli", "library"])
def test_a_condition_that_keeps_the_look_pretrains_on_the_ideal_images(via, fresh_cache, monkeypatch):
    """``--conditions tilt`` (a tilted peg, the look kept) shares the ideal encoder's key and file,
    so it must render the ideal images too: rendered with the peg tilted, they were cached where
    every ideal ``--encoder-weights sim`` run would then find them."""
    from pih.envs.conditions import env_config_for

    seen = _stop_at_the_renderer(monkeypatch)
    with pytest.raises(_Rendered):
        if via == "cli":
            main(["pretrain", "--images", "64", "--epochs", "1", "--conditions", "tilt"])
        else:
            pt.ensure_sim_encoder(0, progress=False, config=TINY, env_config=env_config_for("tilt"))
    assert env_config_for("tilt").scene != EnvConfig().scene  # the case: tilt changes the scene
    assert [env for _, env in seen] == [EnvConfig()]


def test_cli_defaults_are_the_ones_its_help_states(cli_help):
    """``pih pretrain`` without options pre-trains ``sim`` at seed 0 on the configs' images and epochs, the
    numbers its help quotes (6000 images; 5 epochs sim, 2 ssl): catches a config default changed without it."""
    from pih.cli import build_parser
    from pih.commands.pretrain import config_from_args, objective
    from pih.policies.pretrain_ssl import SslConfig

    args = build_parser().parse_args(["pretrain"])
    assert (args.objective, args.seed, args.conditions) == ("sim", 0, None)
    sim, ssl = (config_from_args(args, objective(name)) for name in ("sim", "ssl"))
    assert sim == pt.PretrainConfig() and ssl == SslConfig() and sim.images == ssl.images
    assert f"(default {sim.images})" in cli_help["pretrain"]["images"]
    assert f"(default {sim.epochs} sim, {ssl.epochs} ssl)" in cli_help["pretrain"]["epochs"]
    assert "(default sim)" in cli_help["pretrain"]["objective"]


def test_config_rejects_impossible_settings():
    with pytest.raises(PihError, match="batch_size"):
        pt.PretrainConfig(images=8, batch_size=16)
    with pytest.raises(PihError, match="fractions"):
        pt.PretrainConfig(surface_fraction=0.5, near_fraction=0.3, inside_fraction=0.3)


def test_cli_prints_the_weights_path_then_reports_the_cache_hit(fresh_cache, capsys):
    assert main(["pretrain", "--images", "64", "--epochs", "1", "--seed", "3"]) == 0
    first = capsys.readouterr()
    path = pt.Path(first.out.strip())
    assert path.is_file() and path.parent == fresh_cache / "encoders" and "seed3" in path.name
    assert "sim encoder: 64 images x 1 epochs" in first.err
    assert main(["pretrain", "--images", "64", "--epochs", "1", "--seed", "3"]) == 0
    second = capsys.readouterr()
    assert second.out.strip() == str(path) and second.err.startswith("cached sim encoder:")


def test_pose_kinds_follow_their_fractions_and_fill_their_ranges():
    """Each kind of pose is drawn as often as its fraction says and over its whole range: near-hole
    poses within ``near_hole_half`` (catches them spread over the offset square, or the surface and
    near fractions swapped), inside poses down to the hole's floor and free-air poses up to
    ``max_height`` (catches a depth or height range cut short)."""
    env, config, n = EnvConfig(), pt.PretrainConfig(), 8000
    _, offset = pt.sample_poses(np.random.default_rng(1), n, config, env)
    near = (offset[:, 2] == 0) & np.all(np.abs(offset[:, :2]) <= config.near_hole_half, axis=1)
    # a surface pose lands in the near square with the squares' area ratio
    area_ratio = (config.near_hole_half / config.peg_offset_half) ** 2
    expected_near = config.near_fraction + config.surface_fraction * area_ratio
    assert abs(near.mean() - expected_near) < 0.02, near.mean()
    depth, height = -offset[offset[:, 2] < 0, 2], offset[offset[:, 2] > 0, 2]
    full_depth, top = env.scene.hole_depth, config.max_height
    assert depth.max() > 0.95 * full_depth and abs(depth.mean() - full_depth / 2) < 0.1 * full_depth
    assert height.max() > 0.95 * top and abs(height.mean() - top / 2) < 0.05 * top


def _poses_reaching_the_renderer(monkeypatch, seed: int) -> dict:
    """The (hole_xy, offset) sets :func:`pt.render_datasets` hands to the renderer (stopped there)."""
    seen = _stop_at_the_renderer(monkeypatch)
    with pytest.raises(_Rendered):
        pt.render_datasets(seed, TINY, EnvConfig(), progress=False)
    return seen[-1][0]


def test_held_out_poses_are_a_separate_stream_of_the_seed(monkeypatch):
    """The held-out images are never drawn from the training stream (catches both sets sampled
    from the same generator: the held-out holes would repeat the first training holes) and the
    poses are the seed's (the same seed draws them again)."""
    poses = _poses_reaching_the_renderer(monkeypatch, 0)
    (train_hole, train_offset), (held_hole, held_offset) = poses["train"], poses["held-out"]
    assert len(train_hole) == TINY.images and len(held_hole) == TINY.heldout_images
    assert not np.isin(held_hole, train_hole).any() and not np.isin(held_offset[:, :2], train_offset[:, :2]).any()
    again = _poses_reaching_the_renderer(monkeypatch, 0)
    assert all(np.array_equal(a, b) for k in poses for a, b in zip(poses[k], again[k]))


def test_held_out_images_under_randomisation_never_share_a_training_look():
    """Under ``visual`` the held-out set's looks start at ``HELDOUT_LOOKS``, the training set's at
    0: the same pose in both sets renders with another look (catches both sets starting at 0)."""
    from pih.envs.conditions import env_config_for

    pose = (np.asarray([EnvConfig().scene.train_hole_xy]), np.asarray([[0.004, -0.003, 0.01]]))
    out = pt.render_isolated({"train": pose, "held-out": pose}, env_config_for("visual"), progress=False)
    (train, train_target), (held, held_target) = out["train"], out["held-out"]
    np.testing.assert_array_equal(train_target, held_target)
    assert np.abs(train[0].astype(int) - held[0]).mean() > 5.0  # a look apart; the same look is < 4 (pixel noise)


def test_a_pose_is_rendered_where_it_says():
    """The target is ``hole_position - ee`` of the pose placed, the negated tip offset (catches an
    offset component dropped), and the image follows the pose (catches the camera rendering the
    reset state: two heights over one point would look the same)."""
    hole = np.tile(np.asarray(EnvConfig().scene.train_hole_xy), (3, 1))
    offset = np.array([[0.004, -0.003, 0.005], [0.004, -0.003, 0.02], [0.0, 0.0, -0.004]])
    images, targets = pt.render_poses(hole, offset, EnvConfig(), False, "poses")
    np.testing.assert_allclose(targets, -offset, atol=1e-6)
    assert np.abs(images[0].astype(int) - images[1]).mean() > 2.0


def test_images_are_normalised_as_the_encoder_normalises_them():
    """Pre-training feeds the trunk exactly what :class:`ImageEncoder` feeds it downstream
    (catches pretrain's ImageNet mean or std drifting from the encoder's)."""
    from pih.policies.encoders import random_encoder

    encoder = random_encoder(0)
    images = torch.randint(0, 256, (2, 60, 60, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(encoder.trunk(pt.normalise_images(images)), encoder(images), rtol=0, atol=1e-6)


def test_heldout_metrics_on_a_case_worked_by_hand():
    """Standardised MSE per axis, per-axis RMSE and mean Euclidean error in mm, and the same for
    predicting the training mean (catches a wrong unit, a per-component error, a pooled std)."""
    target = np.zeros((2, 3))
    pred = np.array([[0.003, 0.004, 0.0], [0.0, 0.0, 0.0]])
    mean, std = np.array([0.0, 0.0, 0.002]), np.array([0.001, 0.002, 0.004])
    got = pt.heldout_metrics(pred, target, mean, std)
    assert got["loss"] == pytest.approx((9 + 4) / 6)
    assert got["rmse_mm"] == pytest.approx([3 / math.sqrt(2), 4 / math.sqrt(2), 0.0])
    assert got["mean_error_mm"] == pytest.approx(2.5)
    assert got["baseline_loss"] == pytest.approx(2 * 0.25 / 6) and got["baseline_mean_error_mm"] == pytest.approx(2.0)
    assert got["baseline_rmse_mm"] == pytest.approx([0.0, 0.0, 2.0])


def test_targets_are_standardised_with_the_training_split_and_held_out_is_predicted_in_eval_mode():
    """``fit`` standardises with the training targets' mean and std, never the held-out ones, and
    ``predict`` runs the network in eval mode without touching its batch-norm statistics."""
    rng = np.random.default_rng(0)
    config = pt.PretrainConfig(images=16, heldout_images=8, epochs=1, batch_size=16)
    train = rng.integers(0, 256, (16, 60, 60, 3), dtype=np.uint8), rng.normal(0.0, 0.01, (16, 3)).astype(np.float32)
    heldout = rng.integers(0, 256, (8, 60, 60, 3), dtype=np.uint8), rng.normal(0.05, 0.03, (8, 3)).astype(np.float32)
    _, _, metrics = pt.fit(0, config, train, heldout, progress=False)
    np.testing.assert_allclose(metrics["target_mean_m"], train[1].mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(metrics["target_std_m"], train[1].std(axis=0), rtol=1e-3)

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = pt.make_model().train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    images = torch.from_numpy(heldout[0])
    got = pt.predict(model, images, batch_size=4)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items()), "batch-norm statistics changed"
    with torch.no_grad():
        torch.testing.assert_close(got, model.eval()(pt.normalise_images(images)))


def test_learning_rate_warms_up_linearly_then_decays_to_zero():
    """The documented schedule: a linear warm-up over ``warmup_fraction`` of the steps reaching the
    peak, then a cosine to zero at the last step (catches a first step at lr 0 or a wrong decay)."""
    factor = pt._lr_lambda(100, 0.05)
    assert [factor(s) for s in range(5)] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])
    assert factor(5) == pytest.approx(1.0)
    assert factor(5 + 47) == pytest.approx(0.5 * (1 + math.cos(math.pi * 47 / 95)))
    decay = [factor(s) for s in range(5, 101)]
    assert all(a > b for a, b in zip(decay, decay[1:])) and decay[-1] == pytest.approx(0.0, abs=1e-12)


def test_force_rebuilds_and_weights_without_their_record_are_not_a_hit(tmp_path):
    """``build_cached`` builds once, a hit builds nothing, ``force`` builds again and overwrites,
    and a weights file whose sidecar is gone is built again (both files make the cache)."""
    builds = []

    def build():
        builds.append(1)
        return {"build": len(builds)}, {"w": torch.full((3,), float(len(builds)))}

    path = tmp_path / "enc.safetensors"
    for force in (False, False, True):
        assert pt.build_cached(path, "k", build, force, None) == path
    assert len(builds) == 2 and torch.equal(load_file(path)["w"], torch.full((3,), 2.0))
    assert pt.read_sidecar(path) == {"build": 2, "weights_file": path.name, "key": "k"}
    path.with_suffix(".json").unlink()
    pt.build_cached(path, "k", build, False, None)
    assert len(builds) == 3 and pt.is_cached(path)
