"""The controller table, the networks built from it, the image encoder and its weights."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pih.errors import PihError
from pih.policies import encoders, registry
from pih.policies.controllers import ControllerNet, PolicyModule, build_net
from pih.policies.registry import ControllerSpec, controller_names, get_controller, register_controller

PAPER = {  # name -> (head input width, goal independent), issue 3 section 2
    "resnet": (512, True), "resnet+ee": (515, False), "resnet+ft": (518, True), "resnet+ee+ft": (521, False),
    "resnet+ee-feat": (572, False), "resnet+ft-feat": (572, True), "resnet+ee+ft-feat": (572, False),
    "eef": (3, False),
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def encoder() -> encoders.ImageEncoder:
    return encoders.random_encoder(0)


def _batch(b: int = 4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    image = torch.randint(0, 256, (b, 60, 60, 3), dtype=torch.uint8, generator=g)
    return image, torch.randn(b, 6, generator=g), 0.4 + 0.01 * torch.randn(b, 3, generator=g)


def test_registry_holds_the_paper_table() -> None:
    assert set(PAPER) <= set(controller_names())
    for name, (width, goal_independent) in PAPER.items():
        spec = get_controller(name)
        assert spec.head_input_width == width, name
        assert spec.goal_independent is goal_independent, name


def test_wrong_name_lists_the_valid_ones() -> None:
    with pytest.raises(PihError, match=r"unknown controller 'resnet\+foo'") as err:
        get_controller("resnet+foo")
    assert all(name in str(err.value) for name in PAPER)


def test_a_new_controller_is_one_registration(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    spec = register_controller(ControllerSpec("ft-only-test", image=False, features=("ft",)))
    assert get_controller("ft-only-test") is spec and spec.head_input_width == 60 and spec.goal_independent
    with pytest.raises(ValueError, match="already registered"):
        register_controller(ControllerSpec("ft-only-test", image=False, raw=("ft",)))
    with pytest.raises(ValueError, match="unknown keys"):
        ControllerSpec("bad", image=True, raw=("torque",))


@pytest.mark.parametrize("name", list(PAPER))
def test_every_controller_maps_raw_observations_to_a_3d_action(name: str, encoder: encoders.ImageEncoder) -> None:
    spec = get_controller(name)
    net = build_net(spec, seed=0)
    assert net.head[0].in_features == PAPER[name][0]
    assert len([m for m in net.head if isinstance(m, torch.nn.Linear)]) == 2
    module = PolicyModule(spec, encoder if spec.image else None, net).eval()
    image, ft, ee = _batch()
    with torch.no_grad():
        out = module(image, ft, ee)
    assert out.shape == (4, 3) and out.dtype == torch.float32 and torch.isfinite(out).all()


def test_feature_mlp_outputs_60() -> None:
    net = build_net(get_controller("resnet+ee+ft-feat"), seed=0)
    assert net.feature_mlp(torch.zeros(2, 9)).shape == (2, 60)


def test_unused_inputs_do_not_matter(encoder: encoders.ImageEncoder) -> None:
    spec = get_controller("resnet+ft")
    module = PolicyModule(spec, encoder, build_net(spec, seed=0)).eval()
    image, ft, ee = _batch()
    with torch.no_grad():
        assert torch.equal(module(image, ft, ee), module(image, ft, ee + 1.0))
        assert not torch.equal(module(image, ft, ee), module(image, ft + 1.0, ee))


def test_normalisation_is_inside_raw_metres_in_and_out() -> None:
    net = build_net(get_controller("eef"), seed=0)
    ee = 0.4 + 0.01 * torch.randn(500, 3)
    actions = 0.001 * torch.randn(500, 3) + torch.tensor([0.0, 0.0, -0.0015])
    net.fit_normalizers({"ee": ee, "action": actions})
    torch.testing.assert_close(net.norms["action"].mean, actions.mean(0))
    torch.testing.assert_close(net.norms["ee"](ee).std(0, unbiased=False), torch.ones(3), atol=1e-4, rtol=0)
    # a zero head output decodes to the mean action, in metres
    torch.nn.init.zeros_(net.head[-1].weight)
    torch.nn.init.zeros_(net.head[-1].bias)
    torch.testing.assert_close(net(None, None, ee[:3]), actions.mean(0).expand(3, 3))
    assert "norms.ee.mean" in net.state_dict() and "norms.action.std" in net.state_dict()


def test_the_head_input_is_laid_out_as_the_table_says(monkeypatch: pytest.MonkeyPatch) -> None:
    """The head reads f^I, then the raw keys in the table's order (``resnet+ee+ft``: f^I ++ ee ++ ft),
    then the feature MLP's output (2 layers, ReLU after each: ``resnet+ee+ft-feat``), each
    normalised. A checkpoint's first-layer columns mean these inputs, so an order change (or a
    dropped ReLU) would silently misread every saved run."""
    from pih.policies import controllers

    seen: list[torch.Tensor] = []
    real = controllers.concat_linear
    monkeypatch.setattr(controllers, "concat_linear",
                        lambda parts, linear: seen.append(torch.cat(parts, -1)) or real(parts, linear))
    g = torch.Generator().manual_seed(2)
    stats = {"image": torch.randn(50, 512, generator=g).relu(), "ft": torch.randn(50, 6, generator=g),
             "ee": 0.4 + 0.01 * torch.randn(50, 3, generator=g), "action": 1e-3 * torch.randn(50, 3, generator=g)}
    for name in ("resnet+ee+ft", "resnet+ee+ft-feat"):
        net = build_net(get_controller(name), seed=0)
        net.fit_normalizers(stats)
        with torch.no_grad():
            z = {k: (stats[k][:4] - net.norms[k].mean) / net.norms[k].std for k in ("image", "ft", "ee")}
            seen.clear()
            net(stats["image"][:4], stats["ft"][:4], stats["ee"][:4])
            if name == "resnet+ee+ft":
                want = torch.cat([z["image"], z["ee"], z["ft"]], -1)
            else:
                first, second = (m for m in net.feature_mlp if isinstance(m, torch.nn.Linear))
                low = torch.cat([z["ee"], z["ft"]], -1)
                want = torch.cat([z["image"], second(first(low).relu()).relu()], -1)
        assert len(seen) == 1
        torch.testing.assert_close(seen[0], want)


def test_a_constant_input_is_normalised_by_the_floor_not_divided_by_zero() -> None:
    """A dead image feature (always 0 after the encoder's ReLU) or a constant reading gets the std
    floor: finite inputs and actions, not NaN."""
    net = build_net(get_controller("resnet+ft"), seed=0)
    g = torch.Generator().manual_seed(3)
    image, ft = torch.randn(40, 512, generator=g).relu(), torch.randn(40, 6, generator=g)
    image[:, 7], ft[:, 5] = 0.0, 0.25
    net.fit_normalizers({"image": image, "ft": ft, "action": 1e-3 * torch.randn(40, 3, generator=g)})
    assert float(net.norms["image"].std[7]) == pytest.approx(1e-3)
    assert float(net.norms["ft"].std[5]) == pytest.approx(1e-3)
    with torch.no_grad():
        assert torch.isfinite(net(image, ft, None)).all()


def test_same_seed_same_initial_weights_and_global_rng_untouched() -> None:
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a, b = build_net(get_controller("resnet+ft-feat"), 7), build_net(get_controller("resnet+ft-feat"), 7)
    assert torch.equal(torch.random.get_rng_state(), before)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    c = build_net(get_controller("resnet+ft-feat"), 8)
    assert not torch.equal(a.head[0].weight, c.head[0].weight)


def test_image_encoder_gives_512_features_and_normalises_inside(encoder: encoders.ImageEncoder) -> None:
    image, _, _ = _batch(2)
    with torch.no_grad():
        f = encoder(image)
        x = (image.permute(0, 3, 1, 2).float() / 255 - torch.tensor(encoders.IMAGENET_MEAN).view(1, 3, 1, 1))
        direct = encoder.trunk(x / torch.tensor(encoders.IMAGENET_STD).view(1, 3, 1, 1))
    assert f.shape == (2, 512)
    torch.testing.assert_close(f, direct)


def test_random_weights_are_seeded() -> None:
    a, b = encoders.resolve_encoder_weights("random"), encoders.resolve_encoder_weights("random")
    assert a.weights_id == b.weights_id
    assert torch.equal(a.build().trunk.conv1.weight, b.build().trunk.conv1.weight)


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_weights_file_loads_with_or_without_fc(tmp_path: Path, suffix: str, encoder: encoders.ImageEncoder) -> None:
    from safetensors.torch import save_file

    import torchvision

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(5)
        source = torchvision.models.resnet18(weights=None)
    state = source.state_dict()  # with fc.* keys, as torchvision ships them
    path = tmp_path / f"w{suffix}"
    torch.save(state, path) if suffix == ".pth" else save_file(state, str(path))
    weights = encoders.resolve_encoder_weights(str(path))
    assert weights.weights_id.startswith("file-")
    loaded = weights.build()
    assert torch.equal(loaded.trunk.conv1.weight, source.conv1.weight)
    assert not torch.equal(loaded.trunk.conv1.weight, encoder.trunk.conv1.weight)


def test_unusable_weights_are_one_line_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    with pytest.raises(PihError, match="not in the torch hub cache.*--encoder-weights") as err:
        encoders.resolve_encoder_weights("imagenet")
    assert "\n" not in str(err.value)
    with pytest.raises(PihError, match="no such file"):
        encoders.resolve_encoder_weights(str(tmp_path / "missing.pth"))
    bad = tmp_path / "bad.safetensors"
    from safetensors.torch import save_file

    save_file({"conv1.weight": torch.zeros(1)}, str(bad))
    with pytest.raises(PihError, match="do not fit torchvision's resnet18"):
        encoders.resolve_encoder_weights(str(bad)).build()


def test_imagenet_weights_come_from_the_hub_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import torchvision

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    target = encoders.imagenet_cache_path()
    target.parent.mkdir(parents=True)
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), target)
    weights = encoders.resolve_encoder_weights("imagenet")
    assert weights.path == target and weights.weights_id.startswith("imagenet1k-v1-")
    assert isinstance(weights.build(), encoders.ImageEncoder)


def test_controller_net_requires_encoder_exactly_for_image_controllers(encoder: encoders.ImageEncoder) -> None:
    spec = get_controller("eef")
    with pytest.raises(ValueError, match="an image encoder is needed exactly when the controller sees the image"):
        PolicyModule(spec, encoder, ControllerNet(spec))


def test_sim_weights_come_from_the_project_pretraining(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from safetensors.torch import save_file

    import pih.policies.pretrain as pretrain

    path = tmp_path / "sim.safetensors"
    save_file({k: v.clone() for k, v in encoders.random_encoder(9).trunk.state_dict().items()}, str(path))
    calls = []
    monkeypatch.setattr(pretrain, "ensure_sim_encoder",
                        lambda seed=0, progress=True, env_config=None: calls.append((seed, env_config)) or path)
    weights = encoders.resolve_encoder_weights("sim", progress=False)
    assert calls == [(0, None)] and weights.path == path and weights.weights_id.startswith("sim-")
    assert torch.equal(weights.build().trunk.conv1.weight, encoders.random_encoder(9).trunk.conv1.weight)


def test_imagenet_weights_are_looked_up_where_torchvision_downloads_them(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """torchvision's download of IMAGENET1K_V1 lands in ``<torch hub dir>/checkpoints/resnet18-f37072fd.pth``
    (``torch.hub.load_state_dict_from_url``); ``imagenet`` reads that very file, also when it holds a
    ``{"state_dict": ...}`` checkpoint (catches another folder, and the wrapper not unpacked)."""
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    assert encoders.imagenet_cache_path() == tmp_path / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
    source = encoders.random_encoder(6).trunk  # torchvision's layout (tests/test_resnet.py)
    target = tmp_path / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
    target.parent.mkdir(parents=True)
    torch.save({"state_dict": source.state_dict()}, target)
    assert torch.equal(encoders.resolve_encoder_weights("imagenet").build().trunk.layer4[1].bn2.running_var,
                       source.layer4[1].bn2.running_var)


class _RunsCode:
    """A pickled object whose unpickling creates ``path`` (what a weights file must never do)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def test_a_weights_file_that_misses_a_tensor_holds_other_values_or_runs_code_is_refused(tmp_path: Path) -> None:
    """Every trunk weight must come from the file (a missing one would stay uninitialised memory:
    catches a non-strict load), a ``.pth`` of anything but tensors is refused, and loading never
    runs pickled code (catches ``weights_only=False``)."""
    from safetensors.torch import save_file

    state = {k: v.clone() for k, v in encoders.random_encoder(3).trunk.state_dict().items()}
    missing = tmp_path / "missing.safetensors"
    save_file({k: v for k, v in state.items() if k != "layer4.1.bn2.running_var"}, str(missing))
    with pytest.raises(PihError, match="do not fit torchvision's resnet18"):
        encoders.resolve_encoder_weights(str(missing)).build()
    other = tmp_path / "other.pth"
    torch.save({**state, "epoch": 3}, other)
    with pytest.raises(PihError, match="not a state_dict of tensors"):
        encoders.resolve_encoder_weights(str(other)).build()
    marker = tmp_path / "code-ran"
    code = tmp_path / "code.pth"
    torch.save({**state, "extra": _RunsCode(marker)}, code)
    with pytest.raises(PihError, match="cannot read encoder weights"):
        encoders.resolve_encoder_weights(str(code)).build()
    assert not marker.exists(), "unpickling the file ran its code"
