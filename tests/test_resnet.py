"""pih's ResNet18 is torchvision's, bit for bit, and the library never imports torchvision.

Held against torchvision itself (a test dependency): the same state_dict keys, order and shapes;
the same random initialisation for a seed (so the ``random`` encoder, the pre-training start and
every cache key made before this module existed are unchanged); the same outputs on the same
weights, in eval and train mode; torchvision's own files load strictly, both ways.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
import torchvision

from pih.policies.resnet import IMAGENET1K_V1_URL, resnet18


def _seeded(build, seed: int):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


@pytest.mark.parametrize("num_classes", [1000, 3])
@pytest.mark.parametrize("seed", [0, 7])
def test_initialisation_draws_torchvisions_bits(seed: int, num_classes: int) -> None:
    ours = _seeded(lambda: resnet18(num_classes=num_classes), seed).state_dict()
    theirs = _seeded(lambda: torchvision.models.resnet18(weights=None, num_classes=num_classes), seed).state_dict()
    assert list(ours) == list(theirs)  # keys in the same order
    for key in theirs:
        assert ours[key].shape == theirs[key].shape, key
        assert torch.equal(ours[key], theirs[key]), key
    # and the RNG is left where torchvision leaves it (a caller drawing next sees the same numbers)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        resnet18(num_classes=num_classes)
        after_ours = torch.rand(4)
        torch.manual_seed(seed)
        torchvision.models.resnet18(weights=None, num_classes=num_classes)
        assert torch.equal(after_ours, torch.rand(4))


def test_a_different_seed_gives_different_weights() -> None:
    a = _seeded(resnet18, 0).state_dict()["layer3.1.conv2.weight"]
    b = _seeded(resnet18, 1).state_dict()["layer3.1.conv2.weight"]
    assert not torch.equal(a, b)


@pytest.mark.parametrize("train", [False, True])
def test_forward_matches_torchvision_on_the_same_weights(train: bool) -> None:
    theirs = _seeded(lambda: torchvision.models.resnet18(weights=None), 3)
    with torch.no_grad():  # non-trivial batch-norm statistics, so eval mode is not the identity
        for module in theirs.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 1.5)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    ours = resnet18()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    ours.train(train)
    theirs.train(train)
    x = torch.randn(5, 3, 60, 60, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.equal(ours(x), theirs(x))
    if train:  # the running statistics move the same way
        assert torch.equal(ours.layer2[0].downsample[1].running_mean, theirs.layer2[0].downsample[1].running_mean)


def test_our_weights_load_into_torchvision_strictly() -> None:
    theirs = torchvision.models.resnet18(weights=None)
    theirs.load_state_dict(_seeded(resnet18, 0).state_dict(), strict=True)


def test_imagenet_url_is_torchvisions() -> None:
    assert IMAGENET1K_V1_URL == torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url


def test_an_uninitialised_network_draws_nothing_and_takes_a_strict_load() -> None:
    source = _seeded(resnet18, 5)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(11)
        empty = resnet18(initialise=False)
        after = torch.rand(3)
        torch.manual_seed(11)
        assert torch.equal(after, torch.rand(3))  # the global RNG did not move
    assert {t.device.type for t in [*empty.parameters(), *empty.buffers()]} == {"cpu"}
    assert [(k, v.shape, v.dtype) for k, v in empty.state_dict().items()] == \
        [(k, v.shape, v.dtype) for k, v in source.state_dict().items()]
    assert all(p.requires_grad for p in empty.parameters())
    empty.load_state_dict(source.state_dict(), strict=True)
    x = torch.randn(2, 3, 60, 60, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        assert torch.equal(empty.eval()(x), source.eval()(x))


def test_a_file_without_batch_counts_loads_to_zero_counts() -> None:
    """Batch norm's strict load accepts a state_dict without ``num_batches_tracked`` (older
    torchvision files) and keeps the module's own: zero, never leftover memory."""
    state = {k: v for k, v in _seeded(resnet18, 2).state_dict().items() if not k.endswith("num_batches_tracked")}
    for _ in range(3):
        garbage = torch.full((1 << 16,), 7, dtype=torch.int64)  # memory an allocator may hand back
        del garbage
        empty = resnet18(initialise=False)
        empty.load_state_dict(state, strict=True)
        counts = [v for k, v in empty.state_dict().items() if k.endswith("num_batches_tracked")]
        assert counts and all(int(c) == 0 for c in counts)


def test_loading_and_running_an_encoder_imports_neither_torchvision_nor_dynamo(tmp_path) -> None:
    """The point of the module: a process that evaluates or trains skips ``import torchvision``
    and ``torch._dynamo`` (both through a random encoder and a strict load from a file)."""
    from safetensors.torch import save_file

    weights = tmp_path / "trunk.safetensors"
    save_file({k: v.contiguous() for k, v in _seeded(resnet18, 1).state_dict().items() if not k.startswith("fc.")},
              str(weights))
    code = (
        "import sys, torch\n"
        "from pathlib import Path\n"
        "from pih.policies.encoders import EncoderWeights, random_encoder, inference_encoder\n"
        "import pih.policies.pretrain, pih.policies.pretrain_ssl, pih.policies.policy, pih.evaluate\n"
        f"loaded = EncoderWeights('file', 'file-x', Path({str(weights)!r})).build()\n"
        "for encoder in (random_encoder(0), loaded):\n"
        "    fn, name = inference_encoder(encoder)\n"
        "    assert name == 'onednn-frozen', name\n"
        "    fn(torch.zeros(2, 60, 60, 3, dtype=torch.uint8))\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'torchvision' or m.startswith('torch._dynamo')))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "[]"
