"""The one exception type the CLI turns into a clear message and exit code 2."""

from __future__ import annotations


class TolallocError(Exception):
    """A user-facing error: bad study, bad CSV, bad option.

    Parameters
    ----------
    message : str
        What was expected and what was found.
    path : str, optional
        The file the problem is in.
    key : str, optional
        The key (``[camera] focal_length_mm``) or column the problem is at.
    """

    def __init__(self, message: str, path: str | None = None, key: str | None = None):
        self.path = path
        self.key = key
        self.detail = message
        where = ": ".join(str(p) for p in (path, key) if p)
        super().__init__(f"{where}: {message}" if where else message)
