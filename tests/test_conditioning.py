"""F/T input conditioning: an unseen force saturates at the training range instead of extrapolating."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pih.cli import main
from pih.data.demos import load_split
from pih.errors import PihError
from pih.policies.controllers import build_net
from pih.policies.policy import Policy
from pih.policies.registry import get_controller
from pih.train import TrainConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def train_split(real_demos: Path) -> dict[str, torch.Tensor]:
    split = load_split(real_demos, "train", ["ft", "ee", "actions"])
    return {k: torch.from_numpy(v) for k, v in split.arrays.items()}


def _nets(train_split: dict[str, torch.Tensor], controller: str = "resnet+ft-feat"):
    stats = {"ft": train_split["ft"], "ee": train_split["ee"], "action": train_split["actions"],
             "image": torch.randn(len(train_split["ft"]), 512, generator=torch.Generator().manual_seed(0)).relu()}
    nets = []
    for conditioning in ("none", "clip"):
        net = build_net(get_controller(controller), seed=0, input_conditioning=conditioning)
        net.fit_normalizers(stats)
        nets.append(net.eval())
    return nets, stats


@pytest.mark.parametrize("controller", ["resnet+ft-feat", "resnet+ee+ft"])
def test_clip_is_the_identity_on_the_training_inputs(train_split, controller: str) -> None:
    (plain, clipped), stats = _nets(train_split, controller)
    with torch.no_grad():
        a = plain(stats["image"], stats["ft"], stats["ee"])
        b = clipped(stats["image"], stats["ft"], stats["ee"])
    assert torch.equal(a, b), "inside the training range the controller sees exactly its inputs"


def test_an_unseen_force_saturates_at_the_most_extreme_training_reading(train_split) -> None:
    (plain, clipped), stats = _nets(train_split)
    feat, ee = stats["image"][:1], stats["ee"][:1]
    ft = stats["ft"][:1].clone()
    lowest = float(stats["ft"][:, 2].min())
    outputs = {}
    for fz in (lowest, -20.0, -50.0):
        ft[0, 2] = fz
        with torch.no_grad():
            outputs[fz] = (plain(feat, ft, ee), clipped(feat, ft, ee))
    assert torch.equal(outputs[-20.0][1], outputs[lowest][1]) and torch.equal(outputs[-50.0][1], outputs[lowest][1])
    assert not torch.allclose(outputs[-50.0][0], outputs[lowest][0]), "without it the network extrapolates"


def test_every_input_saturates_at_its_own_training_range_on_both_sides(train_split) -> None:
    """Per dimension (README): each F/T and tip value far beyond its own train-split min or max
    reads as that dimension's extreme, not as another dimension's bound."""
    (_, clipped), stats = _nets(train_split, "resnet+ee+ft")
    feat, base = stats["image"][:1], {"ft": stats["ft"][:1], "ee": stats["ee"][:1]}
    for key, far in (("ft", 1000.0), ("ee", 10.0)):
        for d in range(base[key].shape[1]):
            for extreme, beyond in ((stats[key][:, d].min(), -far), (stats[key][:, d].max(), far)):
                outputs = []
                for value in (float(extreme), beyond):
                    x = {k: v.clone() for k, v in base.items()}
                    x[key][0, d] = value
                    with torch.no_grad():
                        outputs.append(clipped(feat, x["ft"], x["ee"]))
                assert torch.equal(outputs[0], outputs[1]), (key, d, beyond)


def test_the_option_round_trips_through_the_checkpoint_and_the_onnx_export(real_demos: Path, tmp_path: Path) -> None:
    import onnxruntime as ort

    run = tmp_path / "run"
    flags = ["--epochs", "2", "--batch-size", "64", "--encoder-weights", "random", "--quiet"]
    assert main(["train", "--data", str(real_demos), "--controller", "resnet+ft", "--out", str(run),
                 "--input-conditioning", "clip", *flags]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["architecture"]["input_conditioning"] == "clip"
    assert config["train_config"]["input_conditioning"] == "clip"
    policy = Policy.load(run)
    assert policy.module.net.clips is not None
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (1, 60, 60, 3), dtype=np.uint8)
    obs = {"image": np.repeat(image, 3, axis=0), "ee": np.zeros((3, 3), np.float32),
           "ft": np.array([[0, 0, -2.5, 0, 0, 0], [0, 0, -50, 0, 0, 0], [0, 0, -500, 0, 0, 0]], np.float32)}
    got = policy.select_actions(obs)
    # both beyond the range: one reading, so one action (each alone: within a batch, identical
    # rows may be summed in other orders by the CPU's matrix kernels, as AVX2's MKL does)
    alone = [policy.select_actions({k: v[i:i + 1] for k, v in obs.items()})[0] for i in range(3)]
    np.testing.assert_array_equal(alone[1], alone[2])
    assert not np.array_equal(alone[0], alone[1])  # within the range: the reading counts
    onnx = tmp_path / "policy.onnx"
    assert main(["export", "--checkpoint", str(run), "--out", str(onnx)]) == 0
    session = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    out = session.run(None, {i.name: obs[i.name] for i in session.get_inputs()})[0]
    np.testing.assert_allclose(out, got, rtol=1e-4, atol=1e-7)


def test_the_default_keeps_the_papers_recipe_and_its_configs(real_demos: Path, tmp_path: Path) -> None:
    from pih.train import train

    run = train(TrainConfig(data=real_demos, controller="resnet+ft", out=tmp_path / "run", epochs=1, batch_size=64,
                            encoder_weights="random"), progress=False)
    config = json.loads((run / "config.json").read_text())
    assert "input_conditioning" not in config["train_config"] and "input_conditioning" not in config["architecture"]
    assert Policy.load(run).module.net.clips is None
    with pytest.raises(PihError, match="input conditioning"):
        TrainConfig(data=real_demos, controller="resnet+ft", out=tmp_path / "x", input_conditioning="tanh")


@pytest.mark.parametrize("command", ["train", "dagger"])
def test_clip_for_a_controller_without_ft_or_ee_is_one_line_and_writes_nothing(
        command: str, real_demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Vision only reads no input to clamp, so the option would train the same network: refused in
    one line with exit status 2 (README: an option that does nothing is an error), nothing written."""
    out = tmp_path / "run"
    code = main([command, "--data", str(real_demos), "--controller", "resnet", "--out", str(out),
                 "--input-conditioning", "clip", "--encoder-weights", "random", "--epochs", "1", "--quiet",
                 *(["--rounds", "1", "--episodes", "1", "--workers", "1"] if command == "dagger" else [])])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "resnet reads neither" in err[0], err
    assert not out.exists()
