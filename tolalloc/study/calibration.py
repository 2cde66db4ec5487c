"""The study's calibration: the ``[calibration]`` table and ``[[measurand]]`` entries.

A line-scan machine is calibrated before it measures: a target plate is scanned
and a correction fitted that maps image coordinates to object coordinates.
Whatever the correction can represent is removed; only the rest reaches the
inspection. ::

    [calibration]
    model = "affine"             # none, offset, rigid, similarity, affine, polynomial
    degree = 2                   # polynomial only: total degree, 2 or more
    target = { x_mm = [-98.75, 98.75], nx = 80, y_mm = [-90, 90], ny = 5 }
    # or target = { points = [[x, y], ...] }; absent: the field's cell centres
    target_noise_px = 0.05       # or [x_px, y_px]: feature location noise, 1 sigma
    drift = { eps15x = 5, delta56z = { band = 3, distribution = "uniform" } }

    [[measurand]]
    name = "diagonal"
    points = [[-90, -90], [90, 90]]     # two object points, mm
    [[measurand]]
    name = "plate"
    points = [[0, 0], [50, 0], [0, 50]]
    pairs = "all"                        # every pair of the listed points

The models, as the functions of the ideal image position ``(x, y)`` (x in
object mm, y in image-plane mm) that they absorb:

- ``none``: nothing.
- ``offset``: a constant per image direction (2 parameters).
- ``rigid``: in object coordinates ``(X, Y)``, a translation and an in-plane
  rotation: ``e = (t_x - theta Y, t_y + theta X)`` (3 parameters).
- ``similarity``: rigid plus one scale: ``+ s (X, Y)`` (4 parameters).
- ``affine``: per direction ``a + b x + c y`` (6 parameters: offset, scale per
  direction, skew and rotation).
- ``polynomial``: per direction, a 2-D polynomial of total degree ``degree`` in
  ``(x, y)``: ``(degree + 1)(degree + 2)/2`` parameters per direction.

Drift bands are drawn independently of the calibrated machine: the calibration
sees the machine without its drift, the inspection sees both. They apply to
sources constant along the rail, are never allocated, and use the budget.

This module only needs numpy: its geometric rank check works on the target's
object coordinates (too few points, collinear points, points on a conic for
degree 2). The loader repeats it on the target's ideal image, where the
per-direction models are fitted: the distortion maps a line of the object to a
curve of the image and back, so either can be degenerate alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tolalloc.errors import ParameterError, StudyError
from tolalloc.study.reader import Reader
from tolalloc.study.tolerances import DEFAULTS, parse_tolerance, unknown_source

MODELS = ("none", "offset", "rigid", "similarity", "affine", "polynomial")
#: The highest total degree of a polynomial correction, in a study file and ``--calibration``.
MAX_DEGREE = 8
#: Models fitted to each image direction on its own, in that direction's units.
PER_DIRECTION = ("none", "offset", "affine", "polynomial")
#: Models fitted to both directions together, in object coordinates.
COUPLED = ("rigid", "similarity")
#: ``pairs = "all"`` is refused over more points than this (190 pairs).
MAX_ALL_POINTS = 20
#: Relative singular value below which a target's design matrix counts as rank deficient.
RANK_RCOND = 1e-9

_CALIBRATION_KEYS = ("model", "degree", "target", "target_noise_px", "drift")
_MEASURAND_KEYS = ("name", "points", "pairs")


@dataclass(frozen=True)
class Measurand:
    """A measured length: the distance between two object points.

    Attributes
    ----------
    name : str
    points : ndarray, shape (2, 2)
        The two object points ``(x, y)``, mm.
    """

    name: str
    points: np.ndarray = field(repr=False, compare=False)

    @property
    def length_mm(self) -> float:
        return float(np.hypot(*(self.points[1] - self.points[0])))


@dataclass(frozen=True, eq=False)
class Calibration:
    """A study's calibration and measured lengths.

    Attributes
    ----------
    model : str
        One of :data:`MODELS`.
    degree : int
        Polynomial total degree (0 for the other models).
    target_mm : ndarray, shape (mt, 2)
        Target feature positions, object mm.
    target_given : bool
        Whether the study named its target (else: the field's cell centres).
    target_noise_px : ndarray, shape (2,)
        Feature location noise, standard deviation, x and y pixels.
    drift : dict of str to Tolerance
        Drift bands of constant sources, drawing units.
    measurands : tuple of Measurand
    """

    model: str = "none"
    degree: int = 0
    target_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    target_given: bool = False
    target_noise_px: np.ndarray = field(default_factory=lambda: np.zeros(2), repr=False)
    drift: dict = field(default_factory=dict, repr=False)
    measurands: tuple = ()

    @property
    def n_parameters(self) -> int:
        """Parameters of the correction, both directions together."""
        return parameter_count(self.model, self.degree)

    @property
    def measurand_points(self) -> np.ndarray:
        """Both end points of every measurand, shape (2 k, 2): first ends, then second ends."""
        if not self.measurands:
            return np.zeros((0, 2))
        P = np.array([m.points for m in self.measurands])
        return np.vstack([P[:, 0], P[:, 1]])

    def with_model(self, model: str, degree: int = 0) -> Calibration:
        """A copy fitting another model (``--calibration``); checks the degree (a
        polynomial's, 2 to :data:`MAX_DEGREE`, as a study file's) and the target's rank."""
        if not (isinstance(model, str) and model in MODELS):
            hint = ""
            if isinstance(model, str) and model.partition(":")[0] == "polynomial":
                hint = " (a polynomial's degree is its own argument: 'polynomial', degree=2)"
            raise ParameterError(
                "model", f"expected one of {', '.join(map(repr, MODELS))}, got {model!r}{hint}"
            )
        whole = isinstance(degree, int) and not isinstance(degree, bool)
        if model == "polynomial" and not (whole and 2 <= degree <= MAX_DEGREE):
            raise ParameterError(
                "degree", f"expected a whole degree 2 to {MAX_DEGREE}, got {degree!r}"
            )
        if model != "polynomial" and not (whole and degree == 0):
            raise ParameterError(
                "degree", f"only model 'polynomial' takes a degree, not {model!r} (got {degree!r})"
            )
        out = Calibration(
            model, degree, self.target_mm, self.target_given, self.target_noise_px,
            self.drift, self.measurands,
        )  # fmt: skip
        problem = rank_problem(out)
        if problem:
            raise StudyError(problem, key="[calibration] target")
        return out


# ----------------------------------------------------------------- bases


def exponents(degree: int) -> list[tuple[int, int]]:
    """Monomials ``u**i v**j`` of total degree at most ``degree``, as ``(i, j)``."""
    return [(t - j, j) for t in range(degree + 1) for j in range(t + 1)]


def parameter_count(model: str, degree: int = 0) -> int:
    """Parameters of a correction, both directions together."""
    per_direction = {"none": 0, "offset": 1, "affine": 3}
    if model in per_direction:
        return 2 * per_direction[model]
    if model == "polynomial":
        return 2 * len(exponents(degree))
    return {"rigid": 3, "similarity": 4}[model]


def direction_basis(model: str, degree: int, u, v) -> np.ndarray:
    """The per-direction functions a model absorbs, at normalised coordinates.

    Parameters
    ----------
    model : str
        One of :data:`PER_DIRECTION`.
    u, v : ndarray, shape (m,)
        Normalised coordinates (dimensionless, about [-1, 1]).

    Returns
    -------
    ndarray, shape (m, p)
        ``p`` = 0 (none), 1 (offset), 3 (affine) or ``(d + 1)(d + 2)/2``.
    """
    d = {"none": -1, "offset": 0, "affine": 1}.get(model, degree)
    return np.column_stack([u**i * v**j for i, j in exponents(d)] or [np.zeros((len(u), 0))])


def coupled_basis(model: str, X, Y) -> np.ndarray:
    """Rigid or similarity corrections in normalised object coordinates.

    Parameters
    ----------
    X, Y : ndarray, shape (m,)
        Normalised object coordinates (one common scale for both).

    Returns
    -------
    ndarray, shape (2 m, p)
        Rows: x errors of the m points, then y errors; columns ``t_x, t_y,
        theta`` (and ``s`` for similarity).
    """
    one, zero = np.ones_like(X), np.zeros_like(X)
    cols = [
        np.concatenate([one, zero]),
        np.concatenate([zero, one]),
        np.concatenate([-Y, X]),
    ]
    if model == "similarity":
        cols.append(np.concatenate([X, Y]))
    return np.column_stack(cols)


def normalisation(model: str, coords) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-range mapping ``coords`` (m, 2) to about [-1, 1].

    Coupled models take one common scale, so that a rotation stays a rotation.
    A degenerate extent keeps a scale of 1 (the rank check reports it).
    """
    lo, hi = coords.min(axis=0), coords.max(axis=0)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if model in COUPLED:
        half = np.full(2, half.max())
    return centre, np.where(half > 0, half, 1.0)


def stacked_design(model: str, degree: int, coords, frame) -> np.ndarray:
    """Design matrix on stacked rows (x errors, then y errors), shape (2 m, p).

    ``coords`` (m, 2) are ideal image coordinates for the per-direction models
    (block diagonal: the same basis in each direction) and object coordinates
    for the coupled ones; ``frame`` is their :func:`normalisation`.
    """
    centre, half = frame
    u, v = ((coords - centre) / half).T
    if model in COUPLED:
        return coupled_basis(model, u, v)
    D = direction_basis(model, degree, u, v)
    Z = np.zeros_like(D)
    return np.block([[D, Z], [Z, D]])


def rank_problem(cal: Calibration, image=None) -> str | None:
    """Why the target cannot determine the correction, or None if it can.

    ``image`` (m, 2), the target's ideal image (x object mm, y image mm), is where the
    per-direction models are fitted: the camera's distortion bends a line of the
    object, so points on a line of one are not on a line of the other. Without it
    the check is on the object coordinates (all a study file's parser knows).
    """
    p = cal.n_parameters
    if p == 0:
        return None
    T = cal.target_mm if image is None or cal.model in COUPLED else np.asarray(image)
    A = stacked_design(cal.model, cal.degree, T, normalisation(cal.model, T))
    s = np.linalg.svd(A, compute_uv=False)
    rank = int(np.sum(s > RANK_RCOND * s[0])) if s.size else 0
    if rank >= p:
        return None
    why = "too few points" if A.shape[0] < p else _degeneracy(cal.model, cal.degree)
    return (
        f"the target's {len(T)} points determine only {rank} of the {p} parameters of "
        f"the {cal.model!r} correction ({why})"
    )


def _degeneracy(model: str, degree: int) -> str:
    if model == "polynomial":
        return f"the points lie on a curve of degree {degree} or less, e.g. a line or a conic"
    return "the points are collinear or coincide"


# ----------------------------------------------------------------- parsing


def parse_calibration(path, doc: dict, field_mm, tolerances: dict, sources) -> Calibration:
    """The ``[calibration]`` table and ``[[measurand]]`` entries of a raw study.

    Parameters
    ----------
    path : str or Path
        The study file, for messages.
    doc : dict
        The parsed TOML document.
    field_mm : ndarray, shape (m, 2)
        The study's field (the default target is its cell centres).
    tolerances : dict of str to Tolerance
        The parsed bands (drift applies to sources constant along the rail).
    sources : list of str
        The chain's sources.

    Raises
    ------
    StudyError
        Naming the file and the key.
    """
    r = Reader(path)  # its failures are StudyError
    t = r.table(doc, "calibration", "[calibration]", {})
    r.keys(t, _CALIBRATION_KEYS, "[calibration]")
    model = r.string(t, "model", "[calibration]", "none", MODELS)
    degree = _degree(r, t, model)
    given = "target" in t
    target = _target(r, t["target"]) if given else default_target(field_mm)
    cal = Calibration(
        model=model,
        degree=degree,
        target_mm=target,
        target_given=given,
        target_noise_px=_noise(r, t),
        drift=_drift(r, t, tolerances, sources, doc),
        measurands=parse_measurands(r, doc),
    )
    problem = rank_problem(cal)
    if problem:
        r.fail("[calibration] target", problem)
    return cal


def _degree(r: Reader, t: dict, model: str) -> int:
    if model != "polynomial":
        if "degree" in t:
            r.fail(
                "[calibration] degree", f"only model = 'polynomial' takes a degree, not {model!r}"
            )
        return 0
    degree = r.integer(t, "degree", "[calibration]")
    if degree < 2:
        r.fail(
            "[calibration] degree",
            f"expected a total degree of 2 or more (use 'offset' or 'affine' below), got {degree}",
        )
    if degree > MAX_DEGREE:
        r.fail("[calibration] degree", f"expected a low degree (2 to {MAX_DEGREE}), got {degree}")
    return degree


def _target(r: Reader, t) -> np.ndarray:
    w = "[calibration] target"
    if not isinstance(t, dict):
        r.fail(w, "expected a table: { points = [[x, y], ...] } or a grid { x_mm, y_mm, nx, ny }")
    if "points" in t:
        r.keys(t, ("points",), w)
        return _point_list(r, t["points"], f"{w}.points", 1)
    r.keys(t, ("x_mm", "y_mm", "nx", "ny"), w)
    axes, count = [], 1
    for key, n_key in (("x_mm", "nx"), ("y_mm", "ny")):
        lo, hi = r.coordinates(t, key, w)
        n = r.integer(t, n_key, w, minimum=1)
        if lo > hi or (lo == hi and n > 1):
            r.fail(f"{w}.{key}", f"expected [low, high] with low < high, got [{lo}, {hi}]")
        axes.append((lo, hi, n))
        count *= n
    r.count_points(count, f"{w} nx * ny")
    X, Y = np.meshgrid(*(np.linspace(*a) for a in axes), indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


def _point_list(r: Reader, pts, where: str, minimum: int) -> np.ndarray:
    if not isinstance(pts, list) or len(pts) < minimum:
        r.fail(where, f"expected a list of at least {minimum} [x_mm, y_mm] pairs")
    return np.array([r.coordinates({"p": p}, "p", f"{where}[{i}]") for i, p in enumerate(pts)])


def default_target(field_mm) -> np.ndarray:
    """A target distinct from the field: its grid shifted by half a spacing, inside it.

    A grid field (``nx, ny > 1``) gives its cell centres, ``(nx - 1)(ny - 1)``
    points. A field given as a list of points is shifted by half the smallest
    spacing of its distinct coordinates, per axis (1 mm where all are equal).
    """
    axes = [np.unique(field_mm[:, k]) for k in range(2)]
    if len(axes[0]) > 1 and len(axes[1]) > 1 and len(axes[0]) * len(axes[1]) == len(field_mm):
        X, Y = np.meshgrid(*(0.5 * (a[1:] + a[:-1]) for a in axes), indexing="ij")
        return np.column_stack([X.ravel(), Y.ravel()])
    half = [0.5 * np.diff(a).min() if len(a) > 1 else 1.0 for a in axes]
    return field_mm + np.array(half)


def _noise(r: Reader, t: dict) -> np.ndarray:
    w = "[calibration] target_noise_px"
    value = t.get("target_noise_px", 0.0)
    if isinstance(value, list):
        if len(value) != 2:
            r.fail(w, f"expected a number or [x_px, y_px], got a list of {len(value)}")
        out = [r.as_number(v, f"{w}[{i}]", "nonnegative") for i, v in enumerate(value)]
    else:
        out = [r.as_number(value, w, "nonnegative")] * 2
    return np.array(out)


def _drift(r: Reader, t: dict, tolerances: dict, sources, doc: dict) -> dict:
    w = "[calibration] drift"
    table = r.table(t, "drift", w, {})
    defaults = dict(DEFAULTS)
    defaults.update(doc.get("defaults", {}) if isinstance(doc.get("defaults"), dict) else {})
    out = {}
    for name, entry in table.items():
        if name not in sources:
            r.fail(f"{w} {name}", unknown_source(name, sources))
        tol = tolerances.get(name)
        if tol is not None and tol.profile != "constant":
            r.fail(
                f"{w} {name}",
                f"drift applies to sources constant along the rail; {name} is a "
                f"{tol.profile} profile",
            )
        if isinstance(entry, dict) and not set(entry) <= {"band", "distribution", "coverage"}:
            r.fail(f"{w} {name}", "expected band, distribution and coverage keys only")
        try:
            out[name] = parse_tolerance(r, name, entry, {**defaults, "costs": None})
        except StudyError as exc:  # parse_tolerance names [tolerances]: name the drift key
            r.fail(f"{w} {name}", exc.detail)
    return out


def parse_measurands(r: Reader, doc: dict) -> tuple[Measurand, ...]:
    """The ``[[measurand]]`` entries: pairs of object points, or all pairs of a list."""
    entries = doc.get("measurand", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        r.fail("[[measurand]]", "expected an array of tables, [[measurand]]")
    out, names = [], set()
    for i, e in enumerate(entries):
        w = f"[[measurand]] #{i + 1}"
        r.keys(e, _MEASURAND_KEYS, w)
        name = r.string(e, "name", w, f"m{i + 1}")
        pts = _point_list(r, e.get("points"), f"{w} points", 2)
        if "pairs" in e:
            r.string(e, "pairs", w, choices=("all",))
            if len(pts) > MAX_ALL_POINTS:
                r.fail(
                    f"{w} pairs",
                    f"pairs = 'all' takes at most {MAX_ALL_POINTS} points "
                    f"({MAX_ALL_POINTS * (MAX_ALL_POINTS - 1) // 2} lengths), got {len(pts)}",
                )
            found = [
                (f"{name}[{a}-{b}]", pts[[a, b]])
                for a in range(len(pts))
                for b in range(a + 1, len(pts))
            ]
        elif len(pts) != 2:
            r.fail(f"{w} points", f"expected two points (or pairs = 'all'), got {len(pts)}")
        else:
            found = [(name, pts)]
        for label, p in found:
            if label in names:
                r.fail(f"{w} name", f"duplicate measurand name {label!r}")
            if np.allclose(p[0], p[1]):
                r.fail(f"{w} points", f"the two points of {label!r} coincide")
            names.add(label)
            out.append(Measurand(label, p))
    return tuple(out)
