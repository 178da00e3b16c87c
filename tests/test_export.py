"""``pih export`` and :class:`pih.export.OnnxPolicy`: the exported graph acts like the checkpoint.

One session fixture collects a tiny real demonstration file (5 expert episodes), trains three
controllers on it for one epoch with the fixed ``random`` encoder (an image + F/T-feature
controller, an image + raw ee + ft controller, and EEf without image) and exports each. The
tests compare ONNX Runtime with PyTorch on the recorded observations, check the metadata and
the refusals, and roll both out closed loop.
"""

from __future__ import annotations

import json
import re
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from pih.errors import PihError

CONTROLLERS = ("resnet+ft-feat", "resnet+ee+ft", "eef")
TOLERANCE = 1e-5
"""Largest |ONNX - PyTorch| action difference, metres."""


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Demonstration file, run folders and exported files: ``{"demos", "runs": {name: dir}, "onnx": {name: file}}``."""
    from pih.data.demos import collect
    from pih.export import export
    from pih.train import TrainConfig, train

    root = tmp_path_factory.mktemp("export")
    demos = root / "demos.hdf5"
    collect(demos, 5, seed=0, workers=1, progress=False)
    runs, files = {}, {}
    for name in CONTROLLERS:
        runs[name] = train(TrainConfig(data=demos, controller=name, out=root / "runs" / name,
                                       encoder_weights="random", epochs=1), progress=False)
        files[name] = export(runs[name], root / f"{name}.onnx").out
    return {"demos": demos, "runs": runs, "onnx": files}


@pytest.fixture(scope="session")
def loaded(trained: dict) -> dict:
    """``{name: (Policy, OnnxPolicy)}`` of the trained controllers, each loaded once."""
    from pih.export import OnnxPolicy
    from pih.policies.policy import Policy

    return {name: (Policy.load(trained["runs"][name]), OnnxPolicy(trained["onnx"][name])) for name in CONTROLLERS}


@pytest.fixture(scope="session")
def recorded(trained: dict) -> dict[str, np.ndarray]:
    """Every third recorded observation (about 50, over all phases of all 5 episodes)."""
    return {k: v[::3] for k, v in recorded_observations(trained["demos"]).items()}


def recorded_observations(path: Path) -> dict[str, np.ndarray]:
    """Every recorded observation of the file, stacked: image (N, 60, 60, 3) uint8, ft (N, 6), ee (N, 3)."""
    with h5py.File(path, "r") as f:
        demos = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
        return {k: np.concatenate([f["data"][d]["obs"][k][()] for d in demos]) for k in ("image", "ft", "ee")}


@pytest.mark.parametrize("name", CONTROLLERS)
def test_onnx_runtime_matches_pytorch_on_recorded_observations(loaded: dict, recorded: dict, name: str) -> None:
    obs = recorded
    policy, onnx_policy = loaded[name]
    want, got = policy.select_actions(obs), onnx_policy.select_actions(obs)
    assert got.shape == want.shape == (len(obs["ee"]), 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCE)
    assert np.ptp(want, axis=0).max() > 10 * TOLERANCE, "actions barely vary: the comparison would prove nothing"
    for i in (0, len(obs["ee"]) // 2, len(obs["ee"]) - 1):  # batch 1, the control-loop path
        row = {k: v[i] for k, v in obs.items()}
        single = onnx_policy.select_action(row)
        assert single.shape == (3,) and single.dtype == np.float32
        np.testing.assert_allclose(single, policy.select_action(row), rtol=0, atol=TOLERANCE)
    loose = {"image": np.asfortranarray(obs["image"][0]), "ft": obs["ft"][0].astype(np.float64).tolist(),
             "ee": obs["ee"][0].astype(np.float64)}  # Fortran order, a list, float64: converted, same action
    assert not loose["image"].flags.c_contiguous
    np.testing.assert_array_equal(onnx_policy.select_action(loose), onnx_policy.select_action({k: v[0] for k, v in obs.items()}))


def test_the_graph_is_one_checked_model_with_raw_inputs_and_a_dynamic_batch(trained: dict) -> None:
    import onnx

    model = onnx.load(str(trained["onnx"]["resnet+ft-feat"]))
    onnx.checker.check_model(model, full_check=True)
    inputs = {i.name: i.type.tensor_type for i in model.graph.input}
    assert list(inputs) == ["image", "ft"]
    assert inputs["image"].elem_type == onnx.TensorProto.UINT8 and inputs["ft"].elem_type == onnx.TensorProto.FLOAT
    assert [d.dim_value for d in inputs["image"].shape.dim[1:]] == [60, 60, 3]
    assert inputs["image"].shape.dim[0].dim_param  # symbolic batch
    assert [o.name for o in model.graph.output] == ["action"]
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    ops = {n.op_type for n in model.graph.node}
    assert {"Conv", "Gemm"} <= ops or {"Conv", "MatMul"} <= ops  # encoder and head in the same graph


def test_the_image_is_normalised_with_full_size_constants_and_the_same_bits(loaded: dict, recorded: dict,
                                                                          trained: dict) -> None:
    """ONNX Runtime's int8 graph runs channels-last, where a (1, 1, 1, 3) broadcast of the ImageNet
    mean and std takes a slow path (8 % of an int8 call on the AVX2 VM): the export normalises
    with (1, 3, 60, 60) constants, which must give the same bits and leave the policy as it was."""
    import onnx
    import torch
    from onnx import numpy_helper

    from pih.export import full_size_normalisation

    policy = loaded["resnet+ft-feat"][0]
    before = {k: getattr(policy.module.encoder, k).clone() for k in ("mean", "std")}
    module = full_size_normalisation(policy.module, (60, 60, 3))
    assert module is not policy.module and tuple(module.encoder.mean.shape) == (1, 3, 60, 60)
    for name, value in before.items():  # the live policy keeps its (1, 3, 1, 1) buffers
        assert getattr(policy.module.encoder, name).shape == (1, 3, 1, 1)
        assert torch.equal(getattr(policy.module.encoder, name), value)
        assert torch.equal(getattr(module.encoder, name), value.expand(1, 3, 60, 60))
    image, ft = torch.from_numpy(recorded["image"][:7]), torch.from_numpy(recorded["ft"][:7])
    with torch.no_grad():
        want = policy.module(image, ft, None)
        for rows in (slice(0, 7), slice(3, 4)):  # a batch and batch 1
            assert torch.equal(module(image[rows], ft[rows], None), policy.module(image[rows], ft[rows], None))
    assert torch.equal(module(image, ft, None), want)
    eef = loaded["eef"][0].module  # no image: nothing to change
    assert full_size_normalisation(eef, (60, 60, 3)) is eef

    model = onnx.load(str(trained["onnx"]["resnet+ft-feat"]))
    constants = {o: numpy_helper.to_array(n.attribute[0].t) for n in model.graph.node if n.op_type == "Constant"
                 for o in n.output}
    constants.update({i.name: numpy_helper.to_array(i) for i in model.graph.initializer})
    image_ops = [n for n in model.graph.node if n.op_type in ("Sub", "Div") and "/encoder/" in n.name]
    shapes = sorted(constants[i].shape for n in image_ops for i in n.input if i in constants)
    assert shapes == [(), (1, 3, 60, 60), (1, 3, 60, 60)]  # x / 255, - mean, / std


def test_metadata_names_the_controller_its_environment_and_origin(trained: dict, loaded: dict) -> None:
    from pih.policies.encoders import file_sha256

    for name in CONTROLLERS:
        run = trained["runs"][name]
        policy, onnx_policy = loaded[name]
        assert onnx_policy.spec == policy.spec
        assert onnx_policy.keys == policy.spec.keys
        assert onnx_policy.metadata["controller_name"] == name
        assert onnx_policy.goal_independent is policy.spec.goal_independent
        assert onnx_policy.env_config == policy.env_config
        provenance = onnx_policy.metadata["provenance"]
        assert provenance["model_sha256"] == file_sha256(run / "model.safetensors")
        assert provenance["dataset_fingerprint"] == policy.config["dataset"]["fingerprint"]
        assert provenance["exported_with"]["torch_version"]
    assert loaded["resnet+ft-feat"][1].goal_independent is True
    assert loaded["eef"][1].goal_independent is False


def test_metadata_records_the_checkpoint_its_encoder_and_its_train_config(trained: dict, loaded: dict) -> None:
    """The file's provenance names the run folder it came from, the image encoder's weights (the
    frozen encoder file's hash) and the resolved train config, as the run's config.json has them
    (catches the encoder record left out)."""
    for name in ("resnet+ft-feat", "resnet+ee+ft"):
        policy, onnx_policy = loaded[name]
        provenance = onnx_policy.metadata["provenance"]
        assert provenance["checkpoint"] == str(trained["runs"][name])
        assert provenance["encoder"] == policy.config["encoder"] and provenance["encoder"]["sha256"]
        assert provenance["train_config"] == policy.config["train_config"]


def test_with_source_date_epoch_two_exports_are_the_same_bytes(trained: dict, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch,
                                                               capsys: pytest.CaptureFixture) -> None:
    """``$SOURCE_DATE_EPOCH`` (the reproducible-builds convention) is the recorded export time, so two
    exports of one checkpoint are byte for byte the same (without it they differ by the time); a value
    that is not whole seconds is one line and exit status 2, and nothing is written."""
    from pih.export import OnnxPolicy, export

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    a, b = (export(trained["runs"]["eef"], tmp_path / f"{n}.onnx").out for n in "ab")
    assert a.read_bytes() == b.read_bytes()
    assert OnnxPolicy(a).metadata["provenance"]["exported_at"] == "2023-11-14T22:13:20+0000"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    code, err = run_cli(["export", "--checkpoint", str(trained["runs"]["eef"]), "--out", str(tmp_path / "c.onnx")],
                        capsys)
    assert code == 2 and "SOURCE_DATE_EPOCH must be whole seconds since 1970 (UTC), got 'yesterday'" in err
    assert not (tmp_path / "c.onnx").exists()


@pytest.mark.parametrize("given", ["99999999999999999999", "253402300800", "\u00b2", "9" * 5000],
                         ids=["20 digits", "year 10000", "superscript two", "5000 digits"])
def test_a_source_date_epoch_past_year_9999_or_of_other_digits_is_refused(given: str,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A ``$SOURCE_DATE_EPOCH`` beyond 9999-12-31T23:59:59Z (more than ISO 8601's four-digit year, or
    than the platform's time_t) or written in non-ASCII digits ('²' is a digit to ``str.isdigit``) is a
    PihError (one line, exit status 2), not a traceback; the last second of 9999 is still a time."""
    from pih.export import exported_at

    monkeypatch.setenv("SOURCE_DATE_EPOCH", given)
    with pytest.raises(PihError, match="SOURCE_DATE_EPOCH must be whole seconds since 1970"):
        exported_at()
    monkeypatch.setenv("SOURCE_DATE_EPOCH", str(253402300800 - 1))  # 2932897 days of 86400 s to 10000-01-01
    assert exported_at() == "9999-12-31T23:59:59+0000"


def test_dynamic_batch_gives_the_same_rows(trained: dict, recorded: dict) -> None:
    from pih.export import OnnxPolicy

    obs = recorded
    onnx_policy = OnnxPolicy(trained["onnx"]["resnet+ee+ft"], threads=2)
    whole = onnx_policy.select_actions(obs)
    part = onnx_policy.select_actions({k: v[3:10] for k, v in obs.items()})
    np.testing.assert_allclose(part, whole[3:10], rtol=0, atol=TOLERANCE)


def test_onnx_policy_refuses_bad_observations(loaded: dict, recorded: dict) -> None:
    onnx_policy = loaded["resnet+ft-feat"][1]
    obs = {k: v[0] for k, v in recorded.items()}
    with pytest.raises(ValueError, match="missing"):
        onnx_policy.select_action({"image": obs["image"]})
    with pytest.raises(ValueError, match="shape"):
        onnx_policy.select_action({"image": obs["image"][:30], "ft": obs["ft"]})


def test_both_policies_refuse_an_image_that_is_not_0_to_255_integers(loaded: dict, recorded: dict) -> None:
    """A float image (scaled to [0, 1], which the uint8 cast turned black) or integers past 255 (which it
    wrapped) raise in the checkpoint and the exported file alike; a list of ints acts as the uint8 array."""
    obs = {k: v[0] for k, v in recorded.items()}
    for policy in loaded["resnet+ft-feat"]:
        with pytest.raises(ValueError, match="uint8 RGB values 0 to 255.*float64"):
            policy.select_action({**obs, "image": obs["image"] / 255.0})
        with pytest.raises(ValueError, match="outside 0 to 255"):
            policy.select_action({**obs, "image": obs["image"].astype(np.int64) + 256})
        as_list = {**obs, "image": obs["image"].tolist()}
        np.testing.assert_array_equal(policy.select_action(as_list), policy.select_action(obs))


def test_both_policies_refuse_forces_and_positions_that_are_not_finite(loaded: dict, recorded: dict) -> None:
    """A NaN or infinite F/T or tip reading (a failed sensor read), or a float64 one beyond float32's
    range, raises in the checkpoint and the exported file alike, naming the key and the batch row,
    instead of returning a NaN set-point change; finite float64 readings act as their float32 values."""
    obs = {k: v[:3] for k, v in recorded.items()}
    for policy in loaded["resnet+ee+ft"]:
        for key, value in (("ft", np.nan), ("ft", -np.inf), ("ee", np.inf), ("ft", 1e39)):
            bad = {**obs, key: obs[key].astype(np.float64)}
            bad[key][1, 0] = value
            with pytest.raises(ValueError, match=rf"observation {key} must be finite.* in row\(s\) \[1\]"):
                policy.select_actions(bad)
        wide = {**obs, "ft": obs["ft"].astype(np.float64), "ee": obs["ee"].astype(np.float64)}
        np.testing.assert_array_equal(policy.select_actions(wide), policy.select_actions(obs))


def test_closed_loop_from_the_file_follows_the_checkpoint(trained: dict) -> None:
    from pih.evaluate import CheckpointSource, EvalSettings, evaluate
    from pih.export import OnnxSource

    settings = EvalSettings(episodes=2, hole="fixed", seed=3, batch=2, max_steps=12)
    for name in ("eef", "resnet+ft-feat"):
        source = OnnxSource(trained["onnx"][name])
        assert source.name() == name and source.keys() == CheckpointSource(trained["runs"][name]).keys()
        onnx_record = evaluate(source, settings)
        torch_record = evaluate(CheckpointSource(trained["runs"][name]), settings)
        for a, b in zip(onnx_record["episodes"], torch_record["episodes"]):
            assert a["steps"] == b["steps"] and a["outcome"] == b["outcome"]
            np.testing.assert_allclose(a["ee"], b["ee"], rtol=0, atol=TOLERANCE)
        assert onnx_record["goal_independent"] is torch_record["goal_independent"]


# ------------------------------------------------------------------------------ refusals
def run_cli(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
    from pih.cli import main

    code = main(argv)
    return code, capsys.readouterr().err


def test_cli_defaults_are_the_ones_its_help_states(cli_help: dict) -> None:
    """``pih export`` writes fp32 to policy.onnx by default, and its help's int8 check (N = 100 insertions,
    at most 3 points lost) is the one :mod:`pih.closed_loop_check` runs (catches a check resized or
    loosened in the code while the help, and the README, still promise the old one)."""
    from pih.cli import build_parser
    from pih.closed_loop_check import EPISODES, MARGIN_POINTS

    args = build_parser().parse_args(["export", "--checkpoint", "run"])
    assert (args.precision, args.out, args.closed_loop) == ("fp32", Path("policy.onnx"), None)
    assert "fp32 (default)" in cli_help["export"]["precision"] and "(default policy.onnx)" in cli_help["export"]["out"]
    assert (EPISODES, MARGIN_POINTS) == (100, 3.0)
    assert f"(default {EPISODES};" in cli_help["export"]["closed_loop"]
    assert f"at most {MARGIN_POINTS:g} points" in cli_help["export"]["closed_loop"]


def test_export_refuses_a_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code, err = run_cli(["export", "--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "p.onnx")], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "does not exist" in err
    assert not (tmp_path / "p.onnx").exists()


def test_export_keeps_an_existing_file_without_force(trained: dict, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "policy.onnx"
    out.write_bytes(b"keep me")
    argv = ["export", "--checkpoint", str(trained["runs"]["eef"]), "--out", str(out)]
    code, err = run_cli(argv, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--force" in err
    assert out.read_bytes() == b"keep me"
    code, _ = run_cli(argv + ["--force"], capsys)
    assert code == 0 and out.read_bytes()[:8] != b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx"]  # no temporary file left


def test_export_keeps_a_file_another_process_wrote_meanwhile_without_force(trained: dict, tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """An --out file that appears while the export runs (another pih export of the same path
    finishing first) is kept without --force: one line, exit status 2, no temporary file left."""
    import pih.export as export_mod

    out, real = tmp_path / "policy.onnx", export_mod.onnx_bytes

    def another_process_finishes_first(policy, opset=export_mod.OPSET):
        out.write_bytes(b"the other export")
        return real(policy, opset)

    monkeypatch.setattr(export_mod, "onnx_bytes", another_process_finishes_first)
    code, err = run_cli(["export", "--checkpoint", str(trained["runs"]["eef"]), "--out", str(out)], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "appeared while it was being written" in err, err
    assert out.read_bytes() == b"the other export" and sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx"]


def _shifted(model_bytes: bytes, shift: float) -> bytes:
    """The serialised exported graph with ``shift`` metres added to every action (metadata kept)."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load_from_string(model_bytes)
    graph = model.graph
    name = graph.output[0].name
    graph.initializer.append(numpy_helper.from_array(np.full(3, shift, np.float32), "shifted/value"))
    for node in graph.node:
        node.output[:] = [o + "/raw" if o == name else o for o in node.output]
    graph.node.append(helper.make_node("Add", [name + "/raw", "shifted/value"], [name], name="shifted/Add"))
    return model.SerializeToString()


def test_export_refuses_a_graph_that_disagrees_with_pytorch_beyond_the_tolerance(
        trained: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A graph whose actions are 0.1 mm off the checkpoint's (ten times the stated 1e-5 m) is not
    written, nor is a temporary file left (catches the parity check dropped or loosened)."""
    import pih.export as export_mod

    real = export_mod.onnx_bytes
    monkeypatch.setattr(export_mod, "onnx_bytes", lambda policy, opset=export_mod.OPSET:
                        _shifted(real(policy, opset), 10 * TOLERANCE))
    with pytest.raises(RuntimeError, match="exported graph disagrees with PyTorch"):
        export_mod.export(trained["runs"]["eef"], tmp_path / "eef.onnx")
    assert not list(tmp_path.iterdir())


def test_the_parity_check_takes_the_largest_difference_of_either_sign() -> None:
    """The export's ONNX-against-PyTorch difference is the largest absolute one over every row and
    axis: a 1 mm lag on one axis of one row counts as much as a 1 mm lead (catches a signed max)."""
    from pih.export import max_abs_diff

    reference = np.zeros((4, 3))
    candidate = np.full((4, 3), 0.0002)
    candidate[2, 1] = -0.001
    assert max_abs_diff(_Fixed(reference), _Fixed(candidate), {}) == pytest.approx(0.001)
    assert max_abs_diff(_Fixed(candidate), _Fixed(reference), {}) == pytest.approx(0.001)


def test_onnx_policy_refuses_files_that_are_not_pih_onnx_policies(tmp_path: Path) -> None:
    import onnx

    from pih.export import OnnxPolicy

    not_onnx = tmp_path / "policy.onnx"
    not_onnx.write_text("this is not a model\n")
    with pytest.raises(PihError, match="not a readable ONNX model"):
        OnnxPolicy(not_onnx)
    with pytest.raises(PihError, match="does not exist"):
        OnnxPolicy(tmp_path / "missing.onnx")
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    foreign = tmp_path / "foreign.onnx"
    onnx.save(onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)]), str(foreign))
    with pytest.raises(PihError, match="not a pih policy"):
        OnnxPolicy(foreign)


def test_onnx_policy_refuses_a_newer_format(trained: dict, tmp_path: Path) -> None:
    import onnx

    from pih.export import OnnxPolicy

    model = onnx.load(str(trained["onnx"]["eef"]))
    props = {p.key: p.value for p in model.metadata_props}
    onnx.helper.set_model_props(model, {**props, "format_version": "99"})
    newer = tmp_path / "newer.onnx"
    onnx.save(model, str(newer))
    with pytest.raises(PihError, match="newer"):
        OnnxPolicy(newer)
    assert json.loads(props["inputs"]) == ["ee"]


def test_onnx_policy_refuses_metadata_that_disagrees_with_its_graph(trained: dict, tmp_path: Path) -> None:
    """A file whose metadata lacks the controller's name (what `pih eval` records), or whose env config
    gives another image size than the graph's input, is a one-line PihError when it is opened (they
    were a KeyError in `pih eval --onnx` and ONNX Runtime's InvalidArgument at the first action)."""
    import onnx

    from pih.export import OnnxPolicy

    model = onnx.load(str(trained["onnx"]["resnet+ft-feat"]))
    props = {p.key: p.value for p in model.metadata_props}
    env = json.loads(props["env_config"])
    env["scene"]["image_size"] = 64
    for name, changed, message in (
            ("nameless", {k: v for k, v in props.items() if k != "controller_name"}, "malformed pih metadata"),
            ("resized", {**props, "env_config": json.dumps(env)}, "the graph's image input is [60, 60, 3] per row "
                                                                   "and its metadata's env config says [64, 64, 3]")):
        del model.metadata_props[:]
        onnx.helper.set_model_props(model, changed)
        path = tmp_path / f"{name}.onnx"
        onnx.save(model, str(path))
        with pytest.raises(PihError, match=re.escape(message)):
            OnnxPolicy(path)


def test_the_onnx_policy_runs_without_torch(trained: dict) -> None:
    """The deployment side needs numpy and onnxruntime only (a robot computer need not install torch)."""
    import subprocess
    import sys

    script = ("import sys, numpy as np; from pih.export import OnnxPolicy; "
              f"p = OnnxPolicy({str(trained['onnx']['eef'])!r}); "
              "a = p.select_action({'ee': np.zeros(3, np.float32)}); "
              "print(a.shape, a.dtype, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(3,)", "float32", "False"]


def test_a_deployed_policy_uses_every_core_and_rollout_workers_one(trained: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """The control loop waits for its action, so ``OnnxPolicy`` takes every core it may run on
    (the latency target is met on 2 threads, not on 1); parallel rollout workers take one each."""
    import os

    from pih.export import OnnxSource, deployment_threads, session_options

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert deployment_threads() == 3
    assert session_options().intra_op_num_threads == 3
    assert session_options(threads=1).intra_op_num_threads == 1
    assert OnnxSource(trained["onnx"]["eef"]).threads == 1
    with pytest.raises(PihError, match="threads must be >= 1"):
        session_options(threads=0)


# ------------------------------------------------------------------ int8
def test_int8_export_is_calibrated_on_the_training_data_and_close_to_fp32(trained: dict, tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture) -> None:
    from pih.cli import main
    from pih.export import OnnxPolicy
    from pih.quantize import INT8_P99_TOLERANCE_MM, action_error, recorded_observations

    out = tmp_path / "int8.onnx"
    assert main(["export", "--checkpoint", str(trained["runs"]["resnet+ft-feat"]), "--out", str(out),
                 "--precision", "int8", "--closed-loop", "0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("int8: ") and "action error against fp32" in lines[-1]
    int8, fp32 = OnnxPolicy(out), OnnxPolicy(trained["onnx"]["resnet+ft-feat"])
    assert (int8.precision, fp32.precision) == ("int8", "fp32")
    assert int8.spec == fp32.spec and int8.env_config == fp32.env_config
    import onnx

    ops = {n.op_type for n in onnx.load(str(out)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops  # QDQ: the convolutions run in int8
    check = recorded_observations(trained["demos"], "test", int8.keys, 64)
    error = action_error(fp32, int8, check)
    assert 0 < error.p99_mm <= INT8_P99_TOLERANCE_MM  # reduced precision: close, not equal


class _Fixed:
    """A policy stub whose ``select_actions`` returns the given actions (N, 3) in metres."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions, dtype=np.float32)

    def select_actions(self, observations: dict) -> np.ndarray:
        return self.actions


def test_the_action_error_is_each_samples_largest_axis_in_millimetres() -> None:
    from pih.quantize import action_error

    reference = np.zeros((200, 3))
    candidate = reference.copy()
    candidate[:, 1] = np.linspace(0.0, 0.0002, 200)  # up to 0.2 mm on one axis
    candidate[7] = (-0.001, 0.0001, 0.0)             # 1 mm on another axis of one sample
    error = action_error(_Fixed(reference), _Fixed(candidate), {"image": np.zeros((200, 60, 60, 3), np.uint8)})
    per_sample = np.abs(candidate - reference).max(axis=1) * 1000.0
    assert error.samples == 200 and error.max_mm == pytest.approx(1.0)
    assert error.p99_mm == pytest.approx(float(np.percentile(per_sample, 99)))
    assert error.mean_mm == pytest.approx(float(per_sample.mean()))
    assert 0.19 < error.p99_mm < 0.21  # the 99th percentile: one sample's 1 mm does not decide it


def test_int8_calibrates_on_the_training_split_and_checks_on_the_test_split(
        trained: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pih.quantize as quantize

    reads, real = [], quantize.recorded_observations

    def spy(data: Path, split: str, keys: tuple[str, ...], count: int) -> dict:
        reads.append((split, count))
        return real(data, split, keys, count)

    monkeypatch.setattr(quantize, "recorded_observations", spy)
    quantize.quantize_policy(trained["onnx"]["resnet+ft-feat"], tmp_path / "int8.onnx", trained["demos"])
    assert reads == [("train", quantize.CALIBRATION_SAMPLES), ("test", quantize.CHECK_SAMPLES)]


def test_int8_weights_follow_the_cpus_int8_dot_product(tmp_path: Path) -> None:
    from pih.cpu import cpu_flags
    from pih.quantize import int8_weights

    assert int8_weights(frozenset({"avx2", "fma"})) == "uint8"  # saturating uint8 x int8 pair sums
    assert int8_weights(frozenset({"avx2", "avx512f", "avx512_vnni"})) == "int8"
    assert int8_weights(frozenset({"avx2", "avx_vnni"})) == "int8" and int8_weights(frozenset({"amx_int8"})) == "int8"
    assert int8_weights(frozenset()) == "uint8"  # unknown CPU: the kernels that cannot saturate
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512_vnni\n\nprocessor\t: 1\n")
    assert cpu_flags(info) == frozenset({"fpu", "sse2", "avx2", "avx512_vnni"})
    assert cpu_flags(tmp_path / "missing") == frozenset()


def _weight_initialisers(path: Path) -> dict[int, list[np.ndarray]]:
    """The quantised file's 8-bit weight initialisers by ONNX data type (INT8 or UINT8)."""
    import onnx
    from onnx import numpy_helper

    found: dict[int, list[np.ndarray]] = {}
    for t in onnx.load(str(path)).graph.initializer:
        if t.data_type in (onnx.TensorProto.INT8, onnx.TensorProto.UINT8) and len(t.dims) == 4:  # conv weights
            found.setdefault(t.data_type, []).append(numpy_helper.to_array(t))
    return found


def test_int8_weights_take_the_type_the_file_records(trained: dict, tmp_path: Path) -> None:
    """The export's default is this machine's choice, recorded in the file; the other choice reaches
    ONNX Runtime too: full-range signed weights (each output channel's largest reaches 127) or
    unsigned ones (each channel's farthest from the zero point 128 reaches 0 or 255), and a signed
    file warns on a CPU whose int8 kernels saturate."""
    import onnx

    from pih.export import OnnxPolicy
    from pih.quantize import int8_weights, quantize_int8, quantize_policy, recorded_observations

    ours = quantize_policy(trained["onnx"]["resnet+ft-feat"], tmp_path / "ours.onnx", trained["demos"])
    assert ours.weights == int8_weights() and f"{ours.weights} weights" in ours.line()
    other_type = {"int8": "uint8", "uint8": "int8"}[ours.weights]
    other = tmp_path / "other.onnx"
    fp32 = OnnxPolicy(trained["onnx"]["resnet+ft-feat"])
    quantize_int8(trained["onnx"]["resnet+ft-feat"], other, recorded_observations(trained["demos"], "train", fp32.keys, 32),
                  other_type)
    for path, weights in ((ours.out, ours.weights), (other, other_type)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            metadata = OnnxPolicy(path, threads=1).metadata
        assert metadata["int8_weights"] == weights
        saturates = weights == "int8" and int8_weights() == "uint8"  # the warning: re-export on this CPU
        assert any("saturate" in str(w.message) for w in caught) == saturates
        found = _weight_initialisers(path)
        want = onnx.TensorProto.INT8 if weights == "int8" else onnx.TensorProto.UINT8
        convolutions = 19 if metadata["int8_plan"] == "trunk-stem-fp32" else 20  # the trunk's (but its stem)
        assert list(found) == [want] and len(found[want]) == convolutions
        rows = [v.astype(np.int32).reshape(len(v), -1) for v in found[want]]  # (output channels, taps)
        if weights == "int8":  # symmetric per output channel: every channel reaches full scale
            assert all((np.abs(r).max(axis=1) == 127).all() for r in rows)
        else:  # per output channel around the zero point 128: every channel reaches 0 or 255
            assert all((np.abs(r - 128).max(axis=1) >= 127).all() for r in rows)
            assert min(int(r.min()) for r in rows) == 0 and max(int(r.max()) for r in rows) == 255
    with pytest.raises(ValueError, match="int8 weights are one of"):
        quantize_int8(trained["onnx"]["resnet+ft-feat"], tmp_path / "x.onnx", {}, "int7")


def test_int8_plans_quantise_the_image_trunk_alone_so_forces_beyond_the_demonstrations_pass(
        trained: dict, tmp_path: Path) -> None:
    """Static quantisation clamps every tensor it touches to the range calibration saw: the F/T
    input, the feature MLP, the head and the action stay fp32, so a force far beyond the
    demonstrations' moves the int8 policy's action as it moves fp32's."""
    import onnx

    from pih.export import OnnxPolicy
    from pih.quantize import INT8_P99_TOLERANCE_MM, action_error, quantize_int8, recorded_observations

    source = trained["onnx"]["resnet+ft-feat"]
    fp32 = OnnxPolicy(source)
    calibration = recorded_observations(trained["demos"], "train", fp32.keys, 32)
    check = recorded_observations(trained["demos"], "test", fp32.keys, 64)
    names = [n.name for n in onnx.load(str(source)).graph.node]
    stem = next(n for n in names if n.endswith("trunk/conv1/Conv"))
    files = {plan: tmp_path / f"{plan}.onnx" for plan in ("trunk", "trunk-stem-fp32")}
    quantised = {plan: quantize_int8(source, path, calibration, plan=plan) for plan, path in files.items()}
    assert quantised["trunk"] and all("/encoder/trunk/" in n for n in quantised["trunk"]) and stem in quantised["trunk"]
    assert quantised["trunk-stem-fp32"] == [n for n in quantised["trunk"] if n != stem]
    strong = {k: v.copy() for k, v in check.items()}
    strong["ft"] = check["ft"] * 20.0 + 30.0  # far outside the recorded forces (the calibration range)
    for plan, path in files.items():
        model = onnx.load(str(path))
        assert OnnxPolicy(path).metadata["int8_plan"] == plan
        floats = {t.name for t in model.graph.initializer if t.data_type == onnx.TensorProto.FLOAT}
        made_by = {o: n for n in model.graph.node for o in n.output}
        for node in model.graph.node:
            if node.op_type == "QuantizeLinear":  # only the trunk's tensors (and, plan 'trunk', its input image)
                producer = made_by.get(node.input[0])
                assert producer is None or "/encoder/" in producer.name, (plan, node.name)
            if node.op_type in ("Conv", "Gemm"):  # fp32 weights: the fully connected layers, and the stem but in 'trunk'
                in_fp32 = node.op_type == "Gemm" or (node.name == stem and plan != "trunk")
                assert (node.input[1] in floats) == in_fp32, (plan, node.name)
        assert made_by["action"].op_type == "Add"  # the denormalised action, not a dequantised one
        error = action_error(fp32, OnnxPolicy(path), check)
        assert 0 < error.p99_mm <= INT8_P99_TOLERANCE_MM
        int8 = OnnxPolicy(path)  # the same images: the F/T change's effect on the action, each way
        want = fp32.select_actions(strong) - fp32.select_actions(check)
        got = int8.select_actions(strong) - int8.select_actions(check)
        assert np.median(np.abs(want).max(axis=1)) > 1e-6  # the forces move the action
        assert np.abs(got - want).max() < 0.1 * np.abs(want).max(), (plan, np.abs(got - want).max(), np.abs(want).max())
    with pytest.raises(ValueError, match="unknown int8 plan"):
        quantize_int8(source, tmp_path / "x.onnx", calibration, plan="half")


def test_int8_export_keeps_the_first_plan_within_tolerance_and_refuses_when_none_is(
        trained: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """Each plan's check decides (its error scripted here): the first plan out of tolerance gives
    way to the next, which the file records; when every plan is out, one line names each plan's
    error, exit status 2, and a file already at --out stays as it was, even with --force."""
    import pih.quantize as quantize
    from pih.cli import main
    from pih.export import OnnxPolicy

    def scripted(*p99s: float):
        calls = iter(p99s)

        def fake(reference: object, candidate: object, observations: dict) -> quantize.ActionError:
            p99 = next(calls)
            return quantize.ActionError(p99 * 1.5, p99, p99 / 3, len(observations["image"]))
        return fake

    source, demos = trained["onnx"]["resnet+ft-feat"], trained["demos"]
    monkeypatch.setattr(quantize, "action_error", scripted(0.31, 0.15))
    summary = quantize.quantize_policy(source, tmp_path / "fallback.onnx", demos)
    assert summary.rejected == (("trunk", 0.31),) and summary.error.p99_mm == 0.15
    assert summary.plan == "trunk-stem-fp32" == OnnxPolicy(summary.out).metadata["int8_plan"]
    assert "but its first convolution" in summary.line() and "plan 'trunk' had p99 0.310 mm" in summary.line()

    monkeypatch.setattr(quantize, "action_error", scripted(quantize.INT8_P99_TOLERANCE_MM))  # at the limit: kept
    first = quantize.quantize_policy(source, tmp_path / "first.onnx", demos)
    assert first.rejected == () and first.plan == "trunk" and "first convolution" not in first.line()

    out = tmp_path / "deployed.onnx"
    out.write_bytes(b"the policy on the robot")
    monkeypatch.setattr(quantize, "action_error", scripted(0.56, 0.26))
    code = main(["export", "--checkpoint", str(trained["runs"]["resnet+ft-feat"]), "--out", str(out),
                 "--precision", "int8", "--force"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "0.560 mm (trunk), 0.260 mm (trunk-stem-fp32) > 0.2 mm" in err[0] and "keep fp32" in err[0]
    assert out.read_bytes() == b"the policy on the robot"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deployed.onnx", "fallback.onnx", "first.onnx"]


def test_an_int8_file_quantised_as_a_whole_graph_warns_that_it_clamps_forces(trained: dict, tmp_path: Path) -> None:
    import onnx

    from pih.export import OnnxPolicy
    from pih.quantize import quantize_int8, recorded_observations

    source = trained["onnx"]["resnet+ft-feat"]
    current = tmp_path / "current.onnx"
    quantize_int8(source, current, recorded_observations(trained["demos"], "train", ("image", "ft"), 16))
    model = onnx.load(str(current))
    kept = [p for p in model.metadata_props if p.key != "int8_plan"]  # as files before the plans were
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    older = tmp_path / "older.onnx"
    onnx.save(model, str(older))
    for path, warns in ((current, False), (older, True), (source, False)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            OnnxPolicy(path, threads=1)
        assert any("clamps the F/T input" in str(w.message) for w in caught) == warns, path


def test_the_closed_loop_check_pairs_the_two_files_rollouts_from_the_same_starts(trained: dict, tmp_path: Path) -> None:
    from pih.closed_loop_check import EVAL_SEED, closed_loop_check
    from pih.evaluate import EvalSettings, evaluate
    from pih.export import OnnxSource
    from pih.quantize import quantize_policy
    from pih.study import stats

    fp32 = trained["onnx"]["resnet+ft-feat"]
    int8 = quantize_policy(fp32, tmp_path / "int8.onnx", trained["demos"]).out
    settings = EvalSettings(episodes=6, hole="random", seed=EVAL_SEED, batch=6)  # goal independent: hole random

    def outcomes(path: Path) -> list[str]:
        return [e["outcome"] for e in evaluate(OnnxSource(Path(path)), settings)["episodes"]]

    def full(names: list[str]) -> np.ndarray:
        return np.array([[n == "full" for n in names]], float)

    def aborts(names: list[str]) -> float:
        return 100.0 * names.count("force_abort") / len(names)

    check = closed_loop_check(fp32, int8, episodes=6, workers=1)
    ref, new = outcomes(fp32), outcomes(int8)
    assert check.hole == "random" and check.effect == stats.paired_effect(full(new), full(ref))
    assert check.force_aborts == (aborts(ref), aborts(new))
    assert check.line().startswith("closed loop, 6 paired insertions (hole random, seed 1): ")

    # a candidate that behaves otherwise (it never moves): the check must see its rollouts, in the
    # candidate's place, not the reference's twice or the two swapped
    still = _standing_still(fp32, tmp_path / "still.onnx")
    check = closed_loop_check(fp32, still, episodes=6, workers=1)
    stood = outcomes(still)
    assert aborts(stood) != aborts(ref)  # the data can tell the files apart
    assert check.force_aborts == (aborts(ref), aborts(stood))
    assert check.effect == stats.paired_effect(full(stood), full(ref))
    assert check.effect.a_full == 100.0 * float(full(stood).mean())
    assert check.effect.b_full == 100.0 * float(full(ref).mean())


def _standing_still(source: Path, out: Path) -> Path:
    """A copy of the exported file ``source`` whose action is always zero (its graph's output times
    0); the metadata is kept."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(str(source))
    graph = model.graph
    name = graph.output[0].name
    graph.initializer.append(numpy_helper.from_array(np.zeros(3, np.float32), "still/zero"))
    for node in graph.node:
        node.output[:] = [o + "/raw" if o == name else o for o in node.output]
    graph.node.append(helper.make_node("Mul", [name + "/raw", "still/zero"], [name], name="still/Mul"))
    onnx.save(model, str(out))
    return out


def test_the_closed_loop_verdict_keeps_a_loss_of_3_points_and_says_what_it_measured() -> None:
    from pih.closed_loop_check import MARGIN_POINTS, ClosedLoopCheck
    from pih.study import stats

    fp32 = np.ones((1, 100))

    def check(lost: int) -> ClosedLoopCheck:
        int8 = np.concatenate([np.zeros(lost), np.ones(100 - lost)])[None]
        return ClosedLoopCheck(stats.paired_effect(int8, fp32), "random", (40.0, 57.0))

    assert MARGIN_POINTS == 3.0
    kept, refused = check(3), check(4)
    assert kept.effect.effect == -3.0 and kept.passed and kept.line().endswith(": kept")
    assert refused.effect.effect == -4.0 and not refused.passed
    assert refused.line().endswith(": more than 3 points lost")
    line = kept.line()
    assert "fp32 100.0 %, int8 97.0 %, int8 - fp32 -3.0 points" in line and "force aborts 40.0 -> 57.0 %" in line


def test_an_int8_file_that_loses_in_closed_loop_is_not_written(trained: dict, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch,
                                                               capsys: pytest.CaptureFixture) -> None:
    """The int8 file reaches --out only when the closed-loop check keeps it (its result scripted
    here, from the paired outcomes of a 1.4-like loss and of a tie); --closed-loop 0 skips it."""
    import pih.closed_loop_check as gate
    from pih.cli import main
    from pih.export import OnnxPolicy
    from pih.study import stats

    calls = []

    def scripted(fp32_full: list[int], int8_full: list[int]):
        def check(reference: Path, candidate: Path, episodes: int = 100, **_: object) -> gate.ClosedLoopCheck:
            assert OnnxPolicy(reference).precision == "fp32" and OnnxPolicy(candidate).precision == "int8"
            calls.append(episodes)
            effect = stats.paired_effect(np.array([int8_full], float), np.array([fp32_full], float))
            return gate.ClosedLoopCheck(effect, "random", (40.0, 57.0))
        return check

    argv = ["export", "--checkpoint", str(trained["runs"]["resnet+ft-feat"]), "--precision", "int8", "--force"]
    out = tmp_path / "robot.onnx"
    out.write_bytes(b"the policy on the robot")
    monkeypatch.setattr(gate, "closed_loop_check", scripted([1] * 6 + [0] * 4, [1, 1, 0, 0, 0, 0, 0, 0, 0, 0]))
    assert main([*argv, "--out", str(out), "--closed-loop", "10"]) == 2
    printed, err = capsys.readouterr()
    assert "int8 - fp32 -40.0 points" in printed.splitlines()[-1] and "more than 3 points lost" in printed
    assert len(err.strip().splitlines()) == 1 and "loses in closed loop: -40.0 points" in err and "keep fp32" in err
    assert out.read_bytes() == b"the policy on the robot" and calls == [10]

    monkeypatch.setattr(gate, "closed_loop_check", scripted([1, 0] * 5, [0, 1] * 5))
    assert main([*argv, "--out", str(out)]) == 0  # the default: 100 insertions
    assert calls == [10, 100] and OnnxPolicy(out).precision == "int8"
    assert ": kept" in capsys.readouterr().out
    assert main([*argv, "--out", str(tmp_path / "unchecked.onnx"), "--closed-loop", "0"]) == 0 and calls == [10, 100]
    for bad, message in ((["--closed-loop", "-1"], "--closed-loop must be 0"),
                         (["--precision", "fp32", "--closed-loop", "10"], "checks an int8 file")):
        assert main([*argv, "--out", str(tmp_path / "x.onnx"), *bad]) == 2
        assert message in capsys.readouterr().err and not (tmp_path / "x.onnx").exists()


def test_int8_export_of_a_controller_without_an_image_is_refused_in_one_line(trained: dict, tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture) -> None:
    from pih.cli import main

    out = tmp_path / "eef.int8.onnx"
    code = main(["export", "--checkpoint", str(trained["runs"]["eef"]), "--out", str(out), "--precision", "int8"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no image encoder" in err[0] and "keep fp32" in err[0]
    assert f"{trained['runs']['eef']}: the controller eef" in err[0], "the refusal names the checkpoint given"
    assert not out.exists() and not list(tmp_path.iterdir())


def test_int8_export_without_its_demonstrations_is_one_line_and_writes_nothing(trained: dict, tmp_path: Path,
                                                                              capsys: pytest.CaptureFixture) -> None:
    from pih.cli import main

    out = tmp_path / "int8.onnx"
    code = main(["export", "--checkpoint", str(trained["runs"]["resnet+ft-feat"]), "--out", str(out),
                 "--precision", "int8", "--calibration-data", str(tmp_path / "missing.hdf5")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "int8 calibration needs the demonstrations" in err[0]
    assert not out.exists() and not list(tmp_path.iterdir())


def test_int8_export_refuses_a_recorded_demonstration_path_that_now_names_another_file(
        trained: dict, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """config.json records ``--data`` as the training typed it, so from another folder (or after the
    file was replaced) that path can name another file: the export checks its fingerprint and refuses
    in one line instead of calibrating on other data."""
    from pih.cli import main

    run = tmp_path / "run"
    shutil.copytree(trained["runs"]["resnet+ft-feat"], run)
    config = json.loads((run / "config.json").read_text())
    other = tmp_path / "other.hdf5"
    shutil.copyfile(trained["demos"], other)
    with open(other, "ab") as f:
        f.write(b"\0")  # another file (another fingerprint) under the recorded path
    config["dataset"]["path"] = str(other)
    (run / "config.json").write_text(json.dumps(config))
    out = tmp_path / "int8.onnx"
    code = main(["export", "--checkpoint", str(run), "--out", str(out), "--precision", "int8", "--closed-loop", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is not the demonstration file" in err[0] and "--calibration-data" in err[0]
    assert not out.exists()
