"""Crash-safe file output (pih.io): a failed write leaves the old file and no temporary file, a
new file is never put over one that appeared meanwhile, artefacts get ordinary permissions, and a
killed write's leftovers are found and removed for their target alone."""

from __future__ import annotations

from pathlib import Path

import pytest

from pih.errors import PihError
from pih.io import atomic_path, new_file_path, remove_stale, write_json


def test_a_write_that_fails_leaves_the_old_file_and_no_temporary_file(tmp_path: Path) -> None:
    target = tmp_path / "results.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(target) as tmp:
            tmp.write_text("half of the new")
            raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_a_finished_write_replaces_the_file_with_ordinary_permissions(tmp_path: Path,
                                                                     ordinary_file_mode: int) -> None:
    """mkstemp's files are 0600; an artefact (a record, a checkpoint) is readable as any file the
    user writes (0666 less the umask), so a study folder can be shared."""
    target = tmp_path / "eval.json"
    target.write_text("old")
    write_json(target, {"n": 2})
    assert target.read_text() == '{\n  "n": 2\n}\n'
    assert (target.stat().st_mode & 0o777) == ordinary_file_mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json"]


def test_a_new_file_is_never_put_over_one_that_appeared_meanwhile(tmp_path: Path) -> None:
    target = tmp_path / "demos.hdf5"
    with pytest.raises(PihError, match="appeared while it was being written; it was left as it is"):
        with new_file_path(target) as tmp:
            tmp.write_bytes(b"ours")
            target.write_bytes(b"someone else's")  # another process got there first
    assert target.read_bytes() == b"someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5"]
    with new_file_path(tmp_path / "new.hdf5") as tmp:
        tmp.write_bytes(b"ours")
    assert (tmp_path / "new.hdf5").read_bytes() == b"ours"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5", "new.hdf5"], "no temporary file left"


def test_a_new_file_is_written_on_a_file_system_without_hard_links(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the file system refuses hard links (vfat, some network shares), a record written without
    --force still lands, whole and alone; one already there is still kept."""
    import os

    def no_links(src: object, dst: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_links)
    write_json(tmp_path / "eval.json", {"n": 2}, replace=False)
    assert (tmp_path / "eval.json").read_text() == '{\n  "n": 2\n}\n'
    with pytest.raises(PihError, match="appeared while it was being written"):
        write_json(tmp_path / "eval.json", {"n": 3}, replace=False)
    assert (tmp_path / "eval.json").read_text() == '{\n  "n": 2\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json"], "no temporary file left"


def test_remove_stale_deletes_only_the_leftovers_of_its_target(tmp_path: Path) -> None:
    target = tmp_path / "feat.safetensors"
    for name in (".tmp-feat.safetensors.a1", ".tmp-feat.safetensors.b2", ".tmp-feat.safetensors2.c3",
                 ".tmp-other.safetensors.d4", "feat.safetensors"):
        (tmp_path / name).write_bytes(b"x")
    assert remove_stale(target) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".tmp-feat.safetensors2.c3", ".tmp-other.safetensors.d4",
                                                          "feat.safetensors"]
    assert remove_stale(tmp_path / "nowhere" / "x.json") == 0


def test_a_folder_that_a_file_stands_in_the_way_of_is_named_in_one_line(tmp_path: Path) -> None:
    """check_folder: a path that is a file, or lies below one, cannot be made a folder, and the error
    names the file in the way; a new path under folders (however deep) or an existing folder passes."""
    from pih.io import check_file, check_folder

    blocker = tmp_path / "notes.txt"
    blocker.write_text("keep me")
    with pytest.raises(PihError, match=f"^--out {blocker} is a file, not a folder$"):
        check_folder(blocker, "--out")
    with pytest.raises(PihError, match=f"^--out {blocker}/a/b: {blocker} is a file, not a folder$"):
        check_folder(blocker / "a" / "b", "--out")
    check_folder(tmp_path / "new" / "deep", "--out")
    check_folder(tmp_path, "--out")
    with pytest.raises(PihError, match=f"^--json {tmp_path} is a folder; give a file name$"):
        check_file(tmp_path, "--json")
    with pytest.raises(PihError, match=f"^--json {blocker}/r.json: {blocker} is a file, not a folder$"):
        check_file(blocker / "r.json", "--json")
    check_file(tmp_path / "new" / "r.json", "--json")
    assert blocker.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("write", [atomic_path, new_file_path])
def test_a_write_below_a_file_or_onto_a_folder_is_one_line_and_writes_nothing(tmp_path: Path, write) -> None:
    """Every artefact write (atomic_path, new_file_path) refuses, before it writes, a target below a
    file (it once raised FileExistsError from mkdir) or a target that is a folder."""
    blocker = tmp_path / "notes.txt"
    blocker.write_text("keep me")
    with pytest.raises(PihError, match=f"cannot write {blocker}/out.json: {blocker} is a file, not a folder"):
        with write(blocker / "out.json") as tmp:
            tmp.write_text("x")
    (tmp_path / "folder").mkdir()
    with pytest.raises(PihError, match="it is a folder" if write is atomic_path else "already exists"):
        with write(tmp_path / "folder") as tmp:
            tmp.write_text("x")
    assert blocker.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["folder", "notes.txt"]
    assert not any((tmp_path / "folder").iterdir())


def test_a_lock_held_elsewhere_is_refused_at_once_when_not_blocking(tmp_path: Path) -> None:
    """``locked(blocking=False)`` yields False while another holder has the lock, True once it is free."""
    from pih.io import locked

    lock = tmp_path / "sub" / "entry.lock"
    with locked(lock) as first:
        assert first is True and lock.is_file()
        with locked(lock, blocking=False) as second:
            assert second is False
    with locked(lock, blocking=False) as again:
        assert again is True
