"""Output files: atomic writes, and output folders that are never silently overwritten
and have one writer at a time."""

import contextlib
import errno
import fcntl
import json
import math
import os
import socket
import tempfile
from pathlib import Path

import numpy as np


class OutDirError(ValueError):
    """An output folder that cannot be used: ``path: what is wrong; what to do``."""


@contextlib.contextmanager
def atomic_file(path, mode="w"):
    """A file object whose content replaces ``path`` (mode 0666 less the umask, like any
    other new file) only when the block ends without an error, so a reader or an
    interruption never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path, data: bytes | str):
    """Write ``data`` to ``path`` through a temporary file and a rename (`atomic_file`)."""
    with atomic_file(path, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "shape") and np.ndim(x) > 0:
        return [_jsonable(v) for v in np.asarray(x).tolist()]
    if hasattr(x, "dtype") or isinstance(x, (float, int, bool, np.generic)):
        v = np.asarray(x).item()
        if isinstance(v, float) and not math.isfinite(v):
            return None  # JSON has no NaN/inf; null marks a diverged value
        return v
    return x


def write_json(path, obj):
    """Atomic JSON; numpy/jax scalars become numbers, NaN and inf become null."""
    atomic_write(path, json.dumps(_jsonable(obj), indent=2) + "\n")


def write_npz(path, **arrays):
    """Atomic ``.npz``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
    os.replace(tmp, path)


LOCK = ".jaxlos.lock"


def entries(out) -> list:
    """What a folder holds, the lock file aside."""
    return [p for p in Path(out).iterdir() if p.name != LOCK]


def prepare_out_dir(out, overwrite: bool = False, resume: bool = False) -> Path:
    """Create the output folder. One that exists and holds files is an error unless the
    user said ``--overwrite`` (or ``--resume``, for jobs that continue in place)."""
    out = Path(out)
    try:
        if out.exists() and not out.is_dir():
            raise OutDirError(f"{out}: --out exists and is not a folder; choose another --out")
        if out.exists() and entries(out) and not (overwrite or resume):
            raise OutDirError(
                f"{out}: output folder exists and is not empty; choose another --out, "
                "or pass --overwrite to replace its files"
            )
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutDirError(f"{out}: cannot make the --out folder ({_why(e)})") from None
    return out


def _why(e: OSError) -> str:
    where = f": {e.filename}" if e.filename else ""
    return f"{e.strerror or e}{where}"


class OutDirLock:
    """The one-writer lock of an output folder: ``out/.jaxlos.lock``, held with
    ``flock`` for as long as the run goes, and naming its holder's pid and host.

    ``flock`` is created and taken in one step by the kernel and released by it when the
    holder dies, however it dies, so a lock file left by a killed run is taken over by the
    next one (`stale_pid` then says whose it was); a pid check alone could be fooled by a
    reused pid."""

    def __init__(self, out):
        self.path = Path(out) / LOCK
        self.fd = None
        self.stale_pid = None

    def acquire(self):
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as e:
                why = _why(e)
                raise OutDirError(f"{self.path.parent}: cannot write in --out ({why})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = os.read(fd, 200).decode(errors="replace").split()
                os.close(fd)
                if e.errno not in (errno.EWOULDBLOCK, errno.EACCES, errno.EAGAIN):
                    raise OutDirError(f"{self.path}: cannot lock --out ({_why(e)})") from None
                who = f"pid {holder[0]} on {holder[1]}" if len(holder) >= 2 else "another run"
                raise OutDirError(
                    f"{self.path.parent}: --out is in use by another jaxlos run ({who}); "
                    "wait for it to finish, or choose another --out"
                ) from None
            # The file may have been removed by its last holder between open and flock:
            # then this lock guards nothing, so start again on the new file.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = os.read(fd, 200).decode(errors="replace").split()
        if old and old[0].isdigit() and int(old[0]) != os.getpid():
            self.stale_pid = int(old[0])  # its holder is gone: flock was free
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        self.fd = fd
        return self

    def release(self):
        if self.fd is not None:
            self.path.unlink(missing_ok=True)  # before the unlock: see `acquire`
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


@contextlib.contextmanager
def claim_out_dir(out, overwrite: bool = False, resume: bool = False):
    """`prepare_out_dir` under the folder's `OutDirLock`, held until the block ends. The
    lock is taken before the folder is checked, so of two runs started at once into one
    new folder the second is refused, instead of both passing the check."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutDirError(f"{out}: --out exists and is not a folder; choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutDirError(f"{out}: cannot make the --out folder ({_why(e)})") from None
    with OutDirLock(out) as lock:
        yield prepare_out_dir(out, overwrite=overwrite, resume=resume), lock
