"""Every artefact records what produced it: its config and seed, the pih, mujoco and torch versions
(where that package produced it) and the git commit of the code (where there is one).

Artefacts: the demonstration file, a run folder (``config.json`` and the metadata of
``model.safetensors``), an evaluation record, an exported ONNX file and the image-feature cache.
``results.json`` of a study is checked in ``tests/test_reproduce.py`` (its study fixture is the
suite's one smoke run).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any, Iterator

import h5py
import mujoco
import pytest
import torch

import pih
from pih.provenance import git_commit, provenance, torch_version

pytestmark = pytest.mark.usefixtures("one_torch_thread")

VERSIONS = {"pih_version": pih.__version__, "mujoco_version": mujoco.__version__, "torch_version": torch.__version__}


def _check(record: dict, *, torch_needed: bool = True, cpu_needed: bool = True) -> None:
    """``record`` (a provenance dict) names this code and these package versions."""
    for key, value in VERSIONS.items():
        if key == "torch_version" and not torch_needed:
            continue
        assert record.get(key) == value, f"{key}: {record.get(key)!r} != {value!r}"
    assert "git_commit" in record
    assert record["git_commit"] == git_commit()
    if cpu_needed:  # a demonstration file records the physics' versions only
        from pih.cpu import describe

        assert record["cpu"] == describe()  # whose kernels made the numbers


def _head() -> str | None:
    proc = subprocess.run(["git", "-C", str(Path(pih.__file__).parents[2]), "rev-parse", "HEAD"],
                          capture_output=True, text=True)
    return proc.stdout.strip() if proc.returncode == 0 else None


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real collection (2 expert episodes, seed 5)."""
    from pih.data.demos import collect

    return collect(tmp_path_factory.mktemp("prov-data") / "demos.hdf5", 2, seed=5, workers=1, progress=False).out


@pytest.fixture(scope="module")
def run(real_demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from pih.train import TrainConfig, train

    root = tmp_path_factory.mktemp("prov-run")
    return train(TrainConfig(data=real_demos, controller="eef", out=root / "eef", seed=3, epochs=2), progress=False)


def test_git_commit_is_the_checkout_head_marked_dirty_when_changed() -> None:
    head = _head()
    if head is None:
        assert git_commit() is None
        pytest.skip("not a git checkout")
    assert git_commit() in (head, head + "+dirty")


def test_torch_version_is_found_without_importing_torch() -> None:
    code = ("import sys; from pih.provenance import provenance; p = provenance(); "
            "print(p['torch_version']); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == [torch.__version__, "False"], "torch's full version (build label included), torch not imported"
    assert torch_version() == torch.__version__


def test_demonstration_file_records_settings_seed_versions_and_commit(demos: Path) -> None:
    with h5py.File(demos, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    assert attrs["seed"] == 5 and attrs["episodes"] == 2 and attrs["hole"] == "fixed"
    assert json.loads(attrs["env_config"])["scene"]["clearance"] == 0.0007
    assert "press_depth" in json.loads(attrs["expert_config"])
    assert attrs.get("git_commit") == git_commit()  # absent only outside a git checkout
    # collection runs MuJoCo, not torch: the file names the versions of what produced it
    _check({**attrs, "git_commit": attrs.get("git_commit")}, torch_needed=False, cpu_needed=False)


def test_run_folder_config_records_config_seed_dataset_versions_and_commit(run: Path) -> None:
    config = json.loads((run / "config.json").read_text())
    assert config["train_config"]["seed"] == 3 and config["train_config"]["epochs"] == 2
    assert config["train_config"]["controller"] == "eef"
    assert len(config["dataset"]["fingerprint"]) == 64
    assert config["env_config"]["scene"]["image_size"] == 60
    _check(config["provenance"])


def _model_metadata(path: Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return f.metadata()


def test_model_weights_carry_their_own_provenance(run: Path) -> None:
    """A model.safetensors copied out of its run folder still says what produced it."""
    meta = _model_metadata(run / "model.safetensors")
    assert list(meta) == ["pih"], "one metadata key: safetensors writes several in hash order"
    info = json.loads(meta["pih"])
    config = json.loads((run / "config.json").read_text())
    assert info["format"] == "pih-run" and info["controller"] == "eef"
    paths_and_flags = ("data", "out", "resume", "force", "encoder_store")
    assert info["train_config"] == {k: v for k, v in config["train_config"].items() if k not in paths_and_flags}
    assert info["train_config"]["seed"] == 3
    assert info["dataset_fingerprint"] == config["dataset"]["fingerprint"]
    _check(info["provenance"])


def test_identical_trainings_write_identical_weight_files(run: Path, tmp_path: Path) -> None:
    """With one metadata key, the bytes (not only the tensors) of two identical runs agree."""
    import dataclasses

    from pih.train import TrainConfig, train

    config = json.loads((run / "config.json").read_text())["train_config"]
    cfg = TrainConfig(**{k: v for k, v in config.items() if k not in ("resume", "force")})
    again = train(dataclasses.replace(cfg, out=tmp_path / "again"), progress=False)
    assert (again / "model.safetensors").read_bytes() == (run / "model.safetensors").read_bytes()


def test_evaluation_record_records_settings_seed_env_versions_and_commit(run: Path) -> None:
    from pih.evaluate import CheckpointSource, EvalSettings, evaluate

    record = evaluate(CheckpointSource(run), EvalSettings(episodes=1, hole="fixed", seed=4, max_steps=2))
    assert record["seed"] == 4 and record["settings"]["seed"] == 4 and record["settings"]["max_steps"] == 2
    assert record["env_config"]["scene"]["image_size"] == 60 and record["checkpoint"] == str(run)
    _check(record["provenance"])


def test_pih_eval_with_workers_records_torch_although_only_the_workers_import_it(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    subprocess.run([sys.executable, "-m", "pih.cli", "eval", "--checkpoint", str(run), "--episodes", "2", "--batch",
                    "1", "--workers", "2", "--max-steps", "2", "--json", str(out), "--no-progress"],
                   check=True, capture_output=True, timeout=300)
    record = json.loads(out.read_text())
    assert record["timing"]["workers"] == 2
    _check(record["provenance"])


def test_onnx_file_records_the_run_config_seed_and_both_provenances(run: Path, tmp_path: Path) -> None:
    from pih.export import OnnxPolicy, export

    path = export(run, tmp_path / "eef.onnx").out
    meta = OnnxPolicy(path).metadata
    source = meta["provenance"]
    config = json.loads((run / "config.json").read_text())
    assert source["train_config"] == config["train_config"] and source["train_config"]["seed"] == 3
    assert source["dataset_fingerprint"] == config["dataset"]["fingerprint"]
    assert meta["env_config"] == config["env_config"]
    _check(source["trained_with"])
    _check(source["exported_with"])


def _flatten(value: Any) -> Iterator[tuple[str, Any]]:
    """Every (key, value) pair in nested mappings, JSON strings decoded."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            return
    if isinstance(value, dict):
        for k, v in value.items():
            yield k, v
            yield from _flatten(v)


def test_feature_cache_records_weights_dataset_versions_and_commit(real_demos: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from pih.data import features
    from pih.policies.encoders import resolve_encoder_weights

    monkeypatch.setenv("PIH_CACHE_DIR", str(tmp_path / "cache"))
    data = real_demos
    weights = resolve_encoder_weights("random")
    fingerprint = features.dataset_fingerprint(data)
    features.image_features(data, weights, fingerprint=fingerprint, progress=False)
    meta = dict(_flatten(_model_metadata(features.feature_cache_path(fingerprint, weights))))
    assert meta.get("weights_id") == weights.weights_id and "arch" in meta
    assert fingerprint in json.dumps(meta), "the dataset's fingerprint"
    assert {k: meta.get(k) for k in VERSIONS if k != "mujoco_version"} == {
        k: v for k, v in VERSIONS.items() if k != "mujoco_version"}
    assert meta.get("git_commit") == git_commit()


def _git_commit_of_a_copy(root: Path) -> str | None:
    """git_commit() of a fresh copy of pih/provenance.py placed at ``root/src/pih`` (it reads the
    checkout two folders above its file)."""
    import importlib.util

    import pih.provenance

    target = root / "src" / "pih" / "provenance.py"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(Path(pih.provenance.__file__).read_text())
    spec = importlib.util.spec_from_file_location(f"provenance_copy_{abs(hash(str(root)))}", target)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.git_commit()


def test_git_commit_is_marked_dirty_exactly_when_a_tracked_file_changed(tmp_path: Path) -> None:
    """A constructed checkout: clean -> the commit; an untracked file -> still the commit; a
    tracked file changed -> ``+dirty``; no checkout -> None."""
    assert _git_commit_of_a_copy(tmp_path / "plain") is None
    repo = tmp_path / "repo"
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    _git_commit_of_a_copy(repo)
    (repo / "README.md").write_text("committed")
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "x"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert _git_commit_of_a_copy(repo) == head
    (repo / "notes.txt").write_text("untracked")
    assert _git_commit_of_a_copy(repo) == head
    (repo / "README.md").write_text("changed")
    assert _git_commit_of_a_copy(repo) == head + "+dirty"
