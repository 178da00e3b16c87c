"""The demonstration format: episode recording, shards, splits, HDF5 round trip, validation, hash."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pih  # noqa: F401  (registers the env)
from pih.data.demos import content_hash, load_split, open_demos, run_expert_episode
from pih.data.episodes import episode_seed, make_env, make_expert
from pih.data.hdf5 import root_attrs, write_demos
from pih.data.schema import ARRAY_KEYS, SPLITS, Episode, demo_index, demo_name
from pih.data.shards import read_shard, scan_shards, shard_path, write_shard
from pih.data.splits import split_demos, split_sizes
from pih.envs.peg_in_hole import PHASES, EnvConfig
from pih.errors import PihError
from pih.expert import ExpertConfig


@pytest.fixture(scope="module")
def env():
    env = make_env(EnvConfig())
    yield env
    env.close()


@pytest.fixture(scope="module")
def episode(env) -> Episode:
    return run_expert_episode(env, make_expert(env, ExpertConfig()), seed=123, hole="fixed")


def synthetic_episode(index: int, outcome: str, steps: int = 5) -> Episode:
    """A constructed episode of any outcome (the expert gives only ``full``): the format tests need
    failed demos of every kind, kept out of the masks, and values they can recognise."""
    rng = np.random.default_rng(index)
    return Episode(
        image=rng.integers(0, 256, (steps, 60, 60, 3), dtype=np.uint8),
        ft=rng.normal(size=(steps, 6)).astype(np.float32),
        ee=rng.normal(size=(steps, 3)).astype(np.float32),
        actions=rng.normal(size=(steps, 3)).astype(np.float32),
        phase=np.sort(rng.integers(0, 3, steps)).astype(np.uint8),
        rewards=np.zeros(steps, np.float32),
        dones=np.eye(1, steps, steps - 1, dtype=np.uint8)[0],
        outcome=outcome, hole_position=np.array([0.4, 0.0, 0.03]), seed=1000 + index, peak_force=3.0,
    )


OUTCOMES = ["full", "touch", "full", "full", "force_abort", "full", "full", "partial", "full", "full", "full", "full"]


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory) -> Path:
    """12 synthetic demos, 9 of them full, written by the real writer."""
    path = tmp_path_factory.mktemp("demos") / "synthetic.hdf5"
    attrs = root_attrs(7, len(OUTCOMES), "fixed", EnvConfig(), {"k": 1})
    write_demos(path, ((i, synthetic_episode(i, o)) for i, o in enumerate(OUTCOMES)), attrs)
    return path


# ------------------------------------------------------------- recording
def test_episode_rows_are_observation_then_action(env, episode: Episode) -> None:
    t = episode.num_samples
    assert episode.outcome == "full" and 10 < t < 150
    assert episode.image.shape == (t, 60, 60, 3) and episode.image.dtype == np.uint8
    assert episode.dones.tolist() == [0] * (t - 1) + [1]
    assert episode.rewards.sum() == 1.0 and episode.rewards[-1] == 1.0
    assert np.all(np.abs(episode.actions) <= env.unwrapped.config.max_step + 1e-9)
    assert episode.phase_names[0] == "approach" and episode.phase_names[-1] == "insert"
    assert np.all(np.diff(episode.phase.astype(int)) >= 0), "phases go approach -> align -> insert"
    assert set(episode.phase_names) == set(PHASES)
    # replaying the recorded actions reproduces the recorded observations: row t is o_t, then a_t
    obs, _ = env.reset(seed=123, options={"hole": "fixed"})
    np.testing.assert_array_equal(obs["ee"], episode.ee[0])
    np.testing.assert_array_equal(obs["image"], episode.image[0])
    for k in range(t - 1):
        obs, *_ = env.step(episode.actions[k])
        np.testing.assert_array_equal(obs["ee"], episode.ee[k + 1])
        np.testing.assert_array_equal(obs["ft"], episode.ft[k + 1])


def test_episode_seed_depends_on_seed_and_index_only() -> None:
    seeds = [episode_seed(0, i) for i in range(100)]
    assert len(set(seeds)) == 100
    assert seeds == [episode_seed(0, i) for i in range(100)]
    assert episode_seed(1, 0) != episode_seed(0, 0)
    assert all(0 <= s < 2**32 for s in seeds)


# ---------------------------------------------------------------- splits
def test_split_sizes_are_60_20_20() -> None:
    assert split_sizes(1000) == (600, 200, 200)
    assert split_sizes(10) == (6, 2, 2)
    assert split_sizes(0) == (0, 0, 0)
    assert sum(split_sizes(7)) == 7
    # train and valid rounded to the nearest (not truncated), test the rest
    assert split_sizes(9) == (5, 2, 2) and split_sizes(7) == (4, 1, 2) and split_sizes(4) == (2, 1, 1)


PROPERTY = settings(max_examples=40, deadline=None, derandomize=True, database=None)


@PROPERTY
@given(st.sets(st.integers(0, 10_000), max_size=80), st.integers(0, 2**63 - 1))
def test_any_demos_under_any_seed_split_60_20_20_disjoint_and_covering(indices: set[int], seed: int) -> None:
    """Whatever the successful demos and the seed: the three masks partition them, train and valid
    are within half a demo of 60 % and 20 %, and the same names in another order split alike."""
    names = [demo_name(i) for i in indices]
    masks = split_demos(names, seed)
    assert sorted(sum(masks.values(), []), key=demo_index) == sorted(names, key=demo_index)
    n = len(names)
    assert abs(len(masks["train"]) - 0.6 * n) <= 0.5 and abs(len(masks["valid"]) - 0.2 * n) <= 0.5
    assert masks == split_demos(names[::-1] + names[:2], seed)


def test_split_partitions_deterministically() -> None:
    names = [demo_name(i) for i in range(50)]
    masks = split_demos(names, seed=3)
    assert [len(masks[s]) for s in SPLITS] == [30, 10, 10]
    assert sorted(sum(masks.values(), []), key=lambda n: int(n[5:])) == names
    assert masks == split_demos(list(reversed(names)), seed=3), "input order does not matter"
    assert masks != split_demos(names, seed=4)
    assert all(m == sorted(m, key=demo_index) for m in masks.values()), "each mask in episode order"


# ---------------------------------------------------------------- shards
def test_shard_round_trip_and_corruption(tmp_path: Path, episode: Episode) -> None:
    path = write_shard(tmp_path, 5, episode)
    assert path == shard_path(tmp_path, 5) and not list(tmp_path.glob(".tmp-*"))
    back = read_shard(path, 5, episode.seed)
    assert back is not None and back.outcome == episode.outcome
    for key in ARRAY_KEYS:
        np.testing.assert_array_equal(getattr(back, key), getattr(episode, key))
    assert read_shard(path, 5, episode.seed + 1) is None, "a shard of another seed is foreign"
    assert read_shard(path, 6, episode.seed) is None
    write_shard(tmp_path, 6, episode)
    truncated = shard_path(tmp_path, 6)
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    (tmp_path / ".tmp-episode_000007.npz.abc").write_bytes(b"half")
    valid, discarded = scan_shards(tmp_path, {5: episode.seed, 6: episode.seed, 7: 0})
    assert list(valid) == [5] and valid[5].num_samples == episode.num_samples
    assert {p.name for p in discarded} == {truncated.name, ".tmp-episode_000007.npz.abc"}
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


# ---------------------------------------------------------------- HDF5
def test_round_trip_and_robomimic_layout(demo_file: Path) -> None:
    with h5py.File(demo_file, "r") as f:
        assert f.attrs["pih_format"] == "pih-demos" and f.attrs["format_version"] == 1
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "pih/PegInHole-v0"
        assert f["data"].attrs["total"] == 5 * len(OUTCOMES)
        for key in ("obs/image", "obs/ft", "obs/ee", "actions", "rewards", "dones", "phase"):
            assert key in f["data/demo_0"]
        image = f["data/demo_0/obs/image"]
        assert image.compression == "gzip" and image.chunks is not None
        assert f["mask/train"].dtype.kind == "S"
    with open_demos(demo_file) as demos:
        assert demos.demos == [demo_name(i) for i in range(len(OUTCOMES))]
        assert demos.env_config == EnvConfig()
        assert demos.attrs["expert_config"] == {"k": 1} and demos.phase_names == list(PHASES)
        for i, outcome in enumerate(OUTCOMES):
            back, original = demos.episode(demo_name(i)), synthetic_episode(i, outcome)
            assert back.outcome == outcome and back.seed == original.seed
            for key in ARRAY_KEYS:
                np.testing.assert_array_equal(getattr(back, key), getattr(original, key))
                assert getattr(back, key).dtype == getattr(original, key).dtype


def test_masks_partition_successful_demos(demo_file: Path) -> None:
    full = {demo_name(i) for i, o in enumerate(OUTCOMES) if o == "full"}
    with open_demos(demo_file) as demos:
        masks = {s: demos.split(s) for s in SPLITS}
    assert [len(masks[s]) for s in SPLITS] == list(split_sizes(len(full)))
    assert set().union(*map(set, masks.values())) == full
    assert sum(len(m) for m in masks.values()) == len(full), "masks are disjoint"
    assert masks == split_demos(sorted(full), seed=7)
    assert all(m == sorted(m, key=demo_index) for m in masks.values()), "the file's masks in episode order"


def test_episodes_and_given_masks_in_any_order_write_the_same_file(tmp_path: Path) -> None:
    """write_demos: ``episodes`` in any order, and given masks in any order, give the same content."""
    outcomes = ["full", "touch", "full", "full", "full"]
    attrs = root_attrs(7, len(outcomes), "fixed", EnvConfig(), {"k": 1})
    masks = {"train": ["demo_0", "demo_3"], "valid": ["demo_2"], "test": ["demo_4"]}
    order = list(enumerate(outcomes))
    for name, items, given in (("a", order, masks), ("b", order[::-1], {k: v[::-1] for k, v in masks.items()})):
        write_demos(tmp_path / f"{name}.hdf5", ((i, synthetic_episode(i, o, steps=2)) for i, o in items), attrs, given)
    for given in (None, masks):  # the file's own split, and the given masks
        write_demos(tmp_path / "c.hdf5", ((i, synthetic_episode(i, o, steps=2)) for i, o in order), attrs, given)
        write_demos(tmp_path / "d.hdf5", ((i, synthetic_episode(i, o, steps=2)) for i, o in order[::-1]), attrs, given)
        assert content_hash(tmp_path / "c.hdf5") == content_hash(tmp_path / "d.hdf5")
    assert content_hash(tmp_path / "a.hdf5") == content_hash(tmp_path / "b.hdf5") == content_hash(tmp_path / "d.hdf5")
    with open_demos(tmp_path / "b.hdf5") as demos:
        assert {s: demos.split(s) for s in SPLITS} == masks


def test_load_split_concatenates(demo_file: Path) -> None:
    split = load_split(demo_file, "train")
    assert set(split.arrays) == {"ee", "ft", "actions"}, "no images unless asked"
    with open_demos(demo_file) as demos:
        names = demos.split("train")
        np.testing.assert_array_equal(split["actions"], np.concatenate([demos.array(n, "actions") for n in names]))
    assert split.demos == names and len(split) == 5 * len(names)
    assert split.starts.tolist() == list(range(0, 5 * len(names) + 1, 5))
    assert split.step.tolist() == list(range(5)) * len(names)
    assert split.episode.tolist() == [int(n[5:]) for n in names for _ in range(5)]
    images = load_split(demo_file, "valid", keys=("image",))["image"]
    assert images.dtype == np.uint8 and images.shape[1:] == (60, 60, 3)
    with open_demos(demo_file) as demos:
        for s in SPLITS:  # each split reads its own mask's demos, in its order
            got = load_split(demo_file, s, keys=("image", "actions"))
            assert got.demos == demos.split(s)
            np.testing.assert_array_equal(got["image"], np.concatenate([demos.array(n, "image") for n in got.demos]))
    with pytest.raises(PihError, match="unknown key"):
        load_split(demo_file, "train", keys=("depth",))
    with pytest.raises(PihError, match="unknown split"):
        load_split(demo_file, "training")


def test_content_hash_sees_values_not_bytes(demo_file: Path, tmp_path: Path) -> None:
    copy = tmp_path / "recompressed.hdf5"
    with h5py.File(demo_file, "r") as src, h5py.File(copy, "w") as dst:
        for key, value in src.attrs.items():
            dst.attrs[key] = value
        src.visititems(lambda name, obj: _copy_plain(obj, dst, name))
        for key, value in src["data"].attrs.items():
            dst["data"].attrs[key] = value
    assert copy.read_bytes() != demo_file.read_bytes()
    assert content_hash(copy) == content_hash(demo_file)
    with h5py.File(copy, "a") as f:  # JSON attributes count by value: the same keys in another order
        text = f.attrs["env_config"]
        f.attrs["env_config"] = json.dumps(dict(reversed(list(json.loads(text).items()))), indent=1)
        assert f.attrs["env_config"] != text
    assert content_hash(copy) == content_hash(demo_file)
    with h5py.File(copy, "a") as f:
        f["data/demo_3/actions"][0, 0] += 1e-6
    assert content_hash(copy) != content_hash(demo_file)


UNEDITABLE = {"/": {"pih_format", "format_version"}, "demo": {"num_samples"}}
"""Attributes the reader validates, so a file with one of them edited does not open (and has no hash):
the format marker and version, and a demo's length (checked against its arrays' shapes)."""


def _edited(key: str, value: object) -> object:
    """Another valid value of an attribute: a JSON attribute with one leaf changed, other text
    with a suffix, a number plus one, an array with one element changed."""
    if isinstance(value, (str, bytes)):
        text = value.decode() if isinstance(value, bytes) else value
        if key in ("env_config", "expert_config", "phase_names", "env_args"):
            return json.dumps(_edit_leaf(json.loads(text)))
        return {"fixed": "random", "full": "touch"}.get(text, text + "-edited")
    if isinstance(value, np.ndarray):
        edited = value.copy()
        edited.flat[0] += 1e-6
        return edited
    return value + 1


def _edit_leaf(value: object) -> object:
    """``value`` (decoded JSON) with its first number scaled by 1.25 (a string: suffixed)."""
    if isinstance(value, dict):
        key = next(k for k in value if _has_leaf(value[k]))
        return {**value, key: _edit_leaf(value[key])}
    if isinstance(value, list):
        return [_edit_leaf(value[0]), *value[1:]]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{value}-edited"
    return value * 1.25 if isinstance(value, float) else value + 1


def _has_leaf(value: object) -> bool:
    return not isinstance(value, (dict, list)) or any(_has_leaf(v) for v in (value.values() if isinstance(value, dict) else value))


def _edited_array(array: np.ndarray, where: int = 0) -> np.ndarray:
    """``array`` with one element changed: the first (``where`` 0) or the last (-1)."""
    edited = array.copy()
    if edited.dtype.kind == "S":
        edited[where] = b"demo_5"  # a mask naming another demo (the one failed demo, in no mask)
    elif edited.dtype.kind == "u":
        edited.flat[where] = (int(edited.flat[where]) + 1) % 2
    else:
        edited.flat[where] += np.float32(1e-3)
    return edited


def test_content_hash_covers_every_array_and_every_content_attribute(tmp_path: Path) -> None:
    """Every attribute in the file (root, /data, one demo and its groups, the masks) and every array
    of that demo and the masks, edited one at a time, changes the hash, and restoring it restores
    the hash; editing, adding or removing an attribute of the writing process's provenance does not.
    A small file by the real writer (six 2-step demos, the last failed): the test hashes it 80 times."""
    from pih.data.hdf5 import HASH_EXCLUDED_ATTRS

    copy = tmp_path / "edited.hdf5"
    outcomes = ["full"] * 5 + ["touch"]
    attrs = root_attrs(7, len(outcomes), "fixed", EnvConfig(), {"k": 1})
    write_demos(copy, ((i, synthetic_episode(i, o, steps=2)) for i, o in enumerate(outcomes)), attrs)
    original = content_hash(copy)
    with h5py.File(copy, "r") as f:
        objects = ["/", "data", "data/demo_3", "data/demo_3/obs", "mask"]
        attrs = [(o, k) for o in objects for k in f[o].attrs]
        arrays = sorted(f"data/demo_3/{k}" for k in f["data/demo_3"] if isinstance(f[f"data/demo_3/{k}"], h5py.Dataset))
        arrays += sorted(f"data/demo_3/obs/{k}" for k in f["data/demo_3/obs"]) + [f"mask/{s}" for s in SPLITS]
        assert {k for o, k in attrs if o == "data/demo_3"} == set(f["data/demo_0"].attrs) >= {
            "seed", "hole_position", "outcome", "peak_force", "num_samples"}
        assert {"seed", "episodes", "hole", "env_config", "expert_config", "git_commit", "torch_version"} <= set(f.attrs)
    excluded = [(o, k) for o, k in attrs if o == "/" and k in HASH_EXCLUDED_ATTRS]
    assert {k for _, k in excluded} == {"pih_version", "mujoco_version", "torch_version", "git_commit"}
    content = [(o, k) for o, k in attrs if (o, k) not in excluded
               and k not in UNEDITABLE.get("demo" if o.startswith("data/demo") else o, ())]
    assert sorted(content) == [("/", k) for k in ("env_config", "episodes", "expert_config", "hole", "phase_names",
                                                  "seed")] + [("data", "env_args"), ("data", "total")] + [
        ("data/demo_3", k) for k in ("hole_position", "outcome", "peak_force", "seed")]
    assert len(arrays) == 10

    def edit(where: str, key: str | None, value: object) -> str:
        with h5py.File(copy, "a") as f:
            if key is None:
                f[where][...] = value
            else:
                f[where].attrs[key] = value
        return content_hash(copy)

    for where, key in content + excluded:
        with h5py.File(copy, "r") as f:
            value = f[where].attrs[key]
        changed = edit(where, key, _edited(key, value))
        assert (changed == original) == ((where, key) in excluded), (where, key)
        assert edit(where, key, value) == original, (where, key)
    for where in arrays:
        with h5py.File(copy, "r") as f:
            value = f[where][()]
        for element in (0, -1):  # the first and the last value: the whole array is hashed
            assert edit(where, None, _edited_array(value, element)) != original, (where, element)
            assert edit(where, None, value) == original, where
    with h5py.File(copy, "a") as f:  # a new attribute is content unless it records provenance
        f.attrs["created_at"] = "2026-12-14T15:12:00Z"
        f.attrs["python"] = "3.11.7"
        del f.attrs["git_commit"]
    assert content_hash(copy) == original
    with h5py.File(copy, "a") as f:
        f["data/demo_3"].attrs["note"] = "kept"
    assert content_hash(copy) != original


def _copy_plain(obj: h5py.HLObject, dst: h5py.File, name: str) -> None:
    """Copy without compression, keeping group attributes."""
    if isinstance(obj, h5py.Dataset):
        dst.create_dataset(name, data=obj[()])
    else:
        dst.require_group(name).attrs.update(dict(obj.attrs))


# ------------------------------------------------------------ bad files
def make_bad(kind: str, good: Path, folder: Path) -> Path:
    """A file of the given defect, derived from the valid ``good``."""
    path = folder / f"{kind}.hdf5"
    if kind == "not_hdf5":
        path.write_text("episode,outcome\n0,full\n")
        return path
    shutil.copyfile(good, path)  # not the mode: the session's real demos are read-only
    if kind == "truncated":
        os.truncate(path, path.stat().st_size * 2 // 3)
        return path
    if kind == "damaged_header":  # bit rot in one group's object header: h5py raises KeyError opening it
        with h5py.File(path, "r") as f:
            address = h5py.h5o.get_info(f["data/demo_1/obs"].id).addr
        with open(path, "r+b") as f:
            f.seek(address)
            f.write(b"\xff" * 16)
        return path
    with h5py.File(path, "a") as f:
        if kind == "missing_key":
            del f["data/demo_1/obs/ft"]
        elif kind == "wrong_version":
            f.attrs["format_version"] = 2
        elif kind == "non_pih":
            for key in list(f.attrs):
                del f.attrs[key]
        elif kind == "text_num_samples":
            f["data/demo_1"].attrs["num_samples"] = "many"
        elif kind == "shared_split":  # the first training demo listed in the test mask too
            test = list(f["mask/test"][()]) + [f["mask/train"][0]]
            del f["mask/test"]
            f["mask/test"] = np.array(test, dtype="S16")
    return path


BAD = {
    "not_hdf5": "not an HDF5 file",
    "truncated": "truncated",
    "missing_key": "misses key data/demo_1/obs/ft",
    "wrong_version": "format_version 2",
    "non_pih": "not a pih demonstration file",
    "damaged_header": "is corrupt or malformed (KeyError: ",
    "text_num_samples": "is corrupt or malformed (ValueError: ",
    "shared_split": "is listed in mask/train and mask/test; the splits must not share a demo",
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_bad_file_gives_one_line_and_is_not_modified(kind: str, demo_file: Path, tmp_path: Path) -> None:
    path = make_bad(kind, demo_file, tmp_path)
    before = (path.read_bytes(), path.stat().st_mtime_ns)
    for call in (lambda: open_demos(path), lambda: load_split(path, "train"), lambda: content_hash(path)):
        with pytest.raises(PihError, match=re.escape(BAD[kind])) as err:
            call()
        assert "\n" not in str(err.value)
    assert (path.read_bytes(), path.stat().st_mtime_ns) == before


def test_missing_dataset_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(PihError, match="does not exist"):
        open_demos(tmp_path / "nope.hdf5")


def test_an_unchanged_file_is_validated_once_and_a_changed_one_again(demo_file: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """open_demos walks a file's demos once per process while the file is unchanged on disk, and a
    file edited in place afterwards (same path, same inode) is walked again and refused."""
    import pih.data.hdf5 as hdf5

    path = tmp_path / "demos.hdf5"
    shutil.copyfile(demo_file, path)
    walks = []
    real = hdf5._validate_demo
    monkeypatch.setattr(hdf5, "_validate_demo", lambda *a: (walks.append(a[1]), real(*a)))
    with open_demos(path):
        pass
    demos = len(walks)
    assert demos > 0
    for _ in range(2):
        with open_demos(path):
            pass
    assert len(walks) == demos  # one walk for three opens
    with h5py.File(path, "a") as f:  # an in-place edit: the size or modification time moves
        del f["data/demo_1/obs/ft"]
    with pytest.raises(PihError, match=re.escape(BAD["missing_key"])):
        open_demos(path)
    assert len(walks) > demos


def test_a_shard_under_a_name_pih_would_not_write_is_discarded(tmp_path: Path, episode: Episode) -> None:
    """A valid shard copied under a non-canonical name of its index (seven digits) is discarded and deleted, the
    canonical one kept: a resume merges only the files pih writes. Catches ``scan_shards`` matching the index
    alone."""
    path = write_shard(tmp_path, 5, episode)
    other = tmp_path / "episode_0000005.npz"
    shutil.copyfile(path, other)
    assert read_shard(other, 5, episode.seed) is not None, "the same bytes: valid as a shard"
    valid, discarded = scan_shards(tmp_path, {5: episode.seed})
    assert list(valid) == [5] and discarded == [other]
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
