"""Crash-safe file output: write to a temporary file beside the target, then rename.

A reader never sees half a file under the final name: either the old content, or the new,
complete one. A process killed mid-write leaves only a ``.tmp-<name>.*`` file beside the target,
which readers ignore; :func:`remove_stale` deletes such leftovers for a target.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

from pih.errors import PihError


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``target`` atomically."""
    with _written_beside(Path(target), os.replace) as tmp:
        yield tmp


@contextlib.contextmanager
def new_file_path(target: str | Path) -> Iterator[Path]:
    """Like :func:`atomic_path`, but ``target`` must not exist and is never replaced: the finished
    file is hard-linked to it, which fails if something appeared there meanwhile (a one-line
    :class:`PihError`; the temporary file is removed either way)."""
    target = Path(target)
    if target.exists():
        raise PihError(f"{target} already exists; choose a new --out (it is never overwritten)")
    with _written_beside(target, _link_new) as tmp:
        yield tmp


@contextlib.contextmanager
def output_path(target: str | Path, force: bool) -> Iterator[Path]:
    """The file a command with ``--force`` writes: with ``force`` :func:`atomic_path` (replaced);
    without, never put over a file found there when the write ends (another process's, written
    since the command checked ``target``): a one-line :class:`PihError`, that file left as it is."""
    with _written_beside(Path(target), os.replace if force else _link_new) as tmp:
        yield tmp


def _link_new(tmp: Path, final: Path) -> None:
    """Hard-link the finished ``tmp`` to ``final``, which must not exist (checked by the link itself;
    on a file system without hard links, checked just before the rename)."""
    try:
        os.link(tmp, final)
        return
    except FileExistsError:
        pass
    except OSError:
        if not final.exists():
            os.replace(tmp, final)
            return
    raise PihError(f"{final} appeared while it was being written; it was left as it is (another process "
                   "wrote it meanwhile)")


def file_in_the_way(path: str | Path) -> Path | None:
    """The first existing path of ``path`` and the folders above it, when it is not a folder (it
    stops ``path`` from being made a folder); None when ``path`` can be one. A symbolic link on the
    way that leads nowhere (or loops) is a one-line :class:`PihError`."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            return None if p.is_dir() else p
        if p.is_symlink():  # a link to nothing, or a loop: nothing can be made there
            where = f"{path}" if p == path else f"{path}: {p}"
            raise PihError(f"{where} is a symbolic link that leads nowhere (or loops); remove it or choose "
                           "another path")
    return None


def check_folder(path: str | Path, what: str) -> None:
    """A one-line :class:`PihError` naming ``what`` (``--out``) when ``path`` cannot be a folder:
    it is a file, or a folder above it is one."""
    blocker = file_in_the_way(path)
    if blocker is not None:
        raise PihError(f"{what} {path} is a file, not a folder" if blocker == Path(path)
                       else f"{what} {path}: {blocker} is a file, not a folder")


def check_file(path: str | Path, what: str) -> None:
    """A one-line :class:`PihError` naming ``what`` (``--json``) when ``path`` cannot be written as
    a file: it is a folder or another non-regular file (a device, a pipe), or a folder above it is a file."""
    path = Path(path)
    if path.is_dir():
        raise PihError(f"{what} {path} is a folder; give a file name")
    if path.exists() and not path.is_file():
        raise PihError(f"{what} {path} exists and is not a regular file (a device, pipe or socket); give a file name")
    blocker = file_in_the_way(path.parent)
    if blocker is not None:
        raise PihError(f"{what} {path}: {blocker} is a file, not a folder")


@contextlib.contextmanager
def _written_beside(target: Path, publish: Callable[[Path, Path], None]) -> Iterator[Path]:
    """A temporary file beside ``target`` to write; once written and synced, ``publish(tmp,
    target)`` puts it in place; the temporary file is removed either way. A target that is a
    folder, a device or a pipe, or whose parent cannot be a folder, is a one-line :class:`PihError`
    before anything is written; a full disk names ``target`` in its :class:`OSError`."""
    if target.is_dir():
        raise PihError(f"cannot write {target}: it is a folder")
    if target.exists() and not target.is_file():  # os.replace would put a file in place of a device or pipe
        raise PihError(f"cannot write {target}: it exists and is not a regular file; choose another path")
    blocker = file_in_the_way(target.parent)
    if blocker is not None:
        raise PihError(f"cannot write {target}: {blocker} is a file, not a folder")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".tmp-{target.name}.", dir=target.parent)
    except OSError as exc:  # name the target, not the temporary file the OS refused
        raise OSError(exc.errno, exc.strerror, str(target)) from exc
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes files private; artefacts are not
        publish(tmp_path, target)
    except OSError as exc:
        if exc.filename is None and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):  # a full disk
            raise OSError(exc.errno, exc.strerror, str(target)) from exc
        raise
    finally:
        tmp_path.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def remove_stale(target: str | Path) -> int:
    """Delete temporary files (or folders, a dataset's) left by killed writes of ``target``;
    returns how many."""
    target = Path(target)
    return _remove(list(target.parent.glob(f".tmp-{target.name}.*")) if target.parent.is_dir() else [])


def remove_stale_in(folder: str | Path) -> int:
    """Delete every ``.tmp-*`` file or folder that killed writes left in ``folder`` (call it only
    where nothing else is writing there: a run's or a study's own folder); returns how many."""
    folder = Path(folder)
    return _remove(list(folder.glob(".tmp-*")) if folder.is_dir() else [])


def _remove(paths: list[Path]) -> int:
    import shutil

    for path in paths:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
    return len(paths)


@contextlib.contextmanager
def locked(lock_file: str | Path, blocking: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``lock_file`` (created if missing) for the block; yields
    True, or False at once when ``blocking`` is off and another holder has it.

    The kernel releases it when the holder dies, so a killed process never leaves a lock behind.
    """
    import fcntl

    lock_file = Path(lock_file)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o666)  # the umask applies
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


@contextlib.contextmanager
def locked_folder(folder: str | Path) -> Iterator[bool]:
    """Create ``folder`` and hold an exclusive ``flock`` on the folder itself for the block (nothing
    is written in it); yields False at once when another process holds it. When the block fails,
    the folders this call created are removed again while they are empty. The kernel releases the
    lock when the holder dies."""
    import fcntl

    folder = Path(folder)
    created = [p for p in (folder, *folder.parents) if not p.exists()]  # deepest first
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        except BaseException:
            with contextlib.suppress(OSError):  # rmdir removes only an empty folder: nothing written is lost
                for path in created:
                    path.rmdir()
            raise
    finally:
        os.close(fd)


def write_json(target: str | Path, obj: Any, compact: bool = False, replace: bool = True) -> None:
    """Write ``obj`` as JSON, atomically: indented (files a person reads: configs, summaries,
    markers), or with ``compact`` on one line without spaces (the large machine-read records:
    evaluation records with their traces, a study's ``results.json``; a quarter of the indented
    size, and written by ``json``'s C encoder, about 4x faster). ``replace`` off: an existing
    ``target`` is never replaced (:func:`output_path`)."""
    text = (json.dumps(obj, separators=(",", ":"), default=_jsonable) if compact
            else json.dumps(obj, indent=2, sort_keys=False, default=_jsonable))
    with output_path(target, force=replace) as tmp:
        tmp.write_text(text + "\n")


def write_safetensors(target: str | Path, tensors: dict[str, Any], metadata: dict[str, str] | None = None) -> None:
    """Write ``tensors`` (name -> contiguous CPU :class:`torch.Tensor`) as a safetensors file,
    atomically; the bytes of ``safetensors.torch.save_file``, written by Python so that a full
    disk is an :class:`OSError` naming ``target`` (safetensors' own writer raises an error with
    neither errno nor path)."""
    from safetensors.torch import save

    data = save(tensors, metadata=metadata)
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def read_json(path: str | Path, what: str = "file") -> Any:
    """Read JSON, turning a missing or corrupt file into a one-line :class:`PihError`."""
    path = Path(path)
    if not path.is_file():
        raise PihError(f"{what} {path} does not exist")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PihError(f"{what} {path} is not valid JSON ({exc.msg if hasattr(exc, 'msg') else exc})") from exc


def _jsonable(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
