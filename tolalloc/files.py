"""Writing outputs atomically and safely.

A temporary file in the target's folder, then a rename (replace) or a hard link
(never overwrite), so that an interrupted run never leaves a half-written file.
Writers of one target take a lock file beside it (``.NAME.lock``), so that two
runs writing the same report at once are serialised, and a temporary file of
ours found while holding the lock can only be a leftover of a killed run: it is
removed. :func:`check_output_path` checks a target before any computation, and
:func:`snapshot` lets a long run notice that another run replaced its output
meanwhile.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tolalloc.errors import ParameterError, TolallocError


@dataclass(frozen=True)
class Snapshot:
    """What a target looked like: ``None`` fields when it did not exist."""

    inode: int | None
    mtime_ns: int | None


@dataclass(frozen=True)
class Written:
    """The outcome of :func:`write_atomic`.

    Attributes
    ----------
    path : Path
        The file written.
    replaced_other_run : bool
        True when the target was changed by someone else between the caller's
        :func:`snapshot` and this write (the other run's output was replaced).
    """

    path: Path
    replaced_other_run: bool = False


def snapshot(path: str | os.PathLike) -> Snapshot:
    """The target's identity now (inode and modification time), for :func:`write_atomic`."""
    try:
        st = os.stat(path)
    except OSError:
        return Snapshot(None, None)
    return Snapshot(st.st_ino, st.st_mtime_ns)


def _name_max(folder: Path) -> int:
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        return os.pathconf(probe, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


#: The bytes that mark a file as a tolalloc report, which ``review`` may replace: the
#: generator tag, and the title of reports written before the tag.
REPORT_MARKS = (b'<meta name="generator" content="tolalloc">', b"<title>Design review: ")
#: How much of an existing file is read to find a mark.
_HEAD_BYTES = 4096


def replaceable(path: Path, marks: tuple[bytes, ...]) -> bool:
    """Whether an existing ``path`` may be replaced: any file if ``marks`` is empty, else
    only one whose first bytes hold one of them (an earlier output of the same kind)."""
    if not marks:
        return True
    try:
        with open(path, "rb") as fh:
            head = fh.read(_HEAD_BYTES)
    except OSError:
        return False
    return any(mark in head for mark in marks)


def _probe(folder: Path) -> bool:
    """Whether a file can be created in ``folder``: tried, as permissions alone do not say
    (root passes ``os.access`` on a read-only file system)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tolalloc-probe.", suffix=".tmp", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(tmp)
    return True


def check_output_path(
    path: str | os.PathLike, overwrite: bool, parameter: str = "path", marks: tuple = ()
) -> Path:
    """Check that ``path`` can be written, before any computation.

    Parameters
    ----------
    path : str or path-like
        The output file.
    overwrite : bool
        Whether an existing file may be replaced.
    parameter : str
        The parameter's name, for the error.
    marks : tuple of bytes
        With ``overwrite``, replace only an existing file that holds one of these in its
        first bytes (:data:`REPORT_MARKS`: an earlier report, never a study or a table).

    Returns
    -------
    Path
        ``path`` as a Path.

    Raises
    ------
    ParameterError
        The path is a folder, names a hidden or special file (``.``, ``..``),
        is too long for the file system, exists when it may not, or its folder
        cannot be created or written.
    """
    path = Path(path)
    name = path.name
    if name in ("", ".", ".."):
        raise ParameterError(parameter, f"{str(path)!r} is a folder; give a file name")
    # The temporary file's name is longer than the target's: prefix '.', suffix '.XXXXXXXX.tmp'.
    limit = _name_max(path.parent) - len(".") - len(".XXXXXXXX.tmp")
    if len(os.fsencode(name)) > limit:
        raise ParameterError(
            parameter, f"file name is {len(os.fsencode(name))} bytes; at most {limit} fit here"
        )
    if path.is_dir():
        raise ParameterError(parameter, f"{str(path)!r} is a folder; give a file name")
    if name.startswith("."):
        raise ParameterError(parameter, f"{name!r} would be a hidden file; give a plain name")
    if not overwrite and path.exists():
        raise ParameterError(
            parameter, f"{str(path)!r} exists already; it is never overwritten (choose another)"
        )
    if overwrite and path.exists() and not replaceable(path, marks):
        raise ParameterError(
            parameter,
            f"{str(path)!r} exists and is not an earlier report; it is not overwritten "
            "(choose another name)",
        )
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not _probe(folder):
        raise ParameterError(parameter, f"cannot write in the folder {str(folder)!r}")
    return path


@contextmanager
def _locked(path: Path):
    lock = path.parent / f".{path.name}.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # a second writer waits here
        yield
    finally:
        os.close(fd)


def _remove_stale(path: Path) -> None:
    """Remove our own temporary files of ``path``: with the lock held, none is in use."""
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        try:
            tmp.unlink()
        except OSError:
            pass


def write_atomic(path: str | os.PathLike, data: str | bytes, overwrite: bool) -> Path:
    """Write ``data`` to ``path`` in one step; refuse an existing file unless ``overwrite``.

    The folder is created if missing; see :func:`write_output` for the parameters.
    """
    return write_output(path, data, overwrite).path


def write_output(
    path: str | os.PathLike,
    data: str | bytes,
    overwrite: bool,
    previous: Snapshot | None = None,
    marks: tuple = (),
) -> Written:
    """Write ``data`` to ``path`` in one step, under the target's lock.

    Parameters
    ----------
    path : str or path-like
        The target file; its folder is created if missing.
    data : str or bytes
        The whole content.
    overwrite : bool
        Replace an existing file (atomically) instead of refusing it.
    previous : Snapshot, optional
        The target as the caller saw it when it started; if it has changed
        since, the result's ``replaced_other_run`` is True.
    marks : tuple of bytes
        Replace only a file that holds one of these (see :func:`check_output_path`).

    Returns
    -------
    Written
        The path and whether another run's output was replaced.
    """
    path = Path(path)
    if not overwrite and path.exists():
        raise TolallocError(
            "exists already; it is never overwritten (choose another name)", str(path)
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TolallocError(
            f"cannot create the folder ({exc.strerror})", str(path.parent)
        ) from None
    try:
        with _locked(path):
            _remove_stale(path)
            replaced = previous is not None and snapshot(path) != previous
            if overwrite and path.exists() and not replaceable(path, marks):
                raise TolallocError(  # appeared during the run: still not ours to replace
                    "exists and is not an earlier report; it is not overwritten", str(path)
                )
            _write_locked(path, data, overwrite)
    except OSError as exc:
        raise TolallocError(f"cannot write ({exc.strerror})", str(path)) from None
    return Written(path, replaced)


def _write_locked(path: Path, data: str | bytes, overwrite: bool) -> None:
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are ordinary files
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)  # fails if path appeared meanwhile: no clobbering
    except FileExistsError:
        raise TolallocError("exists already; it is never overwritten", str(path)) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
