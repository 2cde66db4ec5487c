"""The error sources' tolerance bands, in drawing units, as a study states them.

A study's ``[tolerances]`` table maps a source name to either a number (a
symmetric band +-t with the default distribution) or an inline table::

    delta12x = 10                                   # +-10 um
    eps15y   = { band = 20, distribution = "uniform" }
    delta23sx = { band = [-5, 8], shift = 1.0 }     # asymmetric, mean shifted
    eps34z   = { value = 3.0 }                      # measured on this machine

A source the table does not name is exactly zero.
"""

from __future__ import annotations

from dataclasses import dataclass

from ._reader import Reader

DISTRIBUTIONS = ("normal", "uniform", "triangular", "truncnormal")
DEFAULTS = {"distribution": "normal", "coverage": 3.0}
_KEYS = ("band", "value", "distribution", "coverage", "shift", "shift_fraction")


@dataclass(frozen=True)
class Tolerance:
    """One source's band and how its values are distributed within it.

    Attributes
    ----------
    name : str
    lower, upper : float
        Band limits in drawing units (um or arcsec by default).
    distribution : str
        One of :data:`DISTRIBUTIONS`.
    coverage : float
        Half the band in standard deviations (normal and truncated normal).
    shift : float
        Mean shift from the band's centre, drawing units.
    value : float or None
        A fixed measured value; then the band is ``(value, value)``.
    """

    name: str
    lower: float
    upper: float
    distribution: str = DEFAULTS["distribution"]
    coverage: float = DEFAULTS["coverage"]
    shift: float = 0.0
    value: float | None = None

    @property
    def half_width(self) -> float:
        return 0.5 * (self.upper - self.lower)

    @property
    def mean(self) -> float:
        if self.value is not None:
            return self.value
        return 0.5 * (self.upper + self.lower) + self.shift


def _band(r: Reader, value, loc):
    if isinstance(value, list):
        if len(value) != 2:
            r.fail(
                loc, f"expected a number t (for +-t) or [lower, upper], got a list of {len(value)}"
            )
        lo, hi = (r.as_number(v, f"{loc}[{i}]") for i, v in enumerate(value))
        if not lo < hi:
            r.fail(loc, f"expected lower < upper, got [{lo}, {hi}]")
        return lo, hi
    t = r.as_number(value, loc)
    if t <= 0:
        r.fail(loc, f"expected a band greater than zero, got {t}")
    return -t, t


def parse_tolerance(r: Reader, name: str, entry, defaults: dict) -> Tolerance:
    loc = f"[tolerances] {name}"
    if not isinstance(entry, dict):
        entry = {"band": entry}
    r.keys(entry, _KEYS, loc)
    if "value" in entry:
        if len(entry) > 1:
            r.fail(loc, "a fixed 'value' takes no band, distribution or shift")
        v = r.number(entry, "value", loc)
        return Tolerance(name, v, v, value=v)
    if "band" not in entry:
        r.fail(f"{loc}.band", "missing required key (or give a fixed 'value')")
    lo, hi = _band(r, entry["band"], f"{loc}.band")
    dist = r.string(entry, "distribution", loc, defaults["distribution"], DISTRIBUTIONS)
    coverage = r.number(entry, "coverage", loc, defaults["coverage"], "positive")
    shift = r.number(entry, "shift", loc, 0.0)
    if "shift_fraction" in entry:
        if "shift" in entry:
            r.fail(loc, "give 'shift' or 'shift_fraction', not both")
        shift = r.number(entry, "shift_fraction", loc) * 0.5 * (hi - lo)
    tol = Tolerance(name, lo, hi, dist, coverage, shift)
    if not lo < tol.mean < hi:
        r.fail(
            f"{loc}.shift", f"mean shift puts the mean at {tol.mean:g}, outside [{lo:g}, {hi:g}]"
        )
    return tol


def parse_tolerances(r: Reader, doc: dict, sources) -> dict[str, Tolerance]:
    """Tolerances by source name, validated against the chain's ``sources``."""
    defaults_table = r.table(doc, "defaults", "[defaults]", {})
    r.keys(defaults_table, DEFAULTS, "[defaults]")
    defaults = {
        "distribution": r.string(
            defaults_table, "distribution", "[defaults]", DEFAULTS["distribution"], DISTRIBUTIONS
        ),
        "coverage": r.number(
            defaults_table, "coverage", "[defaults]", DEFAULTS["coverage"], "positive"
        ),
    }
    table = r.table(doc, "tolerances", "[tolerances]")
    known = set(sources)
    out = {}
    for name, entry in table.items():
        if name not in known:
            r.fail(
                f"[tolerances] {name}",
                f"unknown source; the chain's sources are {_sample(sources)}",
            )
        out[name] = parse_tolerance(r, name, entry, defaults)
    return out


def _sample(sources) -> str:
    shown = ", ".join(sources[:6])
    return f"{shown}, ... ({len(sources)} in all)" if len(sources) > 6 else shown
