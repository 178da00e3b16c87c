"""ImageNet-encoder confounder rows from a weights file given to ``pih reproduce --imagenet-weights``.

ImageNet weights cannot be downloaded here, so the test writes a ResNet18 state dict in
torchvision's layout (``conv1.weight`` ... ``fc.bias``, a ``.pth`` file) with weights of its own.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from pih.cli import main
from pih.policies.encoders import file_sha256
from pih.study.pipeline import Options, reproduce
from pih.study.presets import PRESETS

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torchvision

    torch.manual_seed(7)
    path = tmp_path_factory.mktemp("hub") / "resnet18-f37072fd.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    return path


@pytest.fixture(scope="module")
def study(weights: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    settings = dataclasses.replace(PRESETS["smoke"], confounders=True, confounder_encoders=(),
                                   imagenet_sha256=file_sha256(weights))
    root = tmp_path_factory.mktemp("imagenet-study")
    reproduce(settings, Options(root=root, workers=2, selection=("1.1",), progress=False, imagenet_weights=weights))
    return root, json.loads((root / "results.json").read_text())


def test_a_given_imagenet_file_adds_rows_that_use_exactly_its_weights(study: tuple[Path, dict], weights: Path) -> None:
    root, results = study
    rows = {(n["network_id"], n["variant"]) for n in results["networks"]}
    assert {("1.1", ""), ("1.1", "enc-imagenet")} <= rows
    copy = root / "encoders" / f"imagenet-{file_sha256(weights)[:16]}.pth"
    assert copy.read_bytes() == weights.read_bytes(), "the study keeps its own copy of the weights"
    net = next(n for n in results["networks"] if n["variant"] == "enc-imagenet")
    config = json.loads((root / net["run"] / "config.json").read_text())
    assert config["encoder"]["weights_id"] == f"file-{file_sha256(weights)[:16]}"
    from pih.policies.policy import Policy

    conv1 = Policy.load(root / net["run"]).module.encoder.state_dict()["trunk.conv1.weight"]
    assert torch.equal(conv1, torch.load(weights, weights_only=True)["conv1.weight"])
    plain = next(n for n in results["networks"] if n["network_id"] == "1.1" and n["variant"] == "")
    other = Policy.load(root / plain["run"]).module.encoder.state_dict()["trunk.conv1.weight"]
    assert not torch.equal(conv1, other), "the study's own rows keep the study's encoder"
    table = (root / "table.md").read_text()
    assert "encoder: ImageNet" in table


@pytest.mark.parametrize("case", ["no confounders", "missing", "not resnet"])
def test_bad_imagenet_weights_are_one_line_and_exit_status_2(case: str, weights: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    preset, path = "thorough", weights
    if case == "no confounders":
        preset = "paper"
    elif case == "missing":
        path = tmp_path / "nope.pth"
    else:
        path = tmp_path / "other.pth"
        torch.save({"weight": torch.zeros(3)}, path)
    out = tmp_path / "out"
    code = main(["reproduce", "--preset", preset, "--out", str(out), "--imagenet-weights", str(path), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "imagenet" in err[0].lower(), err
    assert not out.exists()
