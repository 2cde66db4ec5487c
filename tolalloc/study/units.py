"""Drawing units for tolerances: factors to the model's internal mm and rad, and
the kind (linear or angular) of an error source."""

from __future__ import annotations

import math
from typing import Literal

LINEAR_UNITS = {"mm": 1.0, "um": 1e-3, "nm": 1e-6}
ANGULAR_UNITS = {
    "rad": 1.0,
    "mrad": 1e-3,
    "urad": 1e-6,
    "deg": math.pi / 180.0,
    "arcmin": math.pi / (180.0 * 60.0),
    "arcsec": math.pi / (180.0 * 3600.0),
}
DEFAULT_UNITS = {"linear": "um", "angular": "arcsec"}
#: Units that the model's Jacobian is expressed in, per kind of source.
MODEL_UNITS = {"linear": "mm", "angular": "rad"}


def source_kind(name: str) -> Literal["linear", "angular"]:
    """Whether error source ``name`` is a displacement or a rotation.

    Sources are named ``delta<joint><axis>`` (linear, along an axis) and
    ``eps<joint><axis>`` (angular, about it), as the chain names them.

    Parameters
    ----------
    name : str
        A source name such as ``"delta12x"`` or ``"eps56y"``.

    Returns
    -------
    {"linear", "angular"}
    """
    return "linear" if name.startswith("delta") else "angular"


def factor(unit: str, kind: str) -> float:
    """Model units (mm or rad) per one drawing ``unit`` of a ``kind`` source.

    Raises
    ------
    KeyError
        If ``unit`` is not a known unit for ``kind``.
    """
    table = LINEAR_UNITS if kind == "linear" else ANGULAR_UNITS
    return table[unit]
