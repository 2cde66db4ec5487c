"""Lazy re-exports for a package's ``__init__``: names imported on first use.

Importing a submodule runs its package's ``__init__`` first, so an ``__init__``
that imported its public names eagerly would make ``import tolalloc.study.loader``
pay for everything beside it (cvxpy alone takes most of a second). The names
are listed once, with the module that defines them, and resolved on access.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module


def lazy_exports(
    package: str, names: dict[str, str], eager: dict[str, object] | None = None
) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of a package with lazily imported names.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    names : dict of str to str
        Each public name, and the module (absolute) that defines it.
    eager : dict, optional
        The package's globals, whose names ``__dir__`` lists too.

    Returns
    -------
    getattr : callable
        ``getattr(name)``: the object, imported from its module on first use.
    dir : callable
        ``dir()``: the package's globals and every lazy name, sorted.
    """

    def __getattr__(name: str) -> object:
        if name in names:
            return getattr(import_module(names[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(eager or ()) | set(names))

    return __getattr__, __dir__
