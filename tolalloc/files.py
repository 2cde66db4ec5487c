"""Writing outputs atomically: a temporary file in the target's folder, then a
rename (replace) or a hard link (never overwrite), so that an interrupted run
never leaves a half-written file."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from tolalloc.errors import TolallocError


def write_atomic(path, data: str | bytes, overwrite: bool) -> Path:
    """Write ``data`` to ``path`` in one step; refuse an existing file unless ``overwrite``.

    The folder is created if missing.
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
    except OSError as exc:
        raise TolallocError(f"cannot write ({exc.strerror})", str(path)) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
