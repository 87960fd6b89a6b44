"""Result folders: the one place that decides whether a command may write into a folder.

Every command that writes results (``run``, the studies) goes through :func:`claim`::

    with outdir.claim(out, marker="result.nc", resume=args.resume, overwrite=args.overwrite, what="run") as c:
        if c.resuming:
            outdir.check_same(stored_fingerprint, current_fingerprint, out_dir=out, what="run")
        ...  # write into c.path

The rules, each broken by :class:`~taichi_bone.errors.BadInput` (exit code 2, one sentence):

* a folder that holds a result (its ``marker`` file exists) is never replaced silently: without ``resume``
  or ``overwrite`` the claim is refused with a sentence offering ``--resume``, ``--overwrite`` or another
  ``--out``; ``overwrite`` removes the marker (and the names in ``clear``) before the caller writes;
* ``resume`` needs the marker (there is nothing to continue otherwise); ``resume`` and ``overwrite`` together
  are refused;
* one writer per folder: the claim holds an exclusive ``fcntl.flock`` on ``<out>/.taichi-bone.lock`` for the
  duration of the ``with`` block; a second process (or a second claim in the same process) is refused. The
  kernel releases the lock when the holder exits, ``kill -9`` included, so a stale lock never blocks a resume.
  The lock file itself stays in the folder (removing it would let two processes lock two different files);
* a folder that cannot be created or written (read-only, no permission, disk full) is refused naming the
  system's reason.

Resuming is allowed only into a result made by the same inputs: callers store a fingerprint (a JSON-able dict
of what determines the result: resolved parameters, scenario, section content hash :func:`content_hash`,
package version) with the result and compare it with :func:`check_same`, which names what differs.

On systems without ``fcntl`` (Windows) the lock is skipped; the other rules hold.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import BadInput

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = ["LOCK_NAME", "Claim", "check_same", "claim", "content_hash", "differences", "write_error"]

#: Name of the lock file inside a result folder.
LOCK_NAME = ".taichi-bone.lock"


@dataclass(frozen=True)
class Claim:
    """A result folder held for writing (what :func:`claim` yields).

    Attributes:
        path: the folder (created if it did not exist).
        resuming: True when the folder holds a result that the caller continues (``resume=True``).
        replaced: True when an existing result was removed because ``overwrite=True``.
    """

    path: Path
    resuming: bool
    replaced: bool


def write_error(path, exc: OSError, what: str = "results") -> BadInput:
    """The one sentence for an operating-system error while writing ``what`` to ``path``.

    Args:
        path: the file or folder being written.
        exc: the error raised (``ENOSPC``, ``EROFS``, ``EACCES``, ...).
        what: what was being written, for the sentence.

    Returns:
        A :class:`BadInput` to raise (disk full, read-only and permission errors name their fix).
    """
    code = getattr(exc, "errno", None)
    reason = exc.strerror or str(exc)
    if code in (errno.ENOSPC, errno.EDQUOT):
        fix = "free disk space or choose another --out"
    elif code in (errno.EROFS, errno.EACCES, errno.EPERM):
        fix = "choose a writable folder with --out"
    else:
        fix = "check the folder or choose another --out"
    return BadInput(f"cannot write {what} to {str(path)!r} ({reason}); {fix}")


def _lock(folder: Path) -> int | None:
    """Open and exclusively lock ``folder/LOCK_NAME``; returns the descriptor (None without fcntl)."""
    lock_path = folder / LOCK_NAME
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise write_error(folder, e) from None
    if fcntl is None:  # pragma: no cover - Windows
        return fd
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        holder = ""
        with contextlib.suppress(OSError, ValueError):
            pid = int(os.pread(fd, 32, 0).decode().strip() or "0")
            holder = f" (process {pid})" if pid else ""
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise BadInput(f"{str(folder)!r} is being written by another taichi-bone process{holder}; wait for it "
                           "to finish or choose another --out") from None
        raise write_error(folder, e) from None
    with contextlib.suppress(OSError):  # who holds it, for the message above (informative only)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


@contextlib.contextmanager
def claim(out_dir, *, marker: str, resume: bool = False, overwrite: bool = False, what: str = "run",
          clear: Sequence[str] = ()) -> Iterator[Claim]:
    """Hold ``out_dir`` for writing one result, under the folder rules of this module.

    Args:
        out_dir: the result folder (created with its parents when missing).
        marker: file name inside ``out_dir`` whose presence means "this folder holds a result" (e.g.
            ``"result.nc"``).
        resume: the caller continues the result already there.
        overwrite: the caller replaces the result already there (the marker and ``clear`` are removed first).
        what: what the folder holds, for the messages (``"run"``, ``"dt-mech study"``).
        clear: further files or folders (names inside ``out_dir``) that belong to the result and are removed
            with it on overwrite, so nothing of the old result is left beside the new one.

    Yields:
        A :class:`Claim`; the lock is held until the ``with`` block ends (or the process dies).

    Raises:
        BadInput: both ``resume`` and ``overwrite``; a result present without either; ``resume`` without a
            result; another process holds the folder; the folder cannot be created or written.
    """
    if resume and overwrite:
        raise BadInput("give either --resume (continue the result) or --overwrite (replace it), not both")
    folder = Path(out_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise BadInput(f"{str(folder)!r} exists and is not a folder; choose another --out") from None
    except OSError as e:
        raise write_error(folder, e) from None
    fd = _lock(folder)
    try:
        present = (folder / marker).exists()
        if present and not (resume or overwrite):
            raise BadInput(f"{str(folder)!r} already holds a {what} result ({marker}); rerun with --resume to "
                           "continue it, --overwrite to replace it, or choose another --out")
        if resume and not present:
            raise BadInput(f"cannot resume: {str(folder)!r} holds no {what} result ({marker}); run without "
                           "--resume to start it")
        replaced = False
        if overwrite and present:
            try:
                for name in (marker, *clear):
                    _remove(folder / name)
            except OSError as e:
                raise write_error(folder, e) from None
            replaced = True
        yield Claim(path=folder, resuming=bool(resume), replaced=replaced)
    finally:
        if fd is not None:
            os.close(fd)  # closing the descriptor releases the flock


def content_hash(*parts: Any) -> str:
    """SHA-256 hex digest of arrays (dtype, shape and bytes), strings, numbers and JSON-able values, in order.

    Args:
        parts: NumPy arrays (hashed by dtype, shape and raw bytes, so NaN patterns count) or JSON-able values.
    """
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\0")
    return h.hexdigest()


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def differences(stored: Mapping, current: Mapping) -> list[str]:
    """The dotted keys whose values differ between two nested fingerprints, with both values.

    Returns:
        ``["hormones.PTH_osteoporosis_pM: 2.954 in the result, 3.1 now", ...]`` (sorted by key; empty when equal).
    """
    a, b = _flatten(json.loads(json.dumps(stored, default=str))), _flatten(json.loads(json.dumps(current, default=str)))
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k, "<absent>") != b.get(k, "<absent>"):
            out.append(f"{k}: {_short(a.get(k, '<absent>'))} in the result, {_short(b.get(k, '<absent>'))} now")
    return out


def _short(v: Any) -> str:
    s = json.dumps(v) if not isinstance(v, str) else v
    return s if len(s) <= 40 else s[:16] + "..." + s[-8:]


def check_same(stored: Mapping | None, current: Mapping, *, out_dir, what: str = "run") -> None:
    """Refuse to resume a result whose fingerprint differs from the current inputs, naming what differs.

    Args:
        stored: the fingerprint saved with the result (None: the result has none, e.g. an older version wrote it).
        current: the fingerprint of the inputs given now.
        out_dir: the result folder, for the message.
        what: what the folder holds, for the message.

    Raises:
        BadInput: the fingerprints differ (up to three differences are named) or ``stored`` is missing.
    """
    if stored is None:
        raise BadInput(f"cannot resume the {what} in {str(out_dir)!r}: it was written without a fingerprint of its "
                       "inputs (an older taichi-bone); rerun with --overwrite or choose another --out")
    diff = differences(stored, current)
    if diff:
        more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
        raise BadInput(f"cannot resume the {what} in {str(out_dir)!r}: it was made from different inputs "
                       f"({'; '.join(diff[:3])}{more}); rerun with the same inputs, or with --overwrite, "
                       "or choose another --out")


def portable_path(path, folder) -> str:
    """``path`` as a result records it: a file of the installed package as ``taichi_bone/...``, anything else
    relative to ``folder`` (the result folder), so that no result names a folder of the user's machine."""
    p = Path(path).resolve()
    package = Path(__file__).resolve().parent
    if p.is_relative_to(package):
        return f"{package.name}/{p.relative_to(package).as_posix()}"
    return Path(os.path.relpath(p, Path(folder).resolve())).as_posix()


def portable_meta(meta: Mapping, folder) -> dict:
    """A section's metadata with every absolute ``source`` path made :func:`portable_path`."""
    out = {}
    for k, v in meta.items():
        if isinstance(v, Mapping):
            v = portable_meta(v, folder)
        elif k == "source" and isinstance(v, str) and Path(v).is_absolute():
            v = portable_path(v, folder)
        out[k] = v
    return out
