"""Outputs: a command's folder claimed while it writes, every file it will write checked before work, and each
file written atomically (a temporary name, then one rename), so that a failure never leaves half a result."""

from __future__ import annotations

import atexit
import contextlib
import errno
import hashlib
import json
import logging
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from .errors import ColonMapperError

logger = logging.getLogger("colonmapper")


def check_output(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Refuse to clobber an existing output unless ``overwrite`` is set."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise ColonMapperError(f"{path}: output exists; pass overwrite=true to replace it")
    return path


def check_writable(path: str | os.PathLike) -> Path:
    """Refuse, before any work, an output ``path`` (a file or folder to be made) that cannot be written.

    Probes by creating a file in the nearest existing folder: permission bits say nothing for root, a read-only
    mount or a full quota, and a long job should not fail at its last write.
    """
    path = Path(path)
    probe = path if path.is_dir() else path.parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ColonMapperError(f"{path}: cannot be created ({probe} is a file, not a folder)")
    try:
        with tempfile.TemporaryFile(dir=probe, prefix=".colonmapper-probe."):
            pass
    except OSError as e:
        raise ColonMapperError(f"{path}: output not writable ({probe}: {e.strerror or e})") from None
    return path


LOCK_NAME = ".colonmapper.lock"
_locks: set[Path] = set()  # output folders this process has claimed
_created: set[Path] = set()  # ... and those it made: a command that fails before writing leaves no folder
_found: dict[Path, dict] = {}  # ... and what each held when claimed: a failure that wrote nothing marks nothing


def _entries(folder: Path) -> dict[str, tuple[int, int]]:
    """The folder's entries (size, mtime) but its lock: what a command wrote there changes them."""
    try:
        with os.scandir(folder) as it:
            return {e.name: (e.stat().st_size, e.stat().st_mtime_ns) for e in it if e.name != LOCK_NAME}
    except OSError:
        return {}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def claim_output_dir(path: str | os.PathLike) -> Path:
    """One writer per output folder: a lock file holding the writer's pid, released when the command ends (or the
    process exits). A folder another live process holds is refused; a lock left by a killed one is taken over."""
    path = Path(path)
    if os.environ.get("RANK", "0") != "0":  # a DDP worker: rank 0 holds the folder for the run
        return path
    created = not path.exists()
    path.mkdir(parents=True, exist_ok=True)
    lock = path / LOCK_NAME
    if lock.resolve() in _locks:
        return path
    if created:
        _created.add(path.resolve())
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            _refuse_if_held(path)
            lock.unlink(missing_ok=True)  # left by a process that is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        _locks.add(lock.resolve())
        _found[lock.resolve()] = _entries(path)
        return path
    raise ColonMapperError(f"{path}: its lock file {lock} cannot be claimed")


INTERRUPTED = "interrupted"


def _lock_owner(lock: Path) -> int | None:
    """The live process (not this one) that holds ``lock``; None when it is free or its writer is gone."""
    try:
        text = lock.read_text().strip()
    except OSError:
        return None
    pid = int(text) if text.isdigit() else 0
    return pid if pid and pid != os.getpid() and _pid_alive(pid) else None


def _refuse_if_held(path: Path) -> None:
    """One line when another live process holds ``path``'s lock."""
    pid = _lock_owner(path / LOCK_NAME)
    if pid is not None:
        raise ColonMapperError(
            f"{path}: another colonmapper command (pid {pid}) is writing into this folder; wait for it to end or "
            f"give another out="
        )


def interrupted_run(path: str | os.PathLike) -> bool:
    """The folder holds the partial files of a command that failed or was killed (its lock outlived it)."""
    lock = Path(path) / LOCK_NAME
    return lock.is_file() and lock.resolve() not in _locks and _lock_owner(lock) is None


def release_output_dirs(failed: bool = False) -> None:
    """Release the folders this process holds (the CLI, when a command ends): the lock is removed, or, after a
    failure, marked ``interrupted`` so that a rerun may replace the partial files (a kill leaves a dead pid)."""
    for lock in list(_locks):
        _release(lock, failed)


def release_output_dir(path: str | os.PathLike, failed: bool = False) -> None:
    """Release one folder this process claimed (a sequence's, inside a command that goes on), as
    :func:`release_output_dirs` does for all."""
    lock = (Path(path) / LOCK_NAME).resolve()
    if lock in _locks:
        _release(lock, failed)


def _release(lock: Path, failed: bool) -> None:
    try:
        if lock.read_text().strip() == str(os.getpid()):
            folder = lock.parent
            # marked resumable only where this command wrote: a command refused before its work (a bad option, a
            # missing input) leaves another command's finished outputs as they were, not "interrupted"
            wrote = _entries(folder) != _found.get(lock, {})
            if failed and wrote and any(p.name != LOCK_NAME for p in folder.iterdir()):
                lock.write_text(INTERRUPTED)
            else:
                lock.unlink()
                if failed and folder in _created:  # nothing written: the folder goes too
                    folder.rmdir()
    except OSError:
        pass
    _locks.discard(lock)
    _created.discard(lock.parent)
    _found.pop(lock, None)


@contextlib.contextmanager
def locked_file(path: str | os.PathLike) -> Iterator[Path]:
    """Hold an exclusive lock on ``path`` (through a ``.<name>.lock`` beside it) for a read-modify-write that
    several processes do: the jobs of a sweep sharing one ``out=`` update its ``summary.json`` one at a time."""
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".{path.name}.lock", "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield path
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


atexit.register(release_output_dirs)


def prepare_output_dir(path: str | os.PathLike, results: Iterable[str] = (), overwrite: bool = False) -> Path:
    """Check an output folder before any work: a path, not a file, writable, none of ``results`` (every file the
    command writes) in it unless ``overwrite``; then claim it (:func:`claim_output_dir`)."""
    if path is None or not str(path).strip():
        raise ColonMapperError("out= must name a folder (an empty out= would write into the working directory)")
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise ColonMapperError(f"{path}: output is a dangling symbolic link")
    if path.exists() and not path.is_dir():
        raise ColonMapperError(f"{path}: output exists and is not a folder (out= names a folder)")
    if path.is_dir() and os.environ.get("RANK", "0") == "0":  # a DDP worker's folder is its rank 0's
        _refuse_if_held(path)  # before the checks below: their files may be the other command's, half written
    partial = path.is_dir() and interrupted_run(path)
    if partial:
        logger.info("%s: the files of an interrupted run are replaced", path)
    for name in results:
        if (path / name).exists() and not (overwrite or partial):
            raise ColonMapperError(f"{path / name}: output exists; pass overwrite=true to replace it")
    return claim_output_dir(check_writable(path))


def prepare_output_file(path: str | os.PathLike, overwrite: bool | None = False) -> Path:
    """Check an output file before any work: not a folder, its folder writable, and (unless ``overwrite`` is
    true, or None for callers that decide themselves) not already there."""
    path = Path(path)
    if path.is_dir():
        raise ColonMapperError(f"{path}: output is a folder, expected a file name")
    if overwrite is False:
        check_output(path, False)
    return check_writable(path)


# what a full or read-only disk raises while writing an output
WRITE_ERRORS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG)

_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process's umask (read by setting it and setting it back; locked, as writer threads call it)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it into place only if the block succeeds.

    The suffix is kept so that writers choosing a format by extension still work.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise ColonMapperError(f"{path}: output exists; pass overwrite=true to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes the file 0600 whatever the umask: give it the mode a plain open() would have
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if isinstance(e, OSError) and e.errno in WRITE_ERRORS:  # the disk, not a bug: one line naming the file
            raise ColonMapperError(f"{path}: cannot be written ({os.strerror(e.errno)})") from None
        raise


def write_text_atomic(path: str | os.PathLike, text: str, overwrite: bool = True) -> Path:
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, obj: Any, overwrite: bool = True) -> Path:
    """Strict JSON (NaN and infinities become null: strict readers reject them), written atomically."""
    text = json.dumps(_strict(obj), indent=2, default=_json_default, allow_nan=False)
    return write_text_atomic(path, text + "\n", overwrite)


def _strict(o: Any) -> Any:
    if isinstance(o, (float, np.floating)):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _strict(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_strict(v) for v in o]
    if isinstance(o, np.ndarray) and o.dtype.kind == "f":
        return _strict(o.tolist())
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def save_npz_atomic(path: str | os.PathLike, overwrite: bool = True, **arrays: np.ndarray) -> Path:
    """``np.savez_compressed`` through a temp file and rename (never a pickle: object arrays refused)."""
    for k, v in arrays.items():
        if np.asarray(v).dtype == object:
            raise TypeError(f"array '{k}' has dtype object; refusing to write a pickle")
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
    return Path(path)


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: file not found")
    with open(path, "rb") as f:
        magic = f.read(6)
    if not magic.startswith(b"PK"):  # not a zip archive: numpy would take it for a pickle and say so
        raise ColonMapperError(f"{path}: not a .npz file (not a zip archive of arrays)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as e:
        if "allow_pickle" in str(e):  # numpy's advice (allow_pickle=True) would run code from the file: never
            raise ColonMapperError(
                f"{path}: it holds pickled Python objects, which are never loaded (unsafe)"
            ) from None
        raise ColonMapperError(f"{path}: not a readable .npz file ({str(e)[:200]})") from None
    except Exception as e:  # corrupt zip, wrong format
        raise ColonMapperError(f"{path}: not a readable .npz file ({str(e)[:200]})") from None


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder under a temporary name and rename it into place when complete."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise ColonMapperError(f"{path}: output exists; pass overwrite=true to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700 whatever the umask
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def file_fingerprint(data: bytes) -> str:

    return hashlib.sha256(data).hexdigest()[:16]
