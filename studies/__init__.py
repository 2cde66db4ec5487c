"""The studies bundled with tolalloc, installed as the package ``tolalloc.studies``.

In a checkout they sit at the top (``studies/line_scan_paper.toml``, as the
README's Quick start uses them); in an installed package this folder is
``tolalloc/studies`` beside the code. :func:`path` finds a study in either.
"""

from __future__ import annotations

from pathlib import Path

from tolalloc.errors import ParameterError

FOLDER = Path(__file__).resolve().parent


def names() -> list[str]:
    """The bundled studies' file names (``line_scan_paper.toml``), sorted."""
    return sorted(p.name for p in FOLDER.glob("*.toml"))


def path(name: str) -> Path:
    """The path of a bundled study.

    Parameters
    ----------
    name : str
        Its file name, with or without ``.toml`` (``"line_scan_paper"``).

    Returns
    -------
    Path
        The study file, to pass to :func:`tolalloc.load_study`.
    """
    file = name if name.endswith(".toml") else f"{name}.toml"
    found = FOLDER / file
    if Path(file).name != file or not found.is_file():
        raise ParameterError("name", f"no bundled study {name!r}; there are {names()}")
    return found
