"""Study files: load and validate a TOML description of one machine.

A study holds the kinematic chain, the camera, the field of object points, the
drawing units, the tolerance bands and the pixel-error budget. Every problem
in the file is reported as a :class:`~tolalloc.errors.StudyError` naming the
file, the key and what was expected; nothing is half-loaded.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import math
import os
import re
import tomllib
import warnings
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from tolalloc import arguments
from tolalloc.errors import ParameterError, StudyError
from tolalloc.model.camera import LineScanCamera
from tolalloc.model.chain import Chain, Joint
from tolalloc.model.error_model import ErrorModel
from tolalloc.model.resolution import periodic_resolution_warnings
from tolalloc.study import units as u
from tolalloc.study.calibration import Calibration, parse_calibration, rank_problem
from tolalloc.study.costs import CostModel
from tolalloc.study.reader import Reader
from tolalloc.study.steps import SERIES
from tolalloc.study.tolerances import (
    Tolerance,
    parse_cost_defaults,
    parse_notes,
    parse_tolerances,
    unknown_source,
)
from tolalloc.study.types import NOTE_KEYS, StudyWarning
from tolalloc.study.units import source_kind

_TOP = (
    "study",
    "units",
    "camera",
    "field",
    "chain",
    "defaults",
    "tolerances",
    "budget",
    "costs",
    "allocation",
    "revision",
    "calibration",
    "measurand",
)
#: A study's name names its report and revision files: not hidden, so not led by a dot.
_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")
#: A revision names the next revision's file (``<name>_rev<R>.toml``) and its ``[study] name``.
_REVISION = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class Budget:
    """Error budgets and the yield they must be met with.

    A budget that is not set is ``inf`` (it then never binds): ``x_px`` and
    ``y_px`` may be left out when ``length_um`` is set.

    Attributes
    ----------
    x_px, y_px : float
        Image error budget per direction, pixels.
    yield_target : float
    length_um : float
        Budget on every measured length's change, object um (``inf``: none).
    """

    x_px: float
    y_px: float
    yield_target: float = 0.9973
    length_um: float = float("inf")


#: The keys of a revision's ``[revision]`` table, in the order they are written
#: (:mod:`tolalloc.study.revisions` writes them; :func:`load_study` accepts no others).
REVISION_KEYS = (
    "parent_revision",
    "parent_sha256",
    "date",
    "method",
    "budget_x_px",
    "budget_y_px",
    "yield_target",
    "cost",
    "status",
    "verified_yield",
    "yield_ci",
    "samples",
    "verified_samples",
    "verdict_ci",
    "seed",
    "verified_seed",
    "surrogate_scale",
    "tolalloc_version",
)


@dataclass(frozen=True)
class AllocationSettings:
    """The study's ``[allocation]`` table: how ``allocate`` (and ``review``) allocate.

    Attributes
    ----------
    enabled : bool
        Whether ``review`` runs an allocation.
    method : {"rss", "wc"}
    coverage : float
        RSS: the stack is ``coverage * sqrt(sum (a_i sigma_i)^2)``.
    samples : int
        Monte Carlo machines per verification run.
    step_linear, step_angular : float
        Drawing steps the bands are rounded to (drawing units). Default :data:`STEP`
        (1 um, 1 arcsec) in the study's units.
    series : str or None
        Round to a preferred-number series instead (R5, R10, R20).
    general_linear, general_angular : float
        The general tolerance of each kind (drawing units): the loosest band the
        allocation proposes for a source without its own ``max``, and the band of a
        source with no sensitivity. Default :data:`GENERAL` in the study's units.
    loosest_factor : float or None
        Optional second cap: no band looser than this many times its current
        half-width (it makes the cap depend on the revision; unset by default).
    """

    enabled: bool = False
    method: str = "rss"
    coverage: float = 3.0
    samples: int = 16384
    step_linear: float = 1.0
    step_angular: float = 1.0
    series: str | None = None
    general_linear: float = 100.0
    general_angular: float = 300.0
    loosest_factor: float | None = None

    def step(self, kind: str) -> float:
        """The drawing step of a ``"linear"`` or ``"angular"`` band (drawing units)."""
        return self.step_linear if kind == "linear" else self.step_angular

    def general(self, kind: str) -> float:
        """The general tolerance of a ``"linear"`` or ``"angular"`` band (drawing units)."""
        return self.general_linear if kind == "linear" else self.general_angular


#: Default general tolerances: +-100 um (ISO 2768-1 class f holds +-100 um from 6 to 30 mm
#: and +-150 um from 30 to 120 mm) and +-300 arcsec (+-5', ISO 2768-1's angular tolerance for
#: legs over 400 mm; ISO 2768-2 class H perpendicularity, 0.2 mm over 100 mm, is 412 arcsec).
GENERAL = {"linear": (100.0, "um"), "angular": (300.0, "arcsec")}
#: Default drawing steps: 1 um and 1 arcsec.
STEP = {"linear": (1.0, "um"), "angular": (1.0, "arcsec")}


@dataclass(frozen=True, eq=False)
class Study:
    """A validated study. Build one with :func:`load_study`.

    Attributes
    ----------
    path : Path
        The study file.
    sha256 : str
        SHA-256 of the file's bytes (a revision records its parent's).
    name, title : str
        The ``[study]`` name (letters, digits, ``_.-``) and its title.
    revision : str
        The drawing revision (``"A"`` by default).
    parent : str or None
        The parent revision's file, relative to this file's folder.
    chain : Chain
        The kinematic chain: object and camera branches, one prismatic rail.
    camera : LineScanCamera
    field_mm : ndarray, shape (m, 2)
        Object points ``(x, y)``, mm.
    units : dict
        ``"linear"`` and ``"angular"`` drawing units.
    tolerances : dict of str to Tolerance
        Each named source's band; a source not named is exactly zero.
    budget : Budget
        Pixel budget and yield target.
    allocation : AllocationSettings
        The ``[allocation]`` table.
    costs : dict of str to CostModel
        Default cost model per kind (``"linear"``, ``"angular"``).
    record : dict
        The ``[revision]`` table of a written revision (keys :data:`REVISION_KEYS`).
    calibration : Calibration
        The ``[calibration]`` table and ``[[measurand]]`` entries (``model = "none"``
        without them).
    """

    path: Path
    sha256: str
    name: str
    title: str
    revision: str
    parent: str | None
    chain: Chain
    camera: LineScanCamera
    field_mm: np.ndarray = field(repr=False)
    units: dict = field(repr=False)
    tolerances: dict[str, Tolerance] = field(repr=False)
    budget: Budget = field(repr=False)
    allocation: AllocationSettings = field(default_factory=AllocationSettings, repr=False)
    costs: dict = field(default_factory=dict, repr=False)
    record: dict = field(default_factory=dict, repr=False)
    calibration: Calibration = field(default_factory=Calibration, repr=False)

    @property
    def sources(self) -> list[str]:
        return self.chain.sources

    @property
    def kinds(self) -> list[str]:
        """``"linear"`` or ``"angular"`` for each source."""
        return [source_kind(s) for s in self.sources]

    @cached_property
    def scale(self) -> np.ndarray:
        """Model units (mm or rad) per drawing unit, shape (S,)."""
        return np.array([u.factor(self.units[k], k) for k in self.kinds])

    @cached_property
    def model(self) -> ErrorModel:
        return ErrorModel(self.chain, self.camera)

    def drawing_units(self, name: str) -> str:
        """The drawing unit of a source's band (``"um"``, ``"arcsec"``, ...).

        Parameters
        ----------
        name : str
            A source name of the chain (``delta12x``, ``eps15y``).

        Returns
        -------
        str
        """
        return self.units[source_kind(self._source("name", name))]

    def _source(self, parameter: str, name) -> str:
        """``name`` if it is a source of the chain, else a ParameterError naming ``parameter``."""
        if not isinstance(name, str):
            raise ParameterError(parameter, f"expected a source name, got {name!r}")
        if name not in self.sources:
            raise ParameterError(parameter, unknown_source(name, self.sources))
        return name

    def _half_widths(self, half_widths, zero: bool = False) -> dict:
        """``half_widths`` checked: a dict of banded sources to finite half-widths > 0
        (or >= 0 with ``zero``: a band of zero holds the source at its centre)."""
        if not isinstance(half_widths, dict):
            raise ParameterError(
                "half_widths",
                f"expected a dict of source name to half-width, got {type(half_widths).__name__}",
            )
        for name, t in half_widths.items():
            tol = self.tolerances.get(self._source("half_widths", name))
            if tol is None or not tol.random:
                what = "has no band" if tol is None else "is a fixed value, not a band"
                raise ParameterError("half_widths", f"{name} {what} in this study")
            unit = f" of {self.drawing_units(name)} for {name}"
            if not (zero and not isinstance(t, bool) and t == 0):
                arguments.positive_number("half_widths", t, unit)
        return half_widths

    def cost_of(self, name: str) -> CostModel:
        """The cost model of a source: its own, or its kind's default.

        Parameters
        ----------
        name : str
            A source name of the chain.

        Returns
        -------
        CostModel
        """
        tol = self.tolerances.get(self._source("name", name))
        if tol is not None and tol.cost is not None:
            return tol.cost
        return self.costs[source_kind(name)]

    def cost(self, half_widths: dict | None = None) -> float:
        """The cost of every random band, locked ones included (the one definition of cost).

        Parameters
        ----------
        half_widths : dict, optional
            Source name to half-width (drawing units) for the sources whose
            band is to be priced at another value; the others are priced at
            their current band.

        Returns
        -------
        float
            Sum of each band's cost model at its half-width (the cost models' unit).

        Raises
        ------
        ParameterError
            A name that is not a banded source, or a half-width that is not a finite
            number > 0.
        """
        half_widths = {} if half_widths is None else self._half_widths(half_widths)
        bands = {n: t.half_width for n, t in self.tolerances.items() if t.random}
        return float(sum(self.cost_of(n).value(t) for n, t in (bands | half_widths).items()))

    @property
    def parent_path(self) -> Path | None:
        """The parent revision's file, relative paths taken from this file's folder."""
        return None if self.parent is None else (self.path.parent / self.parent)

    def with_bands(self, half_widths: dict) -> Study:
        """A copy whose named sources have new half-widths about their band centres.

        Parameters
        ----------
        half_widths : dict of str to float
            Source name to half-width, drawing units (>= 0: zero holds the source at its
            centre); a source's centre, shift, distribution and bounds are kept.

        Returns
        -------
        Study

        Raises
        ------
        ParameterError
            A name that is not a banded source, or a half-width that is not a finite
            number >= 0.
        """
        tolerances = dict(self.tolerances)
        for name, t in self._half_widths(half_widths, zero=True).items():
            tol = tolerances[name]
            centre = 0.5 * (tol.lower + tol.upper)
            tolerances[name] = replace(tol, lower=centre - t, upper=centre + t)
        return replace(self, tolerances=tolerances)

    def with_calibration(self, model: str, degree: int = 0) -> Study:
        """The same study fitting another calibration model (``--calibration``).

        Parameters
        ----------
        model : str
            One of :data:`tolalloc.study.calibration.MODELS`.
        degree : int
            Polynomial total degree, 2 to :data:`~tolalloc.study.calibration.MAX_DEGREE`
            (``model = "polynomial"`` only; 0 for every other model).

        Raises
        ------
        ParameterError
            An unknown model, or a degree out of range or given to another model.
        StudyError
            The study's target cannot determine the model, or lies beyond the pinhole's
            side or the rail travel (key ``[calibration] target``).
        """
        study = replace(self, calibration=self.calibration.with_model(model, degree))
        _check_target(Reader(self.path), study)
        return study


def load_study(path: str | os.PathLike) -> Study:
    """Load and validate a study file.

    Parameters
    ----------
    path : str or path-like
        The study's TOML file; files it names (rail tables) are found from its folder.

    Returns
    -------
    Study

    Raises
    ------
    ParameterError
        ``path`` is not a path (bytes are not taken: give a str).
    StudyError
        Naming the file, the key and what was expected.
    """
    if not isinstance(path, str | os.PathLike):
        raise ParameterError("path", f"expected a study file's path, got {path!r}")
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise StudyError(f"cannot read study file ({exc.strerror})", str(path)) from None
    try:
        # utf-8-sig: a byte-order mark (some Windows editors write one) is not a statement
        doc = tomllib.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise StudyError(f"not valid TOML: {exc}", str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        hint = ""
        if str(exc).startswith("Cannot overwrite a value"):
            hint = " (a key given twice, or a table that sets a key already set)"
        raise StudyError(f"not valid TOML: {exc}{hint}", str(path)) from None
    r = Reader(path)
    r.keys(doc, _TOP, "top level")
    meta = _parse_meta(r, doc)
    chain = _parse_chain(r, doc)
    study = Study(
        path=path,
        sha256=hashlib.sha256(raw).hexdigest(),
        chain=chain,
        camera=_parse_camera(r, doc),
        field_mm=_parse_field(r, doc),
        units=_parse_units(r, doc),
        tolerances=parse_tolerances(r, doc, chain.sources, chain.rail_joint, _joint_notes(r, doc)),
        budget=_parse_budget(r, doc),
        allocation=_parse_allocation(r, doc),
        costs=parse_cost_defaults(r, doc),
        record=_parse_record(r, doc),
        **meta,
    )
    _check_magnitudes(r, study)
    cal = parse_calibration(path, doc, study.field_mm, study.tolerances, study.sources)
    study = replace(study, calibration=cal)
    _check_geometry(r, study)
    return study


def _parse_meta(r: Reader, doc):
    t = r.table(doc, "study", "[study]")
    r.keys(t, ("name", "title", "revision", "parent"), "[study]")
    name = r.string(t, "name", "[study]")
    if not _NAME.match(name):
        r.fail(
            "[study] name",
            f"expected letters, digits, '_', '.' or '-' only, not starting with '.' (it names "
            f"the report and revision files), got {name!r}",
        )
    revision = r.string(t, "revision", "[study]", "A")
    if not _REVISION.match(revision):
        r.fail(
            "[study] revision",
            "expected letters, digits, '_', '.' or '-' only, starting with a letter or digit "
            f"(it is part of the revision's file name, <name>_rev<R>.toml), got {revision!r}",
        )
    return {
        "name": name,
        "title": r.string(t, "title", "[study]", name),
        "revision": revision,
        "parent": r.string(t, "parent", "[study]", None) if "parent" in t else None,
    }


def _parse_allocation(r: Reader, doc) -> AllocationSettings:
    t = r.table(doc, "allocation", "[allocation]", {})
    w = "[allocation]"
    r.keys(t, AllocationSettings.__dataclass_fields__, w)
    d = AllocationSettings()
    enabled = t.get("enabled", d.enabled)
    if not isinstance(enabled, bool):
        r.fail(f"{w} enabled", f"expected true or false, got {enabled!r}")
    return AllocationSettings(
        enabled=enabled,
        method=r.string(t, "method", w, d.method, ("rss", "wc")),
        coverage=r.number(t, "coverage", w, d.coverage, "positive"),
        samples=r.integer(t, "samples", w, d.samples, minimum=1),
        step_linear=_in_units(r, t, doc, "step_linear", "linear", STEP),
        step_angular=_in_units(r, t, doc, "step_angular", "angular", STEP),
        series=r.string(t, "series", w, None, SERIES) if "series" in t else None,
        general_linear=_in_units(r, t, doc, "general_linear", "linear", GENERAL),
        general_angular=_in_units(r, t, doc, "general_angular", "angular", GENERAL),
        loosest_factor=(
            r.number(t, "loosest_factor", w, check="positive") if "loosest_factor" in t else None
        ),
    )


def _in_units(r: Reader, t: dict, doc, key: str, kind: str, defaults: dict) -> float:
    """``[allocation] <key>`` in drawing units, its default (``defaults[kind]``, a value and
    its unit) converted to the study's units (``[units]`` is checked before ``[allocation]``),
    so that a study drawn in mm or degrees gets the same steps and caps as one in um."""
    if key in t:
        return r.number(t, key, "[allocation]", check="positive")
    value, unit = defaults[kind]
    units = doc.get("units", {})
    drawing = units.get(kind, u.DEFAULT_UNITS[kind]) if isinstance(units, dict) else unit
    return value * u.factor(unit, kind) / u.factor(drawing, kind)


def _parse_record(r: Reader, doc) -> dict:
    t = r.table(doc, "revision", "[revision]", {})
    r.keys(t, REVISION_KEYS, "[revision]")
    sha = t.get("parent_sha256")
    if sha is not None and not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
        r.fail("[revision] parent_sha256", f"expected 64 hex digits (SHA-256), got {sha!r}")
    for key, value in t.items():  # the provenance a reviewer relies on: each as written
        problem = _RECORD_CHECKS.get(key, lambda v: None)(value)
        if problem:
            r.fail(f"[revision] {key}", f"expected {problem}, got {value!r}")
    return dict(t)


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and not math.isnan(v)


def _whole(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _date(v) -> bool:
    try:
        dt.date.fromisoformat(v)
    except (TypeError, ValueError):
        return False
    return True


def _interval(v) -> bool:
    return (
        isinstance(v, list) and len(v) == 2 and all(_number(x) and 0 <= x <= 1 for x in v)
        and v[0] <= v[1]
    )  # fmt: skip


#: Per ``[revision]`` key, what it must be (None when it is), as allocate writes it.
_RECORD_CHECKS = {
    "parent_revision": lambda v: (
        None
        if isinstance(v, str) and _REVISION.match(v)
        else ("a revision (letters, digits, '_', '.' or '-')")
    ),
    "date": lambda v: None if _date(v) else "a date YYYY-MM-DD",
    "method": lambda v: None if v in ("rss", "wc") else "'rss' or 'wc'",
    "budget_x_px": lambda v: None if _number(v) and v > 0 else "a budget > 0 (px)",
    "budget_y_px": lambda v: None if _number(v) and v > 0 else "a budget > 0 (px)",
    "yield_target": lambda v: None if _number(v) and 0 < v < 1 else "a fraction between 0 and 1",
    "cost": lambda v: None if _number(v) and 0 <= v < math.inf else "a finite cost >= 0",
    "status": lambda v: None if v in ("verified", "unverified") else "'verified' or 'unverified'",
    "verified_yield": lambda v: None if _number(v) and 0 <= v <= 1 else "a fraction 0 to 1",
    "yield_ci": lambda v: None if _interval(v) else "[low, high], fractions 0 to 1, low <= high",
    "verdict_ci": lambda v: None if _interval(v) else "[low, high], fractions 0 to 1, low <= high",
    "samples": lambda v: None if _whole(v) else "a whole number of machines",
    "verified_samples": lambda v: None if _whole(v) else "a whole number of machines",
    "seed": lambda v: None if _whole(v) else "a whole number >= 0",
    "verified_seed": lambda v: (
        None
        if isinstance(v, str) and (v == "" or v.isdigit())
        else ("a seed as text (digits), or empty")
    ),
    "surrogate_scale": lambda v: None if _number(v) and 0 < v < math.inf else "a number > 0",
    "tolalloc_version": lambda v: None if isinstance(v, str) else "a version string",
}


def check_parent(study: Study, warn: bool = True) -> tuple[str, str | None]:
    """Whether a revision's parent file is still the file it was made from.

    Parameters
    ----------
    study : Study
        A revision (its ``[study] parent`` and ``[revision] parent_sha256``).
    warn : bool
        Also warn (:class:`StudyWarning`) when the parent is missing or changed.

    Returns
    -------
    (str, str or None)
        The state and, for ``"changed"`` and ``"missing"``, a one-line message:
        ``"none"`` (no parent named), ``"unrecorded"`` (no hash recorded: a
        hand-written revision, nothing to check), ``"same"`` (the parent's
        SHA-256 is the one recorded), ``"changed"`` (the parent was edited after
        the revision was made: differences from it now include those edits) or
        ``"missing"`` (the parent cannot be read).
    """
    if study.parent is None:
        return "none", None
    path, recorded = study.parent_path, study.record.get("parent_sha256")
    try:
        now = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        state = "missing"
        message = (
            f"{study.path}: parent {study.parent!r} cannot be read ({exc.strerror}): "
            f"revision {study.revision} cannot be compared with it"
        )
    else:
        if recorded is None or now == recorded:
            return ("unrecorded" if recorded is None else "same"), None
        state = "changed"
        message = (
            f"{study.path}: parent {study.parent!r} was edited after revision "
            f"{study.revision} was made from it (SHA-256 {now[:12]}... now, {recorded[:12]}... "
            "recorded): differences from it include those edits, not only this revision's"
        )
    if warn:
        warnings.warn(message, StudyWarning, stacklevel=2)
    return state, message


def _parse_units(r: Reader, doc):
    t = r.table(doc, "units", "[units]", {})
    r.keys(t, ("linear", "angular"), "[units]")
    return {
        "linear": r.string(t, "linear", "[units]", u.DEFAULT_UNITS["linear"], u.LINEAR_UNITS),
        "angular": r.string(t, "angular", "[units]", u.DEFAULT_UNITS["angular"], u.ANGULAR_UNITS),
    }


def _parse_camera(r: Reader, doc):
    t = r.table(doc, "camera", "[camera]")
    keys = ("focal_length_mm", "k1", "pixel_pitch_mm", "scan_pitch_mm")
    r.keys(t, keys, "[camera]")
    return LineScanCamera(
        focal_length_mm=r.number(t, "focal_length_mm", "[camera]", check="positive"),
        k1=_k1(r, t),
        pixel_pitch_mm=r.number(t, "pixel_pitch_mm", "[camera]", check="positive"),
        scan_pitch_mm=r.number(t, "scan_pitch_mm", "[camera]", check="positive"),
    )


def _parse_field(r: Reader, doc):
    t = r.table(doc, "field", "[field]")
    grid = [k for k in t if k in ("x_mm", "y_mm", "nx", "ny")]
    if "points" in t and grid:
        r.fail(
            "[field]",
            f"has both a grid ({', '.join(grid)}) and a list of points; give one or the other",
        )
    if "points" in t:
        r.keys(t, ("points",), "[field]")
        pts = t["points"]
        if not isinstance(pts, list) or not pts:
            r.fail("[field] points", "expected a non-empty list of [x_mm, y_mm] pairs")
        return np.array(
            [r.coordinates({"p": p}, "p", f"[field] points[{i}]") for i, p in enumerate(pts)]
        )
    r.keys(t, ("x_mm", "y_mm", "nx", "ny"), "[field]")
    x_lo, x_hi = r.coordinates(t, "x_mm", "[field]")
    y_lo, y_hi = r.coordinates(t, "y_mm", "[field]")
    nx = r.integer(t, "nx", "[field]", 11, minimum=1)
    ny = r.integer(t, "ny", "[field]", 11, minimum=1)
    for key, lo, hi, n in (("x_mm", x_lo, x_hi, nx), ("y_mm", y_lo, y_hi, ny)):
        if lo > hi or (lo == hi and n > 1):
            r.fail(f"[field] {key}", f"expected [low, high] with low < high, got [{lo}, {hi}]")
    r.count_points(nx * ny, "[field] nx * ny")
    X, Y = np.meshgrid(np.linspace(x_lo, x_hi, nx), np.linspace(y_lo, y_hi, ny), indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


#: |k1| beyond this is no lens: at the edge of a normal field (u ~ 0.3) it would move the
#: image by more than its own size.
MAX_K1 = 10.0


def _k1(r: Reader, t: dict) -> float:
    k1 = r.number(t, "k1", "[camera]", 0.0)
    if not abs(k1) <= MAX_K1:
        r.fail("[camera] k1", f"expected a radial distortion within +-{MAX_K1:g}, got {k1:g}")
    return k1


def _parse_budget(r: Reader, doc):
    t = r.table(doc, "budget", "[budget]")
    r.keys(t, ("x_px", "y_px", "yield", "length_um"), "[budget]")
    y = r.number(t, "yield", "[budget]", 0.9973)
    if not 0.0 < y < 1.0:
        r.fail("[budget] yield", f"expected a fraction between 0 and 1, got {y}")
    inf = float("inf")
    length = r.number(t, "length_um", "[budget]", check="positive") if "length_um" in t else inf
    if length < inf and "measurand" not in doc:
        r.fail("[budget] length_um", "a length budget needs one or more [[measurand]] entries")

    def image(key):  # optional only next to a length budget
        if key not in t and length < inf:
            return inf
        return r.number(t, key, "[budget]", check="positive")

    return Budget(image("x_px"), image("y_px"), y, length)


def _parse_joint(r: Reader, t, where):
    if not isinstance(t, dict):
        r.fail(where, f"expected a table, got {t!r}")
    r.keys(t, ("name", "type", "offset_mm", "travel_mm") + NOTE_KEYS, where)
    parse_notes(r, t, where)
    name = r.string(t, "name", where)
    if not re.fullmatch(r"[A-Za-z0-9]+", name):
        r.fail(f"{where} name", f"expected letters and digits only, got {name!r}")
    kind = r.string(t, "type", where, "fixed", ("fixed", "prismatic"))
    offset = r.numbers(t, "offset_mm", where, 3, [0.0, 0.0, 0.0])
    if kind == "fixed":
        if "travel_mm" in t:
            r.fail(f"{where} travel_mm", "only a prismatic joint has a travel")
        return Joint(name, offset)
    lo, hi = r.numbers(t, "travel_mm", where, 2)
    if not lo < hi:
        r.fail(f"{where} travel_mm", f"expected [low, high] with low < high, got [{lo}, {hi}]")
    return Joint(name, offset, prismatic=True, travel_mm=(lo, hi))


def _joint_notes(r: Reader, doc) -> dict[str, dict]:
    """Each joint's notes by joint name, in chain order (the chain is already valid)."""
    notes = {}
    for branch in ("object", "camera"):
        for i, t in enumerate(doc["chain"][branch]):
            notes[t["name"]] = parse_notes(r, t, f"[[chain.{branch}]] #{i + 1}")
    return notes


def _parse_chain(r: Reader, doc):
    t = r.table(doc, "chain", "[chain]")
    r.keys(t, ("object", "camera"), "[chain]")
    branches = {}
    for branch in ("object", "camera"):
        joints = t.get(branch)
        if not isinstance(joints, list) or not joints:
            r.fail(f"[[chain.{branch}]]", "missing: expected one or more joints")
        branches[branch] = tuple(
            _parse_joint(r, j, f"[[chain.{branch}]] #{i + 1}") for i, j in enumerate(joints)
        )
    chain = Chain(**branches)
    names = [j.name for j in chain.joints]
    for i, name in enumerate(names):
        if name in names[:i]:
            r.fail("[chain]", f"duplicate joint name {name!r}")
    rails = [j.name for j in chain.joints if j.prismatic]
    if len(rails) != 1:
        r.fail(
            "[chain]", f"expected exactly one prismatic joint (the guide rail), got {len(rails)}"
        )
    _check_source_names(r, chain)
    return chain


def _check_source_names(r: Reader, chain):
    # Names like joint "2" + "3x" vs "23" + "x" must not collide.
    sources = chain.sources
    if len(set(sources)) != len(sources):
        r.fail("[chain]", "joint names give clashing source names; rename a joint")


#: The largest error a band, a fixed value or an allocation bound may reach, per kind: a
#: metre and 45 degrees are far beyond any assembly, and beyond them the model's numbers
#: (and at 1e200 um its arithmetic) stop meaning anything.
LARGEST = {"linear": (1000.0, "mm"), "angular": (45.0, "deg")}


def largest(study: Study, name: str) -> tuple[float, str]:
    """The largest error a source may have, in the study's drawing unit, and the words
    that say so (``"1e+06 um (1000 mm)"``): :data:`LARGEST` in that unit."""
    kind = source_kind(name)
    limit, unit = LARGEST[kind]
    drawing = study.units[kind]
    most = limit * u.factor(unit, kind) / u.factor(drawing, kind)
    return most, f"{most:g} {drawing} ({limit:g} {unit})"


def _check_magnitudes(r: Reader, study: Study):
    """Every band, fixed value, allocation bound and rail table within :data:`LARGEST`."""
    for name, tol in study.tolerances.items():
        most, words = largest(study, name)
        fixed = tol.value is not None  # a fixed error is its own band
        extent = abs(tol.value) if fixed else max(abs(tol.lower), abs(tol.upper))
        table = 0.0 if tol.table is None else float(np.abs(tol.table[:, 1]).max())
        checked = (("value" if fixed else "band", extent), ("max", tol.max_band or 0.0))
        for key, value in checked + (("table", table),):
            if value > most:
                r.fail(
                    f"[tolerances] {name}.{key}",
                    f"expected at most {words}, got {value:g}",
                )


def _check_geometry(r: Reader, study: Study):
    """The object must sit beyond the pinhole and be scanned within the rail travel."""
    model = study.model
    q, _, z_c = model.camera_points(np.zeros((1, len(study.sources))), study.field_mm)
    f = study.camera.focal_length_mm
    if np.any(z_c + f >= 0):
        r.fail(
            "[chain]",
            f"the object must lie more than the focal length ({f} mm) below the camera; "
            f"its nominal distance is {-z_c.max():g} mm",
        )
    rail = study.chain.rail_joint
    lo, hi = rail.travel_mm
    if q.min() < lo or q.max() > hi:
        r.fail(
            f"[chain] {rail.name} travel_mm",
            f"the field is scanned at rail positions {q.min():g} to {q.max():g} mm, "
            f"outside the travel [{lo:g}, {hi:g}]",
        )
    cal = study.calibration
    _check_target(r, study)
    _check_points(r, study, "[[measurand]] points", cal.measurand_points)
    for name, tol in study.tolerances.items():
        if tol.profile == "periodic":
            for message in periodic_resolution_warnings(q[0], tol.period_mm, name=name):
                warnings.warn(f"{r.path}: [tolerances] {message}", StudyWarning, 3)
    message = _reversal_warning(study)
    if message:
        warnings.warn(f"{r.path}: [tolerances] {message}", StudyWarning, 3)


def _reversal_warning(study: Study) -> str | None:
    """Whether the periodic rail profiles can run the scan backwards, and by how much.

    A periodic part ``A sin(k q)`` moves camera x along the rail by up to ``|J| A k``
    per mm of travel, ``J`` its first-order image x sensitivity (1 for the lead error, the
    lever arm for a pitch or yaw), taken at the field's corners (it is affine in the
    point). Their sum at full band reaching 1, some machines' camera x turns back over part
    of a period: a point crosses the view plane more than once and has no single image.
    """
    parts = [(n, t) for n, t in study.tolerances.items() if t.profile == "periodic" and t.random]
    if not parts:
        return None
    P = study.field_mm
    corners = np.array(
        [[x, y] for x in (P[:, 0].min(), P[:, 0].max()) for y in (P[:, 1].min(), P[:, 1].max())]
    )
    J = np.abs(study.model.jacobian(corners)[0]).max(axis=0)  # (S,), object mm per model unit
    slope = 0.0
    for name, tol in parts:
        kind = source_kind(name)
        amplitude = tol.half_width * u.factor(study.units[kind], kind)
        slope += J[study.sources.index(name)] * amplitude * 2.0 * np.pi / tol.period_mm
    if slope < 1.0:
        return None
    names = ", ".join(n for n, _ in parts)
    return (
        f"{names}: at full band the periodic rail errors tilt the scan by up to {slope:.2f} "
        "of its own rate, so some machines' scan runs backwards over part of a period and "
        "a point is imaged more than once (the model takes one of its crossings); tighten "
        "the band or lengthen the period below a slope of 1"
    )


def _check_points(r: Reader, study: Study, key: str, points, default: bool = False):
    """Calibration target or measurand points: beyond the pinhole, within the rail travel.

    ``default``: the points are the default target, which the message says, so that a
    user who gave none knows what to add.
    """
    if not len(points):
        return
    q, _, z_c = study.model.camera_points(np.zeros((1, len(study.sources))), points)
    f = study.camera.focal_length_mm
    what = "the default target (the field shifted by half its spacing): " if default else ""
    hint = "; give a [calibration] target" if default else ""
    if np.any(z_c + f >= 0):
        r.fail(key, f"{what}a point lies within the focal length ({f} mm) of the camera{hint}")
    lo, hi = study.chain.rail_joint.travel_mm
    if q.min() < lo or q.max() > hi:
        r.fail(
            key,
            f"{what}points are scanned at rail positions {q.min():g} to {q.max():g} mm, "
            f"outside the travel [{lo:g}, {hi:g}]{hint}",
        )


def _check_target(r: Reader, study: Study):
    """The calibration target, if given or once a model is fitted to it: a raw study's
    default target is never used, so a field near the travel's ends loads."""
    cal = study.calibration
    if cal.target_given or cal.n_parameters:
        _check_points(r, study, "[calibration] target", cal.target_mm, not cal.target_given)
    if cal.n_parameters:
        x_img, y_img = study.model.image(np.zeros((1, len(study.sources))), cal.target_mm)
        problem = rank_problem(cal, np.column_stack([x_img[0], y_img[0]]))
        if problem:
            r.fail("[calibration] target", f"on the image: {problem}")
