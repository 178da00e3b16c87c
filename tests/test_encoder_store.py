"""A frozen encoder is stored once by content and referenced from each checkpoint by hash."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open

from pih.cli import main
from pih.errors import PihError
from pih.policies.encoder_store import EncoderRef
from pih.policies.policy import Policy
from pih.train import TrainConfig, train

FAST = dict(epochs=2, batch_size=64, patience=50, encoder_weights="random")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def shared(real_demos: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two controllers trained into one study-like folder that shares one encoder store."""
    root = tmp_path_factory.mktemp("study")
    runs = {"resnet": train(TrainConfig(data=real_demos, controller="resnet", out=root / "runs" / "resnet",
                                        encoder_store=root / "encoders", **FAST), progress=False)}
    flags = ["--epochs", "2", "--batch-size", "64", "--encoder-weights", "random", "--quiet"]
    assert main(["train", "--data", str(real_demos), "--controller", "resnet+ft", "--out", str(root / "runs" / "resnet+ft"),
                 "--encoder-store", str(root / "encoders"), *flags]) == 0
    return {"root": root, **runs, "resnet+ft": root / "runs" / "resnet+ft"}


def _obs(n: int = 4) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"image": rng.integers(0, 256, (n, 60, 60, 3), dtype=np.uint8),
            "ft": rng.normal(size=(n, 6)).astype(np.float32), "ee": rng.normal(0, 0.01, (n, 3)).astype(np.float32)}


def _keys(path: Path) -> list[str]:
    with safe_open(str(path), framework="pt") as f:
        return list(f.keys())


def test_two_checkpoints_share_one_encoder_file(shared: dict[str, Path]) -> None:
    files = list((shared["root"] / "encoders").iterdir())
    assert len(files) == 1 and files[0].suffix == ".safetensors"
    refs = [json.loads((shared[n] / "config.json").read_text())["encoder"] for n in ("resnet", "resnet+ft")]
    assert refs[0]["sha256"] == refs[1]["sha256"] == files[0].stem
    assert refs[0]["store"] == "../../encoders"
    for name in ("resnet", "resnet+ft"):
        keys = _keys(shared[name] / "model.safetensors")
        assert keys and not any(k.startswith("encoder.") for k in keys), "the encoder is not copied into the run"
        assert (shared[name] / "model.safetensors").stat().st_size < 2_000_000
    encoder_keys = _keys(files[0])
    assert "trunk.conv1.weight" in encoder_keys
    # the same encoder weights under both controllers, restored from the one file
    a, b = (Policy.load(shared[n]).module.encoder.state_dict() for n in ("resnet", "resnet+ft"))
    assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)


def test_a_plain_run_keeps_its_encoder_in_its_own_folder(real_demos: Path, tmp_path: Path) -> None:
    run = train(TrainConfig(data=real_demos, controller="resnet", out=tmp_path / "run", **FAST), progress=False)
    ref = json.loads((run / "config.json").read_text())["encoder"]
    assert ref["store"] == "." and (run / ref["file"]).is_file()
    moved = tmp_path / "elsewhere" / "run"
    shutil.move(str(run), str(moved))
    assert Policy.load(moved).select_actions(_obs()).shape == (4, 3)


def test_a_checkpoint_copied_alone_names_the_file_it_misses_and_loads_with_it(
        shared: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(shared["resnet+ft"], copy)
    ref = json.loads((copy / "config.json").read_text())["encoder"]
    with pytest.raises(PihError, match=ref["file"]):
        Policy.load(copy)
    code = main(["eval", "--checkpoint", str(copy), "--episodes", "1", "--no-progress", "--json", str(tmp_path / "e.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and ref["file"] in err[0]
    assert not (tmp_path / "e.json").exists()
    shutil.copy(shared["root"] / "encoders" / ref["file"], copy / ref["file"])
    want = Policy.load(shared["resnet+ft"]).select_actions(_obs())
    np.testing.assert_array_equal(Policy.load(copy).select_actions(_obs()), want)


def test_an_altered_encoder_file_is_refused(shared: dict[str, Path], tmp_path: Path) -> None:
    root = tmp_path / "study"
    shutil.copytree(shared["root"], root)
    (encoder,) = (root / "encoders").iterdir()
    data = bytearray(encoder.read_bytes())
    data[-1] ^= 0x01  # one bit of the last weight
    encoder.write_bytes(bytes(data))
    with pytest.raises(PihError, match="altered"):
        Policy.load(root / "runs" / "resnet")


@pytest.mark.parametrize("sha", ["ab" * 31 + "a", "ab" * 32 + "a", "g" * 64, "../" + "a" * 61, None, int("1" * 64)])
def test_an_encoder_reference_that_is_not_a_hex_sha256_is_refused_naming_it(sha: str | int | None) -> None:
    """config.json's encoder ``sha256`` names the store's file, so it must be a string of 64 hex digits: a
    truncated, overlong, non-hex or path-like value, none, or a 64-digit number is a PihError that quotes it,
    before any file is looked for. Catches the length check (63, 65 digits), the hex check (``g``, ``../``) or
    the type check (a number that reads as 64 digits) dropped."""
    with pytest.raises(PihError, match="not a hex SHA-256") as caught:
        EncoderRef.from_dict({"file": f"{sha}.safetensors", "sha256": sha, "store": "."})
    assert repr(sha) in str(caught.value)


@pytest.mark.parametrize("store", [None, "", 3])
def test_an_encoder_reference_whose_store_is_not_a_path_is_refused_naming_it(store: object) -> None:
    """The ``store`` folder must be a non-empty path string; ``null`` is not the folder ``None``."""
    with pytest.raises(PihError, match="not a folder path") as caught:
        EncoderRef.from_dict({"sha256": "ab" * 32, "store": store})
    assert repr(store) in str(caught.value)
    assert EncoderRef.from_dict({"sha256": "ab" * 32}).store == "."  # absent: the run folder itself


def test_export_writes_one_self_contained_onnx_file(shared: dict[str, Path], tmp_path: Path) -> None:
    import onnxruntime as ort

    root = tmp_path / "study"
    shutil.copytree(shared["root"], root)
    onnx = tmp_path / "policy.onnx"
    assert main(["export", "--checkpoint", str(root / "runs" / "resnet+ft"), "--out", str(onnx)]) == 0
    want = Policy.load(root / "runs" / "resnet+ft").select_actions(_obs())
    shutil.rmtree(root)  # nothing but the .onnx file is needed now
    session = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    got = session.run(None, {n: _obs()[n] for n in names})[0]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-7)
