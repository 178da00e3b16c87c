"""Action chunking (``pih train --chunk H``): the chunked head, its masked loss, the two executors,
H = 1 being today's controller byte for byte, and the round trip checkpoint -> export -> rollout."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

import pih.train as train_mod
from pih.cli import main
from pih.errors import PihError
from pih.evaluate import CheckpointSource, EvalSettings, evaluate
from pih.policies.chunking import CHUNK_EXECUTIONS, ChunkedPolicy, ChunkSpec, ensemble_weights, make_executor
from pih.policies.controllers import build_net
from pih.policies.losses import windows
from pih.policies.policy import Policy
from pih.policies.registry import get_controller
from pih.train import TrainConfig, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FAST = dict(epochs=2, batch_size=64, encoder_weights="random")
TOLERANCE = 1e-5
"""Largest |ONNX - PyTorch| difference, metres (as tests/test_export.py)."""


# ------------------------------------------------------------------ the head
def _stats(n: int = 40) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"image": torch.randn(n, 512, generator=g).relu(), "ft": torch.randn(n, 6, generator=g),
            "ee": torch.randn(n, 3, generator=g) * 0.01, "action": torch.randn(n, 3, generator=g) * 1e-3}


@pytest.mark.parametrize("chunk", [1, 4])
def test_the_head_predicts_h_actions(chunk: int) -> None:
    net = build_net(get_controller("resnet+ft-feat"), seed=0, chunk=chunk)
    stats = _stats()
    net.fit_normalizers(stats)
    with torch.no_grad():
        out = net(stats["image"][:5], stats["ft"][:5], None)
        raw = net.head(torch.cat([net.norms["image"](stats["image"][:5]),
                                  net.feature_mlp(net.norms["ft"](stats["ft"][:5]))], dim=-1))
    assert out.shape == ((5, 3) if chunk == 1 else (5, chunk, 3))
    assert net.head[-1].out_features == 3 * chunk
    steps = raw.reshape(5, chunk, 3)  # action k of the chunk: columns 3k..3k+2, through the action normaliser
    torch.testing.assert_close(out.reshape(5, chunk, 3), net.norms["action"].inverse(steps))


def test_a_chunk_of_one_is_todays_network() -> None:
    spec = get_controller("resnet+ee+ft-feat")
    a, b = build_net(spec, seed=3).state_dict(), build_net(spec, seed=3, chunk=1).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------ the loss
def test_chunk_loss_on_two_episodes_is_masked_at_their_ends() -> None:
    """Episodes of 3 and 2 steps, labels a = 1, 2, 3 | 10, 20 mm along x; every row predicts the
    chunk (1, 2, 3) mm along x and 1 mm along y. Row losses, mean over the valid steps (mm^2):
    (0+0+0)/3+1, (1+1)/2+1, 4+1 | (81+324)/2+1, 361+1."""
    mm = 1e-3
    actions = torch.tensor([[1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0], [20, 0, 0]], dtype=torch.float32) * mm
    split = train_mod.SplitTensors(None, None, None, actions, *windows(torch.tensor([3, 2]), 3))
    chunk = torch.tensor([[1, 1, 0], [2, 1, 0], [3, 1, 0]], dtype=torch.float32) * mm

    def model(x, ft, ee):
        return chunk.expand(5, 3, 3)

    rows = torch.arange(5)
    losses = train_mod.batch_loss(model, split, rows, 3, None)
    torch.testing.assert_close(losses, torch.tensor([1.0, 2.0, 5.0, 203.5, 362.0]), rtol=1e-5, atol=1e-4)
    assert float(losses.mean()) == pytest.approx(114.7, rel=1e-5)
    one_step = train_mod.batch_loss(model, split, rows, 1, None)  # the chunk's first action against a_t
    torch.testing.assert_close(one_step, torch.tensor([1.0, 2.0, 5.0, 82.0, 362.0]), rtol=1e-5, atol=1e-4)


# ------------------------------------------------------------------ execution
def _chunk(episode: int, step: int, size: int = 3) -> np.ndarray:
    """The chunk episode ``episode`` predicts at ``step``: action k is (v, -v, 0), v = 100 e + 10 t + k."""
    v = 100.0 * episode + 10.0 * step + np.arange(size)
    return np.stack([v, -v, np.zeros(size)], axis=1).astype(np.float32)


def test_temporal_ensembling_weighs_every_valid_prediction_as_act() -> None:
    """H = 3, M = ln 2: weights 1, 1/2, 1/4 (oldest first), normalised. The action of step t is the
    weighted mean of chunk(t-2)[2], chunk(t-1)[1], chunk(t)[0] where they exist."""
    executor = make_executor(ChunkSpec(3, "ensemble", math.log(2.0)))
    np.testing.assert_allclose(ensemble_weights(3, math.log(2.0)), np.array([1, 0.5, 0.25]) / 1.75)
    for e in (0, 1):
        executor.reset(e)
    want_x = [0.0, (1 + 0.5 * 10) / 1.5, (2 + 0.5 * 11 + 0.25 * 20) / 1.75, (12 + 0.5 * 21 + 0.25 * 30) / 1.75]
    for t, x in enumerate(want_x):
        order = [0, 1] if t != 2 else [1, 0]  # rows are keyed by episode, not by position
        got = executor.act(order, lambda rows: np.stack([_chunk(order[r], t) for r in rows]))
        assert got.shape == (2, 3) and got.dtype == np.float32
        for row, e in enumerate(order):
            np.testing.assert_allclose(got[row], [100 * e + x, -(100 * e + x), 0.0], rtol=1e-6)
    executor.reset(0)  # episode 0 starts again: only its new prediction counts; episode 1 goes on
    got = executor.act([0, 1], lambda rows: np.stack([_chunk(0, 7), _chunk(1, 4)]))
    np.testing.assert_array_equal(got[0], _chunk(0, 7)[0])
    np.testing.assert_allclose(got[1, 0], 100 + (22 + 0.5 * 31 + 0.25 * 40) / 1.75, rtol=1e-6)  # chunks of t = 2, 3, 4


def test_the_default_execution_is_ensembling_spread_as_acts_over_ten_steps() -> None:
    """README: ``--chunk-exec ensemble`` by default, decay 0.1 per step, so the oldest of 10
    predictions weighs exp(0.9) = 2.46 times the newest (ACT's 0.01 over 100 steps)."""
    spec = ChunkSpec(10)
    assert spec.execution == "ensemble"
    w = ensemble_weights(10, spec.decay)
    assert w[0] / w[-1] == pytest.approx(math.exp(0.9)) and np.all(np.diff(w) < 0)


PROPERTY = settings(max_examples=40, deadline=None, derandomize=True, database=None)


@PROPERTY
@given(st.integers(1, 12), st.floats(allow_nan=False, allow_infinity=False))
@example(3, -1e308)
def test_ensemble_weights_are_finite_normalised_and_ordered_for_any_finite_decay(count: int, decay: float) -> None:
    """Any finite M gives weights >= 0 summing to 1, falling from the oldest when M > 0, rising when
    M < 0, equal when M = 0 (the example: M = -1e308 overflowed to inf - inf, NaN weights)."""
    w = ensemble_weights(count, decay)
    assert w.shape == (count,) and np.isfinite(w).all() and (w >= 0).all() and w.sum() == pytest.approx(1.0)
    steps = np.diff(w)
    assert (steps <= 0).all() if decay > 0 else (steps >= 0).all() if decay < 0 else np.allclose(w, 1 / count)


@PROPERTY
@given(st.integers(1, 4), st.sampled_from(CHUNK_EXECUTIONS),
       st.lists(st.sets(st.integers(0, 3), min_size=1), max_size=12))
def test_an_episode_acts_the_same_whichever_episodes_share_its_batch(size: int, execution: str,
                                                                     batches: list[set[int]]) -> None:
    """The executors keep their state by episode index: the actions of an episode are those it gets
    running alone, however the running episodes are batched, ordered and interleaved."""
    spec = ChunkSpec(size, execution, -0.3)
    shared, steps = make_executor(spec), {e: 0 for e in range(4)}
    got: dict[int, list[np.ndarray]] = {e: [] for e in range(4)}
    for e in range(4):
        shared.reset(e)
    for t, batch in enumerate(batches):
        order = sorted(batch, reverse=t % 2 == 1)
        actions = shared.act(order, lambda rows: np.stack([_chunk(order[r], steps[order[r]], size) for r in rows]))
        for row, e in enumerate(order):
            got[e].append(actions[row])
            steps[e] += 1
    for e, actions in got.items():
        alone = make_executor(spec)
        alone.reset(e)
        for t, action in enumerate(actions):
            np.testing.assert_array_equal(alone.act([e], lambda rows: _chunk(e, t, size)[None]), action[None])


def test_a_chunk_of_one_is_executed_as_predicted() -> None:
    executor = make_executor(ChunkSpec(1))
    executor.reset(0)
    prediction = np.array([[[1e-3, -2e-4, 3.3e-7]]], np.float32)
    np.testing.assert_array_equal(executor.act([0], lambda rows: prediction), prediction[:, 0])


def test_receding_horizon_replays_a_chunk_then_predicts_again() -> None:
    """H = 3: a network call at steps 0, 3, 6 of each episode, on the rows that need one only;
    episode 1 starts a step later, so it is predicted alone."""
    calls: list[list[int]] = []
    step = {"t": 0}

    def predict(obs):
        episodes = obs["ee"][:, 0].astype(int).tolist()
        calls.append(episodes)
        return np.stack([_chunk(e, step["t"]) for e in episodes])

    policy = ChunkedPolicy(predict, ("ee",), ChunkSpec(3, "receding"))
    policy.reset(0, {}, {})
    started = {0: 0}
    for t in range(7):
        step["t"] = t
        if t == 1:
            policy.reset(1, {}, {})
            started[1] = 1
        running = sorted(started)
        obs = {"ee": np.array([[e, 0.0, 0.0] for e in running], np.float32)}
        got = policy.act(obs, running)
        for row, e in enumerate(running):
            age = t - started[e]
            np.testing.assert_array_equal(got[row], _chunk(e, t - age % 3)[age % 3])
    assert calls == [[0], [1], [0], [1], [0]]  # at t = 0, 1, 3, 4, 6; none at t = 2 and 5
    with pytest.raises(PihError, match="before it was reset"):
        policy.act({"ee": np.zeros((1, 3), np.float32)}, [5])


def test_chunk_spec_round_trips_and_rejects_nonsense() -> None:
    for spec in (ChunkSpec(), ChunkSpec(4, "ensemble", 0.3), ChunkSpec(2, "receding")):
        assert ChunkSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    assert ChunkSpec.from_dict(None) == ChunkSpec(1)
    assert "decay" not in ChunkSpec(2, "receding").to_dict()
    for bad in (dict(size=0), dict(execution="average"), dict(decay=math.inf)):
        with pytest.raises(ValueError):
            ChunkSpec(**bad)


# ------------------------------------------------------------------ H = 1 is today's controller
def test_chunk_one_leaves_weights_config_and_policy_as_they_were(real_demos: Path, tmp_path: Path) -> None:
    plain = train(TrainConfig(data=real_demos, controller="resnet+ft", out=tmp_path / "plain", **FAST), progress=False)
    argv = ["train", "--data", str(real_demos), "--controller", "resnet+ft", "--out", str(tmp_path / "one"),
            "--epochs", "2", "--batch-size", "64", "--encoder-weights", "random", "--chunk", "1", "--quiet"]
    assert main(argv) == 0
    one = tmp_path / "one"
    assert (one / "model.safetensors").read_bytes() == (plain / "model.safetensors").read_bytes()
    configs = [json.loads((run / "config.json").read_text()) for run in (plain, one)]
    for config in configs:
        config["train_config"].pop("out")
        config["encoder"].pop("store")  # (each run keeps its frozen encoder in its own folder)
        assert "chunking" not in config and "chunk" not in config["loss"]
        assert not {"chunk", "chunk_exec", "chunk_decay"} & set(config["train_config"])
    assert configs[0] == configs[1]
    assert "chunking" not in json.loads((one / "summary.json").read_text())
    assert Policy.load(one).chunking == ChunkSpec(1)
    assert type(CheckpointSource(one).load()).__name__ == "_CheckpointPolicy"  # today's stateless path


def test_a_chunked_eef_is_refused_as_the_rollout_model(real_demos: Path, tmp_path: Path) -> None:
    eef = train(TrainConfig(data=real_demos, controller="eef", out=tmp_path / "eef", chunk=2, epochs=1), progress=False)
    with pytest.raises(PihError, match="chunked head"):
        train(TrainConfig(data=real_demos, controller="eef", out=tmp_path / "k2", horizon=2, eef=eef, epochs=1),
              progress=False)


# ------------------------------------------------------------------ the round trip
@pytest.fixture(scope="module")
def chunked(real_demos: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Two tiny H = 3 ``resnet+ft`` runs (ensemble with M = 0.5, receding), each exported to ONNX."""
    from pih.export import export

    root = tmp_path_factory.mktemp("chunked")
    out = {}
    for name, extra in {"ensemble": dict(chunk_decay=0.5), "receding": dict(chunk_exec="receding")}.items():
        run = train(TrainConfig(data=real_demos, controller="resnet+ft", out=root / name, chunk=3, **FAST, **extra),
                    progress=False)
        out[name] = (run, export(run, root / f"{name}.onnx").out)
    return out


@pytest.mark.parametrize("name, spec", [("ensemble", ChunkSpec(3, "ensemble", 0.5)),
                                        ("receding", ChunkSpec(3, "receding"))])
def test_the_chunk_round_trips_through_the_checkpoint_and_the_export(chunked: dict, name: str, spec: ChunkSpec) -> None:
    import onnx

    from pih.export import OnnxPolicy, check_inputs

    run, onnx_file = chunked[name]
    config = json.loads((run / "config.json").read_text())
    assert config["chunking"] == spec.to_dict() and config["loss"]["chunk"] == 3
    assert config["train_config"]["chunk"] == 3 and config["train_config"]["chunk_exec"] == name
    assert config["train_config"]["chunk_decay"] == (0.5 if name == "ensemble" else None)
    assert json.loads((run / "summary.json").read_text())["chunking"] == spec.to_dict()
    policy, onnx_policy = Policy.load(run), OnnxPolicy(onnx_file)
    assert policy.chunking == onnx_policy.chunking == spec
    props = {p.key: p.value for p in onnx.load(str(onnx_file)).metadata_props}
    assert json.loads(props["chunking"]) == onnx_policy.metadata["chunking"] == spec.to_dict()
    output = onnx.load(str(onnx_file)).graph.output[0].type.tensor_type.shape.dim
    assert output[0].dim_param and [d.dim_value for d in output[1:]] == [3, 3]
    obs = check_inputs(policy.spec, (60, 60, 3), batch=7, seed=4)
    want, got = policy.select_actions(obs), onnx_policy.select_actions(obs)
    assert want.shape == got.shape == (7, 3, 3)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCE)
    assert np.ptp(want[:, :, 0]) > 10 * TOLERANCE, "chunks barely vary: the comparison would prove nothing"


def test_the_exported_file_states_its_inputs_and_its_chunk_shape(chunked: dict) -> None:
    """The file's own description (metadata ``units`` and the model's doc string) gives each input
    its shape and the output the graph's (B, H, 3); catches ``ee`` described as the chunk, and a
    ``units`` that still says (B,3) for a chunked head."""
    import onnx

    model = onnx.load(str(chunked["ensemble"][1]))
    props = {p.key: p.value for p in model.metadata_props}
    h, dim = [d.dim_value for d in model.graph.output[0].type.tensor_type.shape.dim[1:]]
    assert (h, dim) == (3, 3)
    for text in (props["units"], model.doc_string):
        inputs, _, output = text.partition(" -> ")
        assert "ft float32 N, N*m (B,6)" in inputs and "ee float32 m base frame (B,3)" in inputs
        assert output == f"action float32 m base frame chunk of the next {h} actions (B,{h},{dim})"
        assert "chunk" not in inputs


@pytest.mark.parametrize("name", ["ensemble", "receding"])
def test_checkpoint_and_onnx_file_execute_the_chunk_identically(chunked: dict, name: str, tmp_path: Path) -> None:
    from pih.export import OnnxSource

    run, onnx_file = chunked[name]
    assert isinstance(CheckpointSource(run).load(), ChunkedPolicy)
    settings = EvalSettings(episodes=2, hole="fixed", seed=3, batch=2, max_steps=7, trace="all")
    torch_record = evaluate(CheckpointSource(run), settings)
    if name == "ensemble":  # through `pih eval --onnx`
        out = tmp_path / "onnx.json"
        assert main(["eval", "--onnx", str(onnx_file), "--episodes", "2", "--hole", "fixed", "--seed", "3",
                     "--batch", "2", "--max-steps", "7", "--trace", "--workers", "1", "--json", str(out),
                     "--no-progress"]) == 0
        onnx_record = json.loads(out.read_text())
    else:
        onnx_record = evaluate(OnnxSource(onnx_file), settings)
    for a, b in zip(onnx_record["episodes"], torch_record["episodes"]):
        assert a["steps"] == b["steps"] == 7 and a["outcome"] == b["outcome"]
        np.testing.assert_allclose(a["trace"]["commanded"], b["trace"]["commanded"], rtol=0, atol=TOLERANCE * 1e3)
        np.testing.assert_allclose(a["ee"], b["ee"], rtol=0, atol=TOLERANCE)
    commanded = np.array(torch_record["episodes"][0]["trace"]["commanded"])
    assert np.ptp(commanded, axis=0).max() > 1e-3, "actions barely vary: the comparison would prove nothing"


def test_closed_loop_executes_acts_ensemble_of_the_networks_own_chunks(chunked: dict) -> None:
    """Two episodes in lockstep through the evaluation loop: the action executed at step t is, by
    hand, sum_i w_i chunk_{t-n+1+i}[n-1-i] over the n = min(t+1, H) chunks the network (reloaded,
    eager) predicts from that episode's observations, w_i = exp(-0.5 i) normalised, oldest first."""
    from pih.evaluate import run_chunk

    run, _ = chunked["ensemble"]
    source, net = CheckpointSource(run), Policy.load(run)
    inner, seen = source.load(), []

    class Recorder:
        keys = inner.keys

        def reset(self, episode, obs, info):
            inner.reset(episode, obs, info)

        def act(self, obs, episodes):
            actions = inner.act(obs, episodes)
            seen.append((list(episodes), {k: np.array(v) for k, v in obs.items()}, actions.copy()))
            return actions

    settings = EvalSettings(episodes=2, hole="fixed", seed=3, batch=2, max_steps=7)
    run_chunk(Recorder(), source.env_config(), [0, 1], settings)
    chunks: dict[int, list[np.ndarray]] = {0: [], 1: []}
    newest_first = []
    for episodes, obs, actions in seen:
        predicted = net.select_actions(obs)  # (B, 3, 3), independent of the executor
        for row, e in enumerate(episodes):
            chunks[e].append(predicted[row].astype(np.float64))
            t, n = len(chunks[e]) - 1, min(len(chunks[e]), 3)
            w = np.exp(-0.5 * np.arange(n))
            want = sum(w[i] * chunks[e][t - n + 1 + i][n - 1 - i] for i in range(n)) / w.sum()
            np.testing.assert_allclose(actions[row], want, rtol=0, atol=1e-7, err_msg=f"episode {e} step {t}")
            newest_first.append(np.abs(actions[row] - predicted[row, 0]).max())
    assert len(chunks[0]) == len(chunks[1]) == 7
    assert max(newest_first) > 1e-5, "ensemble equals the newest chunk's first action: the check would prove nothing"
