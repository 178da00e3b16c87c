"""Training: artefacts, round trip, determinism, resume, errors, the CLI and the fine-tuning path."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import pih.train as train_mod
from pih.cli import main
from pih.data.demos import load_split
from pih.errors import PihError
from pih.policies.losses import per_sample_loss, rollout, windows
from pih.policies.policy import Policy
from pih.train import TrainConfig, train
from figure_check import assert_figure

FAST = dict(epochs=4, batch_size=32, patience=50, encoder_weights="random")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demos(real_demos: Path) -> Path:
    """The session's real expert demonstrations (tests/conftest.py)."""
    return real_demos


@pytest.fixture(scope="module")
def eef(demos: Path) -> Path:
    return train(TrainConfig(data=demos, controller="eef", out=demos.parent / "eef", **{**FAST, "epochs": 20}), progress=False)


def _cfg(demos: Path, out: Path, controller: str = "resnet+ee+ft-feat", **kw) -> TrainConfig:
    return TrainConfig(data=demos, controller=controller, out=out, **{**FAST, **kw})


def _weights(run: Path) -> dict[str, torch.Tensor]:
    """Every tensor of the loaded controller (a frozen encoder comes from the encoder store)."""
    return Policy.load(run).module.state_dict()


def _metrics(run: Path) -> list[dict[str, str]]:
    """The rows of a run's metrics.csv, one per epoch."""
    with open(run / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_run_folder_holds_the_documented_artefacts(demos: Path, eef: Path, tmp_path: Path) -> None:
    run = train(_cfg(demos, tmp_path / "run", horizon=2, eef=eef), progress=False)
    config = json.loads((run / "config.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    assert config["controller"]["name"] == "resnet+ee+ft-feat" and config["controller"]["goal_independent"] is False
    assert config["train_config"]["horizon"] == 2 and config["eef"]["controller"] == "eef"
    assert config["dataset"]["fingerprint"] and config["provenance"]["torch_version"]
    rows = _metrics(run)
    assert [int(r["epoch"]) for r in rows] == list(range(1, summary["epochs_run"] + 1))
    assert summary["valid_loss"] == pytest.approx(min(float(r["valid_loss"]) for r in rows), rel=1e-6)
    assert summary["best_epoch"] == 1 + int(np.argmin([float(r["valid_loss"]) for r in rows]))
    assert summary["test_loss"] > 0 and summary["samples"]["train"] > 0
    assert_figure(run / "loss_curve.png", (600, 400))
    assert not (run / "state.safetensors").exists()
    assert not [p for p in run.iterdir() if p.name.startswith(".tmp")]


def test_one_step_selection_keeps_the_epoch_with_the_best_one_step_valid_loss(demos: Path, eef: Path,
                                                                              tmp_path: Path) -> None:
    runs = {sel: train(_cfg(demos, tmp_path / sel, horizon=3, eef=eef, epochs=8, select=sel), progress=False)
            for sel in ("horizon", "one_step")}
    for sel, run in runs.items():
        summary = json.loads((run / "summary.json").read_text())
        rows = _metrics(run)
        column = "valid_loss_1step" if sel == "one_step" else "valid_loss"
        scores = [float(r[column]) for r in rows]
        assert summary["select"] == sel and summary["best_epoch"] == 1 + int(np.argmin(scores))
        assert summary["valid_loss"] == pytest.approx(min(scores), rel=1e-6)
        assert all(float(r["valid_loss_1step"]) != float(r["valid_loss"]) for r in rows)  # K = 3: two losses
    with pytest.raises(PihError, match="select must be one of horizon, one_step"):
        _cfg(demos, tmp_path / "bad", select="best")


def test_saved_policy_reproduces_the_training_loss_from_raw_observations(demos: Path, eef: Path, tmp_path: Path) -> None:
    run = train(_cfg(demos, tmp_path / "run", horizon=2, eef=eef), progress=False)
    policy = Policy.load(run)
    test = load_split(demos, "test", ["image", "ft", "ee", "actions"])
    actions = policy.select_actions({k: test[k] for k in ("image", "ft", "ee")})
    assert actions.shape == (len(test), 3) and actions.dtype == np.float32
    index, mask = windows(torch.from_numpy(np.diff(test.starts)), 2)
    eef_net = Policy.load(eef).module.net
    with torch.no_grad():
        seq = rollout(torch.from_numpy(actions), torch.from_numpy(test["ee"]), 2, lambda e: eef_net(None, None, e))
        loss = per_sample_loss(seq, torch.from_numpy(test["actions"])[index], mask).mean()
    summary = json.loads((run / "summary.json").read_text())
    assert float(loss) == pytest.approx(summary["test_loss"], rel=1e-4)
    one = policy.select_action({k: test[k][3] for k in ("image", "ft", "ee")})
    assert one.shape == (3,) and one.dtype == np.float32
    np.testing.assert_allclose(one, actions[3], rtol=1e-4, atol=1e-8)
    again = Policy.load(run).select_actions({k: test[k] for k in ("image", "ft", "ee")})
    np.testing.assert_array_equal(again, actions)
    assert policy.spec.goal_independent is False
    assert policy.env_config == json.loads((run / "config.json").read_text())["env_config"]


def test_tiny_batch_overfits(demos: Path) -> None:
    from pih.policies.controllers import build_net
    from pih.policies.registry import get_controller

    split = load_split(demos, "train", ["ft", "ee", "actions"])
    rows = slice(0, 24)
    g = torch.Generator().manual_seed(0)
    data = train_mod.SplitTensors(torch.randn(24, 512, generator=g), torch.from_numpy(split["ft"][rows]),
                                  torch.from_numpy(split["ee"][rows]), torch.from_numpy(split["actions"][rows]),
                                  *windows(torch.tensor([24]), 1))
    net = build_net(get_controller("resnet+ee+ft-feat"), seed=0)
    net.fit_normalizers({"image": data.x, "ft": data.ft, "ee": data.ee, "action": data.actions})
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
    cfg = TrainConfig(data=demos, controller="resnet+ee+ft-feat", out=Path("unused"), batch_size=24)
    first = train_mod.evaluate(net, data, 1, None)
    for _ in range(300):
        train_mod.train_epoch(net, optimizer, data, cfg, None, torch.Generator().manual_seed(0))
    assert train_mod.evaluate(net, data, 1, None) < 1e-3 * first


def test_validation_losses_are_the_mean_per_sample_losses_of_every_row(demos: Path, eef: Path) -> None:
    """The K-step and 1-step valid losses come from one forward pass per batch: each is the mean
    over every row of the split of its own window's loss, whatever the batch size."""
    from pih.policies.controllers import build_net
    from pih.policies.losses import predicted_window
    from pih.policies.registry import get_controller

    split = load_split(demos, "valid", ["ft", "ee", "actions"])
    n = len(split["actions"])
    g = torch.Generator().manual_seed(1)
    lengths = torch.from_numpy(np.diff(split.starts))
    data = train_mod.SplitTensors(torch.randn(n, 512, generator=g), torch.from_numpy(split["ft"]),
                                  torch.from_numpy(split["ee"]), torch.from_numpy(split["actions"]),
                                  *windows(lengths, 3))
    net = build_net(get_controller("resnet+ee+ft-feat"), seed=0)
    net.fit_normalizers({"image": data.x, "ft": data.ft, "ee": data.ee, "action": data.actions})
    rollout = train_mod.as_rollout_model(Policy.load(eef).module.net)
    with torch.no_grad():
        prediction = net(data.x, data.ft, data.ee)
        want = [float(per_sample_loss(predicted_window(prediction, data.ee, k, rollout if k > 1 else None),
                                      data.actions[data.index[:, :k]], data.mask[:, :k]).mean()) for k in (3, 1)]
    for batch in (7, n):
        got = train_mod.evaluate_windows(net, data, 3, rollout, batch=batch)
        assert got == pytest.approx(tuple(want), rel=1e-5)
    assert train_mod.evaluate(net, data, 1, None, batch=7) == pytest.approx(want[1], rel=1e-5)
    assert want[0] != pytest.approx(want[1], rel=1e-3), "the two windows differ"


@pytest.mark.parametrize("name, horizon, conditioning",
                         [("resnet+ee+ft-feat", 1, "none"), ("resnet+ft", 3, "clip"), ("resnet+ee", 2, "none")])
def test_a_split_with_its_normalised_inputs_trains_the_raw_splits_bits(demos: Path, eef: Path, name: str,
                                                                        horizon: int, conditioning: str) -> None:
    """A cached-feature run normalises each split once (:func:`with_net_inputs`); two epochs on
    those rows give the weights and the losses of two epochs on the raw rows, bit for bit, with
    the EEf rollout starting from the raw ee (``resnet+ft`` normalises no ee, ``resnet+ee`` does).
    The statistics come from half the rows, so the other half reaches the clip's clamps."""
    import copy

    from pih.policies.controllers import build_net
    from pih.policies.registry import get_controller

    split = load_split(demos, "train", ["ft", "ee", "actions"])
    n = len(split["actions"])
    g = torch.Generator().manual_seed(2)
    data = train_mod.SplitTensors(torch.randn(n, 512, generator=g), torch.from_numpy(split["ft"]),
                                  torch.from_numpy(split["ee"]), torch.from_numpy(split["actions"]),
                                  *windows(torch.from_numpy(np.diff(split.starts)), horizon))
    net = build_net(get_controller(name), seed=0, input_conditioning=conditioning)
    half = slice(0, n // 2)
    net.fit_normalizers({"image": data.x[half], "ft": data.ft[half], "ee": data.ee[half],
                         "action": data.actions[half]})
    same = copy.deepcopy(net)
    normalised = train_mod.with_net_inputs(data, same)
    image, ft, ee = normalised.net_inputs
    with torch.no_grad():
        assert normalised.x is None and torch.equal(image, net.norms["image"](data.x))
    assert torch.equal(normalised.ee, data.ee), "the rollout's raw ee stays"
    assert (ee is None) == ("ee" not in get_controller(name).keys)
    if conditioning == "clip":
        with torch.no_grad():
            assert not torch.equal(ft, net.norms["ft"](data.ft)), "some rows reach the clamps"
    rollout = train_mod.as_rollout_model(Policy.load(eef).module.net) if horizon > 1 else None
    cfg = TrainConfig(data=demos, controller=name, out=Path("unused"), batch_size=64, horizon=horizon)
    optimizers = [torch.optim.Adam(m.parameters(), lr=1e-3, fused=True) for m in (net, same)]
    for _ in range(2):
        for model, optimizer, split_ in ((net, optimizers[0], data), (same, optimizers[1], normalised)):
            train_mod.train_epoch(model, optimizer, split_, cfg, rollout, torch.Generator().manual_seed(0))
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), same.state_dict().values()))
    assert train_mod.evaluate_windows(net, data, horizon, rollout, batch=100) == \
        train_mod.evaluate_windows(same, normalised, horizon, rollout, batch=100)


def test_same_seed_same_weights_other_seed_other_weights(demos: Path, tmp_path: Path) -> None:
    a = _weights(train(_cfg(demos, tmp_path / "a", "resnet+ft"), progress=False))
    b = _weights(train(_cfg(demos, tmp_path / "b", "resnet+ft"), progress=False))
    c = _weights(train(_cfg(demos, tmp_path / "c", "resnet+ft", seed=1), progress=False))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["net.head.0.weight"], c["net.head.0.weight"])


def test_resume_after_an_interruption_equals_an_uninterrupted_run(demos: Path, eef: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = _cfg(demos, tmp_path / "full", horizon=2, eef=eef, epochs=5)
    full = _weights(train(cfg, progress=False))
    checkpoint = train_mod._checkpoint_epoch
    done = []

    def interrupt_after_two(*args):
        checkpoint(*args)
        done.append(1)
        if len(done) == 2:
            raise KeyboardInterrupt("after epoch 2")

    monkeypatch.setattr(train_mod, "_checkpoint_epoch", interrupt_after_two)
    cut = dataclasses.replace(cfg, out=tmp_path / "cut")
    with pytest.raises(KeyboardInterrupt, match="after epoch 2"):
        train(cut, progress=False)
    monkeypatch.setattr(train_mod, "_checkpoint_epoch", checkpoint)
    assert (cut.out / "state.safetensors").exists() and not (cut.out / "model.safetensors").exists()
    with pytest.raises(PihError, match="--resume"):
        train(cut, progress=False)
    resumed = _weights(train(dataclasses.replace(cut, resume=True), progress=False))
    assert all(torch.equal(full[k], resumed[k]) for k in full)
    rows = (cut.out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 5
    assert train(dataclasses.replace(cut, resume=True), progress=False) == cut.out  # finished: left as it is


def test_a_resumed_run_normalises_with_the_statistics_of_its_state(demos: Path, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """The normaliser buffers a resume loads (here made to differ from a fresh fit, as after a
    rebuilt feature cache) are the ones the run trains and is scored under: the summary's test loss
    is the saved network's own on the raw test rows."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from pih.data import features
    from pih.policies.registry import get_controller

    cfg = _cfg(demos, tmp_path / "cut", "resnet+ee", epochs=3)
    checkpoint = train_mod._checkpoint_epoch

    def interrupt(*args):
        checkpoint(*args)
        raise KeyboardInterrupt("after epoch 1")
    monkeypatch.setattr(train_mod, "_checkpoint_epoch", interrupt)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, progress=False)
    monkeypatch.setattr(train_mod, "_checkpoint_epoch", checkpoint)
    state = cfg.out / "state.safetensors"
    tensors = load_file(str(state))
    for prefix in ("model/", "best/"):
        tensors[f"{prefix}norms.image.std"] = tensors[f"{prefix}norms.image.std"] * 1.5
        tensors[f"{prefix}norms.ee.mean"] = tensors[f"{prefix}norms.ee.mean"] + 0.01
    with safe_open(str(state), framework="pt") as f:
        meta = f.metadata()
    save_file(tensors, str(state), metadata=meta)
    run = train(dataclasses.replace(cfg, resume=True), progress=False)
    policy = Policy.load(run)
    net = policy.module.net
    torch.testing.assert_close(net.norms["image"].std, tensors["best/norms.image.std"], rtol=0, atol=0)
    spec = get_controller("resnet+ee")
    dataset = features.read_dataset(demos, train_mod.array_keys(spec, cfg))
    weights = train_mod.run_encoder_weights(cfg.encoder_weights, dataset.env_config, progress=False)
    data = train_mod.load_data(cfg, spec, dataset, weights, None, features.dataset_fingerprint(demos), False)
    summary = json.loads((run / "summary.json").read_text())
    assert train_mod.evaluate(net, data.splits["test"], 1, None) == pytest.approx(summary["test_loss"], rel=1e-6)


def test_resume_with_other_settings_is_refused(demos: Path, tmp_path: Path) -> None:
    run = train(_cfg(demos, tmp_path / "run", "eef", epochs=1), progress=False)
    with pytest.raises(PihError, match="other settings.*lr"):
        train(_cfg(demos, run, "eef", epochs=1, lr=0.5, resume=True), progress=False)


def test_resume_with_the_same_weights_file_by_another_path_is_accepted(demos: Path, tmp_path: Path) -> None:
    """`--encoder-weights FILE` named another way (absolute against relative, another cwd) is the same
    encoder (its weights_id is the file's hash): a resume is not refused for the spelling, as it is
    not for --data (catches the path string compared on resume)."""
    from safetensors.torch import save_file

    from pih.policies.pretrain import encoder_state, make_model

    torch.manual_seed(0)
    weights = tmp_path / "w.safetensors"
    save_file(encoder_state(make_model()), str(weights))
    (tmp_path / "sub").mkdir()
    run = train(_cfg(demos, tmp_path / "run", "resnet+ft", epochs=1, encoder_weights=str(weights)), progress=False)
    same_file = str(tmp_path / "sub" / ".." / "w.safetensors")
    assert train(_cfg(demos, run, "resnet+ft", epochs=1, encoder_weights=same_file, resume=True), progress=False) == run


def test_the_same_run_in_another_folder_writes_the_same_weight_file(demos: Path, eef: Path, tmp_path: Path) -> None:
    """A K = 2 run whose EEf and weights file are copies in its own folder (a study's layout) writes
    the bytes it writes in another folder: model_metadata keeps no path (catches one kept)."""
    from safetensors.torch import save_file

    from pih.policies.pretrain import encoder_state, make_model

    torch.manual_seed(0)
    save_file(encoder_state(make_model()), str(tmp_path / "w.safetensors"))
    files = []
    for folder in (tmp_path / "a", tmp_path / "b"):
        shutil.copytree(eef, folder / "eef")
        shutil.copyfile(tmp_path / "w.safetensors", folder / "w.safetensors")
        run = train(_cfg(demos, folder / "run", "resnet+ft", epochs=1, horizon=2, eef=folder / "eef",
                         encoder_weights=str(folder / "w.safetensors")), progress=False)
        files.append((run / "model.safetensors").read_bytes())
    assert files[0] == files[1]
    from safetensors import safe_open

    with safe_open(str(run / "model.safetensors"), framework="pt") as f:
        recorded = json.loads(f.metadata()["pih"])["train_config"]
    header = json.loads((run / "config.json").read_text())
    assert recorded["eef"] == header["eef"]["model_sha256"]  # what the inputs held, not where they lay
    assert recorded["encoder_weights"] == header["encoder"]["weights_id"] and recorded["encoder_weights"].startswith("file-")


def test_existing_output_is_refused_unless_forced(demos: Path, tmp_path: Path) -> None:
    run = train(_cfg(demos, tmp_path / "run", "eef", epochs=1), progress=False)
    with pytest.raises(PihError, match="already exists.*--resume.*--force"):
        train(_cfg(demos, run, "eef", epochs=1), progress=False)
    (run / "marker").write_text("old")
    train(_cfg(demos, run, "eef", epochs=2, force=True), progress=False)
    assert not (run / "marker").exists() and json.loads((run / "summary.json").read_text())["epochs_run"] == 2
    other = tmp_path / "not-a-run"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    with pytest.raises(PihError, match="not a pih run folder"):
        train(_cfg(demos, other, "eef", epochs=1, force=True), progress=False)
    assert (other / "precious.txt").exists()


@pytest.mark.parametrize("flags", [[], ["--force"], ["--resume"]], ids=["plain", "force", "resume"])
def test_a_second_train_on_a_run_being_written_is_refused_and_leaves_it_intact(
        demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
        flags: list[str]) -> None:
    """While one run writes its folder (here caught between writing its checkpoint and renaming it
    in place), a second pih train on that --out, with or without --force or --resume, is one line
    and exit status 2 that deletes nothing; the first then finishes as a whole run."""
    import threading

    from safetensors.torch import save

    from background import in_background
    from pih.io import atomic_path

    out, writing, go = tmp_path / "run", threading.Event(), threading.Event()

    def paused(target: Path, tensors: dict, metadata: dict | None = None) -> None:
        """pih.io.write_safetensors, paused once between the temporary checkpoint and its rename."""
        with atomic_path(target) as tmp:
            tmp.write_bytes(save(tensors, metadata=metadata))
            if Path(target).name == "state.safetensors" and not writing.is_set():
                writing.set()
                go.wait(60)

    monkeypatch.setattr(train_mod, "write_safetensors", paused)
    with in_background(lambda: train(_cfg(demos, out, "eef", epochs=2), progress=False), go):
        assert writing.wait(60), "the first run never wrote its checkpoint"
        before = sorted(p.name for p in out.iterdir())
        capsys.readouterr()
        assert main(["train", "--data", str(demos), "--controller", "eef", "--out", str(out), "--epochs", "1",
                     "--encoder-weights", "random", *flags]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "another pih train is writing" in err, err
        assert sorted(p.name for p in out.iterdir()) == before, "the refused run deleted a file of the first"
    assert json.loads((out / "summary.json").read_text())["epochs_run"] == 2
    assert Policy.load(out).spec.name == "eef" and not list(out.glob(".tmp-*"))


def test_a_run_refused_before_it_writes_leaves_no_folder(tmp_path: Path) -> None:
    """A run whose inputs are refused creates no --out folder (nor the folders above it)."""
    with pytest.raises(PihError, match="does not exist"):
        train(_cfg(tmp_path / "missing.hdf5", tmp_path / "a" / "b" / "run", "eef"), progress=False)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("bad, message", [
    ({"data": "missing.hdf5"}, "does not exist"), ({"horizon": 2}, "needs the EEf model"),
    ({"controller": "resnet+ft", "encoder_weights": "missing.safetensors"}, "no such file"),
], ids=["data", "eef", "weights"])
def test_a_forced_run_that_is_refused_keeps_the_run_it_would_replace(demos: Path, tmp_path: Path, bad: dict,
                                                                     message: str) -> None:
    """--force replaces a run by a new one; a one-line refusal of the new one's inputs (a missing
    file, --horizon 2 without --eef) replaces it by nothing: the old run stays as it was."""
    run = train(_cfg(demos, tmp_path / "run", "eef", epochs=1), progress=False)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    given = {"controller": "eef", **bad}
    data = tmp_path / given.pop("data") if "data" in given else demos
    if "encoder_weights" in given:
        given["encoder_weights"] = str(tmp_path / given["encoder_weights"])
    with pytest.raises(PihError, match=message):
        train(_cfg(data, run, epochs=1, force=True, **given), progress=False)
    assert run.is_dir() and {p.name: p.read_bytes() for p in run.iterdir()} == before


def test_clear_errors(demos: Path, tmp_path: Path) -> None:
    with pytest.raises(PihError, match="unknown controller 'resnet\\+foo'; choose one of: resnet, "):
        train(_cfg(demos, tmp_path / "a", "resnet+foo"), progress=False)
    with pytest.raises(PihError, match="needs the EEf model"):
        train(_cfg(demos, tmp_path / "b", horizon=3), progress=False)
    no_ft = tmp_path / "no_ft.hdf5"
    shutil.copyfile(demos, no_ft)
    with h5py.File(no_ft, "r+") as f:
        for name in f["data"]:
            del f["data"][name]["obs/ft"]
    with pytest.raises(PihError, match="obs/ft"):
        train(_cfg(no_ft, tmp_path / "c", "resnet+ft"), progress=False)
    with pytest.raises(PihError, match="nowhere does not exist"):
        train(_cfg(demos, tmp_path / "d", horizon=2, eef=tmp_path / "nowhere"), progress=False)
    with pytest.raises(PihError, match="horizon must be >= 1"):
        _cfg(demos, tmp_path / "e", horizon=0)


def test_eef_must_be_an_ee_only_controller(demos: Path, tmp_path: Path) -> None:
    other = train(_cfg(demos, tmp_path / "ft", "resnet+ft", epochs=1), progress=False)
    with pytest.raises(PihError, match="must read ee only"):
        train(_cfg(demos, tmp_path / "run", horizon=2, eef=other), progress=False)


def test_fast_actions_equal_select_actions_and_repeat_bit_for_bit() -> None:
    """The frozen-encoder path evaluation acts through: select_actions' (B, 3) float32 to ~1e-6, deterministic."""
    from pih.policies.policy import build_module
    from pih.policies.registry import get_controller

    torch.manual_seed(0)
    spec = get_controller("resnet+ee+ft-feat")
    policy = Policy(build_module(spec, 64), spec, {"env_config": {}}, Path("constructed"))
    rng = np.random.default_rng(0)
    obs = {"image": rng.integers(0, 256, (5, 60, 60, 3), dtype=np.uint8),
           "ft": rng.normal(size=(5, 6)).astype(np.float32), "ee": rng.normal(size=(5, 3)).astype(np.float32)}
    want, act = policy.select_actions(obs), policy.fast_actions()
    got = act(obs)
    assert got.shape == want.shape == (5, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * float(np.abs(want).max()))
    np.testing.assert_array_equal(act(obs), got)


def test_policy_load_errors(tmp_path: Path) -> None:
    with pytest.raises(PihError, match="does not exist"):
        Policy.load(tmp_path / "missing")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{not json")
    with pytest.raises(PihError, match="not valid JSON"):
        Policy.load(bad)
    (bad / "config.json").write_text(json.dumps({"format": "pih-run", "format_version": 1, "controller": {}}))
    with pytest.raises(PihError, match="not a valid pih checkpoint config"):
        Policy.load(bad)
    from pih.policies.registry import get_controller

    spec = get_controller("eef").to_dict()
    (bad / "config.json").write_text(json.dumps({"format": "pih-run", "format_version": 1, "controller": spec,
                                                 "architecture": {"hidden": -3}, "env_config": {}}))
    with pytest.raises(PihError, match=r"not a valid pih checkpoint config \(ValueError: architecture.hidden is -3"):
        Policy.load(bad)  # was torch's RuntimeError from building a layer of -3 units


def test_cli_trains_and_prints_one_summary_line(demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    argv = ["train", "--data", str(demos), "--controller", "eef", "--out", str(tmp_path / "cli"), "--epochs", "2",
            "--batch-size", "64", "--quiet"]
    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("trained eef K=1: best epoch") and "mm^2" in out[0]
    assert main(argv) == 2
    assert "already exists" in capsys.readouterr().err


def test_cli_help_quotes_the_config_defaults() -> None:
    from pih.commands.train import DEFAULTS

    fields = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    assert all(fields[k] == v for k, v in DEFAULTS.items())


def test_every_default_the_help_quotes_is_the_one_a_run_without_the_flag_gets(tmp_path: Path,
                                                                              cli_help: dict) -> None:
    """Each literal ``(default: X)`` in ``pih train --help`` is the TrainConfig value when the flag is left
    out (catches a default changed in the config but not in a help quoted by hand, as --input-conditioning's)."""
    import re

    from pih.cli import build_parser
    from pih.commands.train import config_from_args

    cfg = config_from_args(build_parser().parse_args(["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path)]))
    quoted = {dest: m.group(1) for dest, text in cli_help["train"].items()
              if (m := re.search(r"\(default: ([\w.+-]+)[,;)]", text)) and hasattr(cfg, dest)}
    assert {"controller", "horizon", "input_conditioning", "augment", "chunk_decay"} <= quoted.keys(), quoted
    assert {dest: str(getattr(cfg, dest)) for dest in quoted} == quoted


def test_train_without_options_trains_the_recipe(tmp_path: Path) -> None:
    """``pih train --data F --out D`` alone is the recipe that met the remedies study's goal
    (pih.recipe): resnet+ft-feat, K = 1, 100 epochs, patience 20, the ``sim`` encoder."""
    from pih import recipe
    from pih.cli import build_parser
    from pih.commands.train import config_from_args

    args = build_parser().parse_args(["train", "--data", str(tmp_path / "d.hdf5"), "--out", str(tmp_path / "r")])
    cfg = config_from_args(args)
    assert (cfg.controller, cfg.horizon, cfg.epochs, cfg.patience, cfg.encoder_weights) == \
        (recipe.CONTROLLER, 1, recipe.EPOCHS, recipe.PATIENCE, "sim") == ("resnet+ft-feat", 1, 100, 20, "sim")
    assert (cfg.augment, cfg.chunk, cfg.select) == ("none", 1, "horizon")


def test_finetune_trains_the_encoder_end_to_end_on_cpu(demos: Path, tmp_path: Path) -> None:
    run = train(_cfg(demos, tmp_path / "ft", "resnet", epochs=1, batch_size=64, finetune=True), progress=False)
    frozen = train(_cfg(demos, tmp_path / "frozen", "resnet", epochs=1, batch_size=64), progress=False)
    tuned, fixed = _weights(run), _weights(frozen)
    assert not torch.equal(tuned["encoder.trunk.conv1.weight"], fixed["encoder.trunk.conv1.weight"])
    assert json.loads((run / "config.json").read_text())["encoder"]["finetune"] is True
    obs = {"image": np.zeros((60, 60, 3), np.uint8), "ft": np.zeros(6, np.float32), "ee": np.zeros(3, np.float32)}
    assert Policy.load(run).select_action(obs).shape == (3,)


def test_a_folder_left_with_only_temporary_files_trains_afresh(demos: Path, tmp_path: Path) -> None:
    """SIGKILL during the first atomic write leaves only a .tmp-* file; that is not a run to refuse."""
    out = tmp_path / "killed"
    out.mkdir()
    (out / ".tmp-config.json.abc123").write_text("{")
    run = train(TrainConfig(data=demos, controller="eef", out=out, epochs=1), progress=False)
    assert (run / "config.json").is_file()
    assert not list(run.glob(".tmp-*"))


@pytest.mark.parametrize("threads_flag, feature_threads", [([], 3), (["--threads", "1"], 1)])
def test_cli_computes_features_on_every_core_and_trains_on_one(demos: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch,
                                                              threads_flag: list[str], feature_threads: int) -> None:
    """The feature pass (large convolutions) takes every core; the small MLPs train on one thread
    (unless --threads says otherwise for both); torch's setting is restored after the pass."""
    import pih.threads
    from pih.data import features

    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(pih.threads, "available_cores", lambda: 3)
    seen = {}
    compute, epoch = features.compute_image_features, train_mod.train_epoch

    def spy_compute(*a, **k):
        seen["features"] = torch.get_num_threads()
        return compute(*a, **k)

    def spy_epoch(*a, **k):
        seen.setdefault("train", torch.get_num_threads())
        return epoch(*a, **k)

    monkeypatch.setattr(features, "compute_image_features", spy_compute)
    monkeypatch.setattr(train_mod, "train_epoch", spy_epoch)
    saved = torch.get_num_threads()
    try:
        argv = ["train", "--data", str(demos), "--controller", "resnet", "--out", str(tmp_path / "run"),
                "--encoder-weights", "random", "--epochs", "1", "--quiet", *threads_flag]
        assert main(argv) == 0
    finally:
        torch.set_num_threads(saved)
    assert seen == {"features": feature_threads, "train": 1}


EARLY_STOP = dict(controller="eef", lr=0.3, lr_min_ratio=1.0, epochs=12, patience=1)
"""A constant, too large learning rate: the EEf's valid loss soon fails to improve for an epoch,
so the run stops early and its best epoch is not its last."""


def _one_step_loss(policy: Policy, split) -> float:
    """Mean 1-step loss (mm^2) of a loaded policy on a split read from the file, by hand."""
    actions = policy.select_actions({k: split[k] for k in policy.spec.keys}).astype(np.float64)
    return float(np.mean(np.sum(((actions - split["actions"]) * 1000.0) ** 2, axis=1)))


def test_early_stopping_keeps_the_best_valid_epoch_and_stops_patience_epochs_after_it(demos: Path,
                                                                                      tmp_path: Path) -> None:
    """The saved weights are the best valid epoch's, not the last epoch's (catches a final module
    left at the last weights), and the run stops exactly ``patience`` epochs after that epoch
    (catches ``>`` for ``>=`` in the stopping rule)."""
    run = train(_cfg(demos, tmp_path / "run", **EARLY_STOP), progress=False)
    summary = json.loads((run / "summary.json").read_text())
    scores = [float(r["valid_loss"]) for r in _metrics(run)]
    best = 1 + int(np.argmin(scores))
    assert summary["best_epoch"] == best < len(scores) == summary["epochs_run"], "the best epoch is not the last"
    assert summary["epochs_run"] == best + EARLY_STOP["patience"] < EARLY_STOP["epochs"]
    assert summary["stopped_early"] is True
    valid = load_split(demos, "valid", ["ee", "actions"])
    saved = _one_step_loss(Policy.load(run), valid)
    assert saved == pytest.approx(min(scores), rel=1e-4) and saved == pytest.approx(summary["valid_loss"], rel=1e-4)
    assert scores[-1] > min(scores) * 1.01, "the last epoch's weights would give another valid loss"


def test_a_run_whose_every_valid_loss_is_not_finite_stops_with_one_line(demos: Path, tmp_path: Path) -> None:
    """A finite learning rate that blows the EEf up (1e30): no epoch has a finite valid loss, so
    there are no best weights to keep. The run stops with a PihError that says so and names the
    rate (it once reached load_state_dict({}) and a RuntimeError), and writes no model."""
    out = tmp_path / "run"
    with pytest.raises(PihError, match=r"training diverged: no epoch .* had a finite validation loss .*learning "
                                       r"rate 1e\+30.*lower --lr"):
        train(_cfg(demos, out, controller="eef", lr=1e30, lr_min_ratio=1.0, epochs=2, patience=5), progress=False)
    scores = [float(r["valid_loss"]) for r in _metrics(out)]
    assert len(scores) == 2 and not any(np.isfinite(scores))
    assert not (out / "model.safetensors").exists() and not (out / "summary.json").exists()


def test_a_run_resumed_after_its_best_epoch_keeps_that_epochs_weights(demos: Path, tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Killed one epoch after its best epoch, a run's state holds two sets of weights: the resumed
    run must finish with the best ones it saved, as the uninterrupted run does (catches a resume
    that takes the last epoch's weights for the best)."""
    cfg = _cfg(demos, tmp_path / "full", **EARLY_STOP)
    full = train(cfg, progress=False)
    want = json.loads((full / "summary.json").read_text())
    assert want["best_epoch"] < want["epochs_run"]
    checkpoint, done = train_mod._checkpoint_epoch, []

    def interrupt_after_the_best_epoch_and_one_more(*args):
        checkpoint(*args)
        done.append(1)
        if len(done) == want["best_epoch"] + 1:
            raise KeyboardInterrupt("one epoch after the best")

    monkeypatch.setattr(train_mod, "_checkpoint_epoch", interrupt_after_the_best_epoch_and_one_more)
    cut = dataclasses.replace(cfg, out=tmp_path / "cut")
    with pytest.raises(KeyboardInterrupt):
        train(cut, progress=False)
    monkeypatch.setattr(train_mod, "_checkpoint_epoch", checkpoint)
    resumed = train(dataclasses.replace(cut, resume=True), progress=False)
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    got = json.loads((resumed / "summary.json").read_text())
    timeless = lambda summary: {k: v for k, v in summary.items() if k != "train_seconds"}  # noqa: E731
    assert timeless(got) == timeless(want)


def test_the_learning_rate_decays_on_a_cosine_from_lr_to_its_minimum(eef: Path) -> None:
    """metrics.csv records the rate each epoch trained with: ``lr`` at epoch 1, ``lr * lr_min_ratio``
    at the last, the cosine between, computed here by hand (catches an epoch off by one); a run
    that used all its epochs did not stop early."""
    cfg = TrainConfig(data=Path("unused"), controller="eef", out=Path("unused"), **{**FAST, "epochs": 20})
    rows = _metrics(eef)
    assert [int(r["epoch"]) for r in rows] == list(range(1, 21))
    want = [cfg.lr * (cfg.lr_min_ratio + (1 - cfg.lr_min_ratio) * (1 + np.cos(np.pi * (e - 1) / 19)) / 2)
            for e in range(1, 21)]
    assert [float(r["lr"]) for r in rows] == pytest.approx(want, rel=1e-5)
    assert float(rows[0]["lr"]) == cfg.lr
    assert float(rows[-1]["lr"]) == pytest.approx(cfg.lr * cfg.lr_min_ratio, rel=1e-9)
    summary = json.loads((eef / "summary.json").read_text())
    assert summary["epochs_run"] == 20 and summary["stopped_early"] is False


def test_the_normalisation_inside_the_checkpoint_comes_from_the_train_split(demos: Path, eef: Path) -> None:
    """The saved normaliser of each input and of the action is the train split's per-axis mean
    and population std (computed here with numpy), not another split's."""
    norms = Policy.load(eef).module.net.norms
    train_split, valid_split = (load_split(demos, s, ["ee", "actions"]) for s in ("train", "valid"))
    for key, column in (("ee", "ee"), ("action", "actions")):
        for stat, fn in (("mean", np.mean), ("std", np.std)):
            want = fn(train_split[column].astype(np.float64), axis=0)
            np.testing.assert_allclose(getattr(norms[key], stat).numpy(), want, rtol=1e-6, atol=0)
            other = fn(valid_split[column].astype(np.float64), axis=0)
            assert not np.allclose(want, other, rtol=1e-3, atol=0), "the splits' statistics differ"


def test_the_training_loss_is_the_mean_over_every_sample_with_a_partial_last_batch(demos: Path) -> None:
    """``train_epoch`` returns the epoch's mean per-sample loss: with a learning rate of 0 (weights
    unchanged) and 25 rows in batches of 8 (the last batch one row), it is the split's loss
    (catches batch means averaged with equal weight, or the partial batch dropped)."""
    from pih.policies.controllers import build_net
    from pih.policies.registry import get_controller

    split = load_split(demos, "train", ["ee", "actions"])
    rows = slice(0, 25)
    data = train_mod.SplitTensors(None, None, torch.from_numpy(split["ee"][rows]),
                                  torch.from_numpy(split["actions"][rows]), *windows(torch.tensor([25]), 1))
    net = build_net(get_controller("eef"), seed=0)
    net.fit_normalizers({"ee": data.ee, "action": data.actions})
    cfg = TrainConfig(data=demos, controller="eef", out=Path("unused"), batch_size=8)
    got = train_mod.train_epoch(net, torch.optim.SGD(net.parameters(), lr=0.0), data, cfg, None,
                                torch.Generator().manual_seed(0))
    assert got == pytest.approx(train_mod.evaluate(net, data, 1, None), rel=1e-6)


def test_resume_with_other_demonstrations_is_refused(demos: Path, tmp_path: Path) -> None:
    """A run started on one file does not continue on another whose content differs, whatever its
    path (catches the dataset fingerprint left out of the resume check)."""
    run = train(_cfg(demos, tmp_path / "run", "eef", epochs=1), progress=False)
    other = tmp_path / "other.hdf5"
    shutil.copyfile(demos, other)
    with h5py.File(other, "r+") as f:
        first = sorted(f["data"])[0]
        f["data"][first]["actions"][0, 0] += 1e-4
    config = (run / "config.json").read_text()
    with pytest.raises(PihError, match=r"other settings \(fingerprint\)"):
        train(_cfg(other, run, "eef", epochs=1, resume=True), progress=False)
    assert (run / "config.json").read_text() == config


def test_every_training_flag_reaches_the_config(tmp_path: Path) -> None:
    """Each ``pih train`` flag given a value other than its default arrives in the TrainConfig
    (catches a flag missing from the ones passed on)."""
    from pih.cli import build_parser
    from pih.commands.train import config_from_args

    base = ["train", "--data", str(tmp_path / "d.hdf5"), "--out", str(tmp_path / "r")]
    given = [
        {"--controller": ("resnet+ft", "controller", "resnet+ft"), "--horizon": ("2", "horizon", 2),
         "--seed": ("7", "seed", 7), "--encoder-weights": ("random", "encoder_weights", "random"),
         "--eef": (str(tmp_path / "eef"), "eef", tmp_path / "eef"), "--epochs": ("5", "epochs", 5),
         "--batch-size": ("16", "batch_size", 16), "--lr": ("0.005", "lr", 0.005),
         "--patience": ("3", "patience", 3), "--select": ("one_step", "select", "one_step"),
         "--input-conditioning": ("clip", "input_conditioning", "clip"),
         "--encoder-store": (str(tmp_path / "store"), "encoder_store", tmp_path / "store")},
        {"--augment": ("shift", "augment", "shift"), "--augment-copies": ("2", "augment_copies", 2),
         "--augment-pad": ("6", "augment_pad", 6), "--chunk": ("4", "chunk", 4),
         "--chunk-exec": ("receding", "chunk_exec", "receding")},
        {"--chunk": ("2", "chunk", 2), "--chunk-decay": ("0.5", "chunk_decay", 0.5)},
    ]
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    for flags in given:
        argv = [*base, *(x for flag, (value, _, _) in flags.items() for x in (flag, value))]
        cfg = config_from_args(build_parser().parse_args(argv))
        for flag, (_, name, value) in flags.items():
            assert getattr(cfg, name) == value, flag
            assert value != defaults[name], f"{flag}: a default proves nothing"
    for flag, name in (("--finetune", "finetune"), ("--resume", "resume"), ("--force", "force")):
        assert getattr(config_from_args(build_parser().parse_args([*base, flag])), name) is True


def test_the_seed_orders_the_batches_too(demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the initial weights made the same (every network built from seed 0), two seeds still
    train other weights: the seed also draws the shuffling (catches a shuffle from a fixed seed)."""
    build = train_mod.build_net
    monkeypatch.setattr(train_mod, "build_net", lambda spec, seed, *args: build(spec, 0, *args))
    a, b = (_weights(train(_cfg(demos, tmp_path / str(seed), "eef", epochs=1, seed=seed), progress=False))
            for seed in (0, 1))
    assert not torch.equal(a["net.head.0.weight"], b["net.head.0.weight"])


@pytest.mark.parametrize("setting, refused, accepted, message", [
    ("epochs", 0, 1, "epochs must be >= 1"), ("batch_size", 0, 1, "batch size must be >= 1"),
    ("lr", 0.0, 1e-9, "learning rate must be a finite number > 0"), ("lr_min_ratio", 0.0, 1e-9, r"lr_min_ratio must be in \(0, 1\]"),
    ("lr_min_ratio", 1.01, 1.0, r"lr_min_ratio must be in \(0, 1\]"),
    ("weight_decay", -1e-9, 0.0, "weight decay must be >= 0"), ("patience", 0, 1, "patience must be >= 1"),
    ("hidden", 0, 1, "hidden width must be >= 1")])
def test_each_training_setting_is_checked_at_its_edge(setting: str, refused: float, accepted: float,
                                                      message: str) -> None:
    """The first value outside a setting's range is refused with its reason, the last inside it is
    kept (catches a bound moved by one, e.g. patience 0 allowed or lr_min_ratio 1 refused)."""
    base = dict(data=Path("d.hdf5"), controller="eef", out=Path("run"))
    with pytest.raises(PihError, match=f"invalid training setting: {message}"):
        TrainConfig(**base, **{setting: refused})
    assert getattr(TrainConfig(**base, **{setting: accepted}), setting) == accepted


def test_numeric_settings_take_numpy_numbers_and_refuse_other_types() -> None:
    """A numpy integer (``for seed in np.arange(3)``) becomes a plain int, so the run's JSON can be
    written (training failed half-way, leaving a run folder behind); a fractional epoch count, a float
    horizon, a string or a bool is refused before anything is written."""
    base = dict(data=Path("d.hdf5"), controller="eef", out=Path("run"))
    cfg = TrainConfig(**base, seed=np.int64(2), epochs=np.int32(3), lr=np.float32(0.5))
    assert (type(cfg.seed), type(cfg.epochs), type(cfg.lr)) == (int, int, float)
    assert json.loads(json.dumps(cfg.to_dict()))["seed"] == 2
    for setting, value in (("epochs", 2.5), ("horizon", 2.0), ("batch_size", "64"), ("seed", True), ("lr", "1e-3")):
        with pytest.raises(PihError, match=f"invalid training setting: {setting} must be"):
            TrainConfig(**base, **{setting: value})
