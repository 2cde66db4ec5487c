"""The error left after calibration, to first order and exactly, and measured lengths.

A calibration fits a correction (:mod:`tolalloc.study.calibration` lists the
models) to the image errors at the target's points and subtracts it at the
judged points (the field, or the ends of the measured lengths). With target
design matrix ``A``, judged design matrix ``B`` and the row weights ``W`` of
the fit, the correction's transfer operator is ``G = B (W A)^+ W`` and the
residual of any error ``e`` is ``e_F - G e_T``: to first order the residual
Jacobian is ``J_F - G J_T``, the target noise adds ``-G n``, and the exact path
applies the same ``G`` to each sampled machine's exact errors.

Units and weighting. Image errors are in model units: x in object mm, y in
image-plane mm. Per-direction models (offset, affine, polynomial) are fitted
to each direction separately by ordinary least squares in that direction's
units, every target feature weighing the same (the same fit in pixels, the
pitch being uniform per direction); their bases are functions of the ideal
image position. Coupled models (rigid, similarity) and lengths work in object
coordinates: a y error in image mm becomes ``e_y / s`` object mm with ``s =
dy_image / dy_object`` the ideal camera's local slope at the point, and the fit
is ordinary least squares on the stacked object-mm errors of both directions.

Rail profiles enter the first order term by term: a profile's first-order
effect at a point is the rail source's Jacobian there times the profile's value
where that point is scanned, so a periodic profile gives a sine and a cosine
column, a polynomial its Legendre terms and a table a fixed offset. The
calibration then removes only what it can represent of each term.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.polynomial import legendre

from tolalloc.analysis.moments import frozen_distribution, mean_and_std
from tolalloc.analysis.products import by_rows
from tolalloc.analysis.sampling import InputSpace
from tolalloc.model.profiles import RailProfiles
from tolalloc.study.calibration import COUPLED, Calibration, normalisation, stacked_design

#: Machines drawn, once, to estimate the covariance of a polynomial profile's coefficients.
POLY_MOMENT_SAMPLES = 1 << 16
#: Newton steps of the inverse ideal camera map. The map is within 1e-3 of linear, so
#: from the linear guess one step already lands at rounding (1e-13 mm on the paper's
#: lengths, for residuals up to 0.05 mm); the second is margin.
INVERSE_STEPS = 2


# ----------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Geometry:
    """The ideal machine at a set of object points.

    Attributes
    ----------
    points : ndarray, shape (m, 2)
        Object points, mm.
    image : ndarray, shape (m, 2)
        Ideal image position: x object mm, y image-plane mm.
    q : ndarray, shape (m,)
        Rail position where each point is scanned, mm.
    slope : ndarray, shape (m,)
        ``dy_image / dy_object`` of the ideal camera, image mm per object mm.
    """

    points: np.ndarray
    image: np.ndarray
    q: np.ndarray
    slope: np.ndarray


def ideal_geometry(model, points) -> Geometry:
    """The ideal image, scan position and local y slope of object ``points`` (m, 2).

    The slope is analytic: on the ideal machine the crossing ``q`` is fixed by
    the camera's x row, ``x_c = R_0 . p + t_0 + q d_0 = 0``, so an object step
    ``dY`` moves the camera point by ``R[:, 1] - d R[0, 1] / d_0`` and the image
    by the camera's projection gradient along it.
    """
    points = np.atleast_2d(np.asarray(points, dtype=float))
    zero = np.zeros((1, len(model.sources)))
    x_img, y_img = model.image(zero, points)
    q, y_c, z_c = (a[0] for a in model.camera_points(zero, points))
    M, d = model.chain.object2camera_affine(zero)
    R, d = M[0, :3, :3], d[0]
    dq = -R[0, 1] / d[0]
    gy, gz = model.camera.project_gradient(y_c, z_c)
    slope = gy * (R[1, 1] + dq * d[1]) + gz * (R[2, 1] + dq * d[2])
    return Geometry(points, np.column_stack([x_img[0], y_img[0]]), q, slope)


def _no_points() -> Geometry:
    empty = np.zeros((0, 2))
    return Geometry(empty, empty, np.zeros(0), np.zeros(0))


def fit_weights(model_name: str, geometry: Geometry) -> np.ndarray:
    """Factors taking stacked model-unit errors to the fit's coordinates, shape (2 m,).

    Ones for per-direction models; ``(1, 1 / slope)`` (object mm) for coupled ones.
    """
    ones = np.ones(len(geometry.points))
    return np.concatenate([ones, 1.0 / geometry.slope if model_name in COUPLED else ones])


def design_matrices(
    cal: Calibration, target: Geometry, judged: Geometry
) -> tuple[np.ndarray, np.ndarray]:
    """Target and judged design matrices in the fit's coordinates.

    Returns
    -------
    A : ndarray, shape (2 mt, p)
    B : ndarray, shape (2 mf, p)
        Rows: x errors of the points, then y errors. Per-direction bases are
        functions of the ideal image position, coupled ones of the object
        position; both normalised over the target (which leaves the fit unchanged).
    """
    coupled = cal.model in COUPLED
    coords_T = target.points if coupled else target.image
    coords_F = judged.points if coupled else judged.image
    frame = normalisation(cal.model, coords_T)
    return (
        stacked_design(cal.model, cal.degree, coords_T, frame),
        stacked_design(cal.model, cal.degree, coords_F, frame),
    )


# ----------------------------------------------------------------- the fit


class Correction:
    """The least-squares correction of one calibration, judged at a set of points.

    Parameters
    ----------
    cal : Calibration
    model : ErrorModel
    points : array_like, shape (mf, 2)
        Object points where the residual is judged (the field, or lengths' ends), mm.

    Attributes
    ----------
    target, judged : Geometry
    solve : ndarray, shape (p, 2 mt)
        ``(W_T A)^+ W_T``: the fitted parameters from stacked model-unit target errors.
    apply : ndarray, shape (2 mf, p)
        ``W_F^-1 B``: the correction, in model units, from the parameters.
    """

    def __init__(self, cal: Calibration, model, points):
        self.calibration = cal
        self._factors: dict = {}  # noise_factor per sigma
        #: Whether there is anything to fit (``none`` fits nothing and reads no target).
        self.fitted = cal.n_parameters > 0
        self.judged = ideal_geometry(model, points)
        w_F = fit_weights(cal.model, self.judged)
        if not self.fitted:
            self.target = _no_points()
            self.solve = np.zeros((0, 0))
            self.apply = np.zeros((len(w_F), 0))
            return
        self.target = ideal_geometry(model, cal.target_mm)
        A, B = design_matrices(cal, self.target, self.judged)
        w_T = fit_weights(cal.model, self.target)
        # SVD-based least squares: no normal equations, no explicit inverse.
        self.solve = np.linalg.lstsq(A, np.diag(w_T), rcond=None)[0]
        self.apply = B / w_F[:, None]

    @property
    def operator(self) -> np.ndarray:
        """The transfer operator ``G``, shape (2, mf, 2, mt): model units to model units."""
        mt, mf = len(self.target.points), len(self.judged.points)
        return (self.apply @ self.solve).reshape(2, mf, 2, mt)

    def residual(self, e_target, e_judged, fit_noise=None) -> np.ndarray:
        """Exact residual of a block of machines: ``e_F - G e_T``.

        Parameters
        ----------
        e_target : ndarray, shape (2, n, mt)
            Image errors at the target, model units (x object mm, y image mm).
        e_judged : ndarray, shape (2, n, mf)
            Image errors at the judged points, model units.
        fit_noise : ndarray, shape (n, p), optional
            The target noise's share of each machine's fitted parameters
            (:meth:`draw_fit_noise`), added to the fit.

        Returns
        -------
        ndarray, shape (2, n, mf)
        """
        n, mt = e_target.shape[1:]
        stacked = np.moveaxis(e_target, 0, 1).reshape(n, 2 * mt)
        theta = by_rows(stacked, self.solve.T)  # one least-squares fit per machine, all at once
        if fit_noise is not None:
            theta = theta + fit_noise
        correction = by_rows(theta, self.apply.T).reshape(n, 2, -1)
        return e_judged - np.moveaxis(correction, 1, 0)

    def project(self, J_target, J_judged) -> np.ndarray:
        """First-order residual ``J_F - G J_T`` of columns (2, mt, K) and (2, mf, K)."""
        K = J_target.shape[-1]
        theta = self.solve @ J_target.reshape(-1, K)
        return J_judged - (self.apply @ theta).reshape(J_judged.shape)

    def noise_covariance(self, sigma) -> np.ndarray:
        """Covariance of the residual from target feature noise, shape (2, mf, 2, mf).

        ``sigma`` (2,) is the noise per direction in model units (x object mm,
        y image mm), independent between features: ``G diag(sigma^2) G^T``,
        which per direction is ``sigma^2 B (A^T A)^-1 B^T``.
        """
        mt, mf = len(self.target.points), len(self.judged.points)
        G = self.apply @ self.solve
        var = np.repeat(np.asarray(sigma, float) ** 2, mt)
        return ((G * var) @ G.T).reshape(2, mf, 2, mf)

    def noise_variance(self, sigma) -> np.ndarray:
        """The diagonal of :meth:`noise_covariance`, shape (2, mf), model units squared.

        Linear in the judged points, never forming ``G``: with ``L = solve
        diag(sigma)`` (p, 2 mt) and ``L^T = Q R`` its QR, ``G diag(sigma^2) G^T
        = (apply R^T)(apply R^T)^T``, so the variance of each point is the sum of
        squares of its row of ``apply R^T`` (non-negative by construction).
        """
        mf = len(self.judged.points)
        if not self.fitted:
            return np.zeros((2, mf))
        return np.sum((self.apply @ self.noise_factor(sigma).T) ** 2, axis=1).reshape(2, mf)

    def noise_factor(self, sigma) -> np.ndarray:
        """``r`` (p, p) with ``r^T r = solve diag(sigma^2) solve^T``, the covariance of
        the target noise's share of the fitted parameters.

        From the QR of ``(solve diag(sigma))^T``: no product formed, non-negative by
        construction. Kept per ``sigma``: every block of a run asks for it.
        """
        key = tuple(np.asarray(sigma, float).tolist())
        if key not in self._factors:
            mt = len(self.target.points)
            scaled = self.solve * np.repeat(np.asarray(key), mt)  # (p, 2 mt)
            self._factors[key] = np.linalg.qr(scaled.T, mode="r")
        return self._factors[key]

    def draw_fit_noise(self, sigma, rng: np.random.Generator, n: int):
        """The target noise's share of ``n`` machines' fitted parameters, (n, p), or None.

        The fit is linear in the target's errors, so independent feature noise of
        ``sigma`` (2,) per direction enters each machine's parameters as a normal
        vector of covariance ``solve diag(sigma^2) solve^T``: drawn as ``z r`` with
        ``z`` standard normals (n, p) from ``rng`` (:meth:`noise_factor`). The same
        distribution as ``solve`` applied to 2 mt feature draws, from p draws.
        """
        if not self.fitted or not np.any(np.asarray(sigma) > 0):
            return None
        z = rng.standard_normal((n, self.solve.shape[0]))
        return np.einsum("np,pq->nq", z, self.noise_factor(sigma))  # no BLAS threads


def noise_sigma(cal: Calibration, camera) -> np.ndarray:
    """Target feature noise in model units, shape (2,): x object mm, y image mm."""
    return cal.target_noise_px * np.array([camera.scan_pitch_mm, camera.pixel_pitch_mm])


# ----------------------------------------------------------------- first-order columns


@dataclass
class Columns:
    """First-order inputs of a study at a set of points, rail profiles expanded.

    Attributes
    ----------
    names : list of str
        ``source`` for a constant; ``source.sin``/``.cos`` (periodic);
        ``source.P0`` ... (polynomial); ``drift.source`` for drift bands.
    sources : list of str
        The source each column belongs to.
    J : ndarray, shape (2, m, K)
        Image error per drawing unit of each column's coefficient, model units.
    cov : ndarray, shape (K, K)
        Covariance of the coefficients, drawing units squared.
    band : ndarray, shape (K, K)
        ``cov`` scaled per source to its half-band (``(half / sigma)^2``, the
        ratio of :func:`tolalloc.analysis.moments.mean_and_std`), so that
        an RSS stack over a constant source's column is ``|J| t``.
    drift : ndarray of bool, shape (K,)
        Columns the calibration does not see.
    offset : ndarray, shape (2, m)
        The deterministic part (band means and table profiles), model units.
    offset_drift : ndarray, shape (2, m)
        Its drift share (drift bands' means), which the calibration does not see.
    """

    names: list
    sources: list
    J: np.ndarray
    cov: np.ndarray
    band: np.ndarray
    drift: np.ndarray
    offset: np.ndarray
    offset_drift: np.ndarray


def first_order_columns(study, geometry: Geometry, cal: Calibration | None = None) -> Columns:
    """The study's first-order columns at ``geometry``'s points, profiles expanded.

    Parameters
    ----------
    study : Study
    geometry : Geometry
        From :func:`ideal_geometry` at the points.
    cal : Calibration, optional
        Adds its drift bands as columns of their own.
    """
    J = study.model.jacobian(geometry.points) * study.scale  # per drawing unit
    rail = study.chain.rail_joint
    out = _Builder(J.shape[1])
    for i, name in enumerate(study.sources):
        tol = study.tolerances.get(name)
        if tol is None:
            continue
        j = J[:, :, i]
        mean, sigma = mean_and_std(tol)
        out.offset += j * mean
        if tol.profile == "periodic":
            k = 2.0 * np.pi * geometry.q / tol.period_mm
            var = tol.half_width**2 / 6.0  # E[A^2] E[cos^2 phi], A ~ U(0, t)
            out.add(name, [".sin", ".cos"], [j * np.sin(k), j * np.cos(k)], np.eye(2) * var, tol)
        elif tol.profile == "polynomial":
            a, b = RailProfiles(0, rail.travel_mm).s_map()
            s = a * geometry.q + b
            terms = [
                j * legendre.legval(s, np.eye(tol.degree + 1)[d]) for d in range(tol.degree + 1)
            ]
            labels = [f".P{d}" for d in range(tol.degree + 1)]
            out.add(name, labels, terms, polynomial_covariance(tol.degree, tol.half_width), tol)
        else:
            if tol.profile == "table":
                out.offset += j * np.interp(geometry.q, tol.table[:, 0], tol.table[:, 1])
            if tol.random:
                out.add(name, [""], [j], np.eye(1) * sigma**2, tol)
    for name, tol in cal.drift.items() if cal is not None else ():
        j = J[:, :, study.sources.index(name)]
        mean, sigma = mean_and_std(tol)
        out.offset_drift += j * mean
        out.add(name, [""], [j], np.eye(1) * sigma**2, tol, drift=True)
    return out.build()


class _Builder:
    def __init__(self, m):
        self.names, self.sources, self.J, self.blocks, self.ratios, self.drift = (
            [] for _ in range(6)
        )
        self.offset = np.zeros((2, m))
        self.offset_drift = np.zeros((2, m))

    def add(self, name, labels, columns, cov, tol, drift=False):
        self.names += [("drift." if drift else "") + name + s for s in labels]
        self.sources += [name] * len(labels)
        self.J += columns
        self.blocks.append(cov)
        sigma = mean_and_std(tol)[1]
        self.ratios += [tol.half_width / sigma if sigma > 0 else 0.0] * len(labels)
        self.drift += [drift] * len(labels)

    def build(self) -> Columns:
        K = len(self.names)
        cov = np.zeros((K, K))
        start = 0
        for block in self.blocks:
            cov[start : start + len(block), start : start + len(block)] = block
            start += len(block)
        r = np.array(self.ratios)
        J = np.stack(self.J, axis=-1) if K else np.zeros((2, self.offset.shape[1], 0))
        return Columns(
            self.names, self.sources, J, cov, cov * np.outer(r, r), np.array(self.drift, bool),
            self.offset, self.offset_drift,
        )  # fmt: skip


@cache
def polynomial_covariance(degree: int, half_width: float) -> np.ndarray:
    """Covariance of a polynomial profile's Legendre coefficients, drawing units squared.

    Estimated once from :data:`POLY_MOMENT_SAMPLES` curves drawn exactly as the
    Monte Carlo engine draws them (fixed seed; relative error about 0.5 %).
    The mean (the band's centre on ``P0``, zero on the others by symmetry)
    is left to the offset.
    """
    from tolalloc.study.types import Tolerance

    tol = Tolerance("p", -half_width, half_width, "uniform", profile="polynomial", degree=degree)
    u = np.random.default_rng(20250101).random((POLY_MOMENT_SAMPLES, degree + 1))
    C = InputSpace._values(tol, u, 0, POLY_MOMENT_SAMPLES)  # (degree + 1, n)
    return C @ C.T / POLY_MOMENT_SAMPLES  # about the known mean 0 (symmetric draws)


# ----------------------------------------------------------------- calibrated first order


@dataclass
class FirstOrder:
    """The first-order error after calibration at a set of points.

    Attributes
    ----------
    columns : Columns
        Raw columns at the judged points.
    R : ndarray, shape (2, m, K)
        Residual Jacobian, model units per drawing unit (drift columns unprojected).
    offset : ndarray, shape (2, m)
        Residual of the deterministic part, model units.
    noise_var : ndarray, shape (2, m)
        Variance of the target noise's share at each point, model units squared.
    fit : Correction
        The correction (for :attr:`noise`).
    sigma : ndarray, shape (2,)
        Target feature noise per direction, model units.
    """

    columns: Columns
    R: np.ndarray
    offset: np.ndarray
    noise_var: np.ndarray
    fit: Correction
    sigma: np.ndarray

    @property
    def noise(self) -> np.ndarray:
        """Covariance of the target noise's share, shape (2, m, 2, m), model units squared.

        Quadratic in the points: only for a few (lengths' ends); stacks and
        variances take :attr:`noise_var`.
        """
        return self.fit.noise_covariance(self.sigma)

    def variance(self) -> np.ndarray:
        """Residual variance per direction and point, shape (2, m), model units squared."""
        c = self.columns
        spread = np.einsum("dmk,kl,dml->dm", self.R, c.cov, self.R)
        return spread + self.noise_var

    def rss(self, coverage: float = 3.0) -> np.ndarray:
        """First-order RSS stack per direction and point, (2, m), model units.

        ``|offset| + sqrt(R band R^T + coverage^2 noise)``: bands at their
        half-widths (as :func:`tolalloc.analysis.stacks.stacks`), the target
        noise at ``coverage`` standard deviations.
        """
        spread = np.einsum("dmk,kl,dml->dm", self.R, self.columns.band, self.R)
        noise = coverage**2 * self.noise_var
        return np.abs(self.offset) + np.sqrt(spread + noise)

    def stacks(self, coverage: float = 3.0, bender: float = 1.5) -> dict[str, np.ndarray]:
        """Worst-case, RSS and Bender stacks, model units, (2, m) each.

        As :func:`tolalloc.analysis.stacks.stacks` on the residual columns. The
        worst case adds ``|R_k| h_k`` (``h_k`` each column's half-band), but
        ``t sqrt(R_sin^2 + R_cos^2)`` for a periodic profile (exact: any phase,
        amplitude up to ``t``); a polynomial's terms add term by term. The
        target noise counts at ``coverage`` standard deviations.
        """
        shift = np.abs(self.offset)
        rss = self.rss(coverage) - shift
        half = np.sqrt(np.diag(self.columns.band))
        names = self.columns.names
        wc = np.abs(self.R) @ half
        for k, name in enumerate(names):
            if name.endswith(".sin") and names[k + 1] == name[:-4] + ".cos":
                a, b = self.R[..., k], self.R[..., k + 1]  # equal half-bands, t
                wc += (np.hypot(a, b) - np.abs(a) - np.abs(b)) * half[k]
        noise = coverage * np.sqrt(self.noise_var)
        return {"wc": shift + wc + noise, "rss": shift + rss, "bender": shift + bender * rss}


def first_order(
    study, cal: Calibration, points=None, correction: Correction | None = None
) -> FirstOrder:
    """The calibrated first order at ``points`` (default: the study's field).

    Returns
    -------
    FirstOrder
    """
    points = study.field_mm if points is None else points
    fit = Correction(cal, study.model, points) if correction is None else correction
    cols_F = first_order_columns(study, fit.judged, cal)
    R, offset = cols_F.J.copy(), cols_F.offset.copy()
    if fit.fitted:
        cols_T = first_order_columns(study, fit.target, cal)
        R = fit.project(cols_T.J, cols_F.J)
        R[..., cols_F.drift] = cols_F.J[..., cols_F.drift]  # calibrated without its drift
        offset = fit.project(cols_T.offset[..., None], cols_F.offset[..., None])[..., 0]
    sigma = noise_sigma(cal, study.camera)
    noise = fit.noise_variance(sigma)
    return FirstOrder(cols_F, R, offset + cols_F.offset_drift, noise, fit, sigma)


def surrogate_terms(study, fo: FirstOrder, free) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The calibrated first order as the allocation surrogate takes it, in pixels.

    Parameters
    ----------
    study : Study
    fo : FirstOrder
    free : list of str
        The sources the allocation sets (constant along the rail: one column each).

    Returns
    -------
    A : ndarray, shape (2 m, F)
        Residual sensitivity of each free source, px per drawing unit; rows x at
        every point, then y (as :class:`~tolalloc.analysis.surrogate.Stackup`).
    fixed_var : ndarray, shape (2 m,)
        Variance of everything else (locked sources, profile terms, drift and
        target noise), px squared.
    mean : ndarray, shape (2 m,)
        Residual mean shift, px (signed).
    """
    R = to_pixels(study, fo.R)
    m = R.shape[1]
    cols = [fo.columns.names.index(s) for s in free]
    rest = np.setdiff1d(np.arange(len(fo.columns.names)), cols)
    cov = fo.columns.cov[np.ix_(rest, rest)]
    var = np.einsum("dmk,kl,dml->dm", R[..., rest], cov, R[..., rest])
    var = var + to_pixels(study, to_pixels(study, fo.noise_var))
    return R[..., cols].reshape(2 * m, -1), var.reshape(-1), to_pixels(study, fo.offset).reshape(-1)


def to_pixels(study, values) -> np.ndarray:
    """Model-unit values (2, ...) in pixels: x per scan line, y per sensor pixel."""
    pitch = np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    return values / pitch.reshape((2,) + (1,) * (np.ndim(values) - 1))


# ----------------------------------------------------------------- exact path


def drift_errors(study, cal: Calibration, u) -> np.ndarray:
    """Drift of a block of machines from unit samples ``u`` (n, D), model units (n, S).

    Columns of ``u`` follow ``cal.drift``'s order; drawn independently of the
    calibrated machine (the caller gives them their own random stream).
    """
    u = np.clip(np.atleast_2d(u), 2.0**-53, 1.0 - 2.0**-53)
    out = np.zeros((u.shape[0], len(study.sources)))
    for c, (name, tol) in enumerate(cal.drift.items()):
        i = study.sources.index(name)
        out[:, i] = frozen_distribution(tol).ppf(u[:, c]) * study.scale[i]
    return out


def calibrated_errors(
    study, correction: Correction, machines, drift=None, noise=None, fit_noise=None
) -> np.ndarray:
    """Exact residual image errors of a block of machines, model units, (2, n, mf).

    Parameters
    ----------
    machines : Machines
        From :meth:`tolalloc.analysis.sampling.InputSpace.map`.
    drift : ndarray, shape (n, S), optional
        Drift (model units), seen at the judged points only.
    noise : ndarray, shape (2, n, mt), optional
        Target feature location errors, model units, added to the target's errors.
    fit_noise : ndarray, shape (n, p), optional
        The target noise's share of the fitted parameters
        (:meth:`Correction.draw_fit_noise`), added to the fit: the same noise as
        ``noise`` in another form, so not both.
    """
    if noise is not None and fit_noise is not None:
        raise ValueError(
            "give the target noise as feature errors (noise) or as its share of the"
            " fit (fit_noise), not both"
        )
    model = study.model
    judged = machines.errors if drift is None else machines.errors + drift
    e_F = np.stack(model.image_error(judged, correction.judged.points, machines.rail))
    if not correction.fitted:
        return e_F
    e_T = np.stack(model.image_error(machines.errors, correction.target.points, machines.rail))
    if noise is not None:
        e_T = e_T + noise
    return correction.residual(e_T, e_F, fit_noise)


# ----------------------------------------------------------------- lengths


def length_directions(cal: Calibration) -> np.ndarray:
    """Unit vectors from each measurand's first point to its second, shape (k, 2)."""
    d = np.array([m.points[1] - m.points[0] for m in cal.measurands]).reshape(-1, 2)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def length_columns(cal: Calibration, geometry: Geometry, R) -> np.ndarray:
    """First-order length errors ``u . (e2 - e1)`` in object mm, shape (k, ...).

    Parameters
    ----------
    geometry : Geometry
        At :attr:`Calibration.measurand_points` (first ends, then second ends).
    R : ndarray, shape (2, 2 k, ...)
        Residual image errors there (columns, or samples), model units.
    """
    k = len(cal.measurands)
    shape = (2 * k,) + (1,) * (R.ndim - 2)
    obj = np.stack([R[0], R[1] / geometry.slope.reshape(shape)])  # object mm
    u = length_directions(cal).T.reshape((2, k) + (1,) * (R.ndim - 2))
    return np.sum(u * (obj[:, k:] - obj[:, :k]), axis=0)


def measured_points(model, geometry: Geometry, residual) -> np.ndarray:
    """Object positions the calibrated machine reports, shape (n, m, 2), mm.

    The ideal camera's inverse applied to the erroneous image position: image x
    is object x on the ideal machine, and image y is inverted by Newton steps
    on the ideal ``y_image(Y)`` with its local slope.

    Parameters
    ----------
    residual : ndarray, shape (2, n, m)
        Residual image errors, model units.
    """
    n, m = residual.shape[1:]
    X = np.broadcast_to(geometry.points[:, 0] + residual[0], (n, m))
    target_y = geometry.image[:, 1] + residual[1]
    Y = geometry.points[:, 1] + residual[1] / geometry.slope
    for _ in range(INVERSE_STEPS):
        g = ideal_geometry(model, np.column_stack([X.ravel(), Y.ravel()]))
        Y = Y - (g.image[:, 1].reshape(n, m) - target_y) / g.slope.reshape(n, m)
    return np.stack([X, Y], axis=-1)


def length_errors(model, cal: Calibration, geometry: Geometry, residual) -> np.ndarray:
    """Exact change of each measured length, object mm, shape (n, k).

    ``geometry`` and ``residual`` (2, n, 2 k) are at :attr:`Calibration.measurand_points`.
    """
    k = len(cal.measurands)
    P = measured_points(model, geometry, residual)
    measured = np.linalg.norm(P[:, k:] - P[:, :k], axis=-1)
    nominal = np.linalg.norm(geometry.points[k:] - geometry.points[:k], axis=-1)
    return measured - nominal


def length_stacks(study, cal: Calibration, coverage: float = 3.0) -> np.ndarray:
    """First-order RSS stack of each measured length after calibration, object um, (k,).

    ``|offset| + sqrt(L band L^T + coverage^2 L_n noise L_n^T)``, as :meth:`FirstOrder.rss`.
    """
    fit = Correction(cal, study.model, cal.measurand_points)
    fo = first_order(study, cal, correction=fit)
    L = length_columns(cal, fit.judged, fo.R)
    offset = length_columns(cal, fit.judged, fo.offset[:, :, None])[:, 0]
    spread = np.einsum("kc,cd,kd->k", L, fo.columns.band, L)
    m = len(fit.judged.points)
    N = length_columns(cal, fit.judged, fo.noise.reshape(2, m, 2 * m))  # (k, 2 m)
    N = length_columns(cal, fit.judged, N.T.reshape(2, m, -1))  # (k, k)
    return 1e3 * (np.abs(offset) + np.sqrt(spread + coverage**2 * np.diag(N)))


def removed_share(study, cal: Calibration, points=None) -> tuple:
    """Largest |sensitivity| per first-order column, raw and after calibration.

    Returns
    -------
    raw_px, calibrated_px : ndarray, shape (2, K)
        Pixels per drawing unit of each column's coefficient (max over points).
    removed_pct : ndarray, shape (2, K)
        :func:`removed_pct` of the two.
    names : list of str
        The columns (:attr:`Columns.names`).
    """
    fo = first_order(study, cal, points)
    raw = np.abs(to_pixels(study, fo.columns.J)).max(axis=1)
    calibrated = np.abs(to_pixels(study, fo.R)).max(axis=1)
    return raw, calibrated, removed_pct(raw, calibrated), fo.columns.names


#: A calibrated sensitivity at or below this (px per drawing unit) is the fit's rounding.
ROUNDING_PX = 1e-12


def removed_pct(raw, calibrated) -> np.ndarray:
    """``100 (1 - calibrated / raw)``: negative where calibration adds error; 0 where
    neither has any; NaN where only the calibrated one has (a fit that couples the
    directions, rigid or similarity, adds error where the source had none)."""
    raw, calibrated = np.asarray(raw, dtype=float), np.asarray(calibrated, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = 100.0 * (1.0 - calibrated / raw)
    added = np.where(calibrated > ROUNDING_PX, np.nan, 0.0)
    return np.where(raw > 0, share, added)


def calibrated_pixel_errors(
    study, correction: Correction, machines, drift=None, noise=None, fit_noise=None
) -> np.ndarray:
    """:func:`calibrated_errors` in pixels, (2, n, mf)."""
    r = calibrated_errors(study, correction, machines, drift, noise, fit_noise)
    return to_pixels(study, r)


_CORRECTIONS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def is_calibrated(cal: Calibration) -> bool:
    """Whether a study needs the calibrated path (else today's raw path, same bits).

    True for any model but ``none``, and for drift, target noise or measurands.
    """
    noisy = cal.model != "none" and bool(np.any(cal.target_noise_px > 0))
    return cal.model != "none" or bool(cal.drift) or noisy or bool(cal.measurands)


def correction_for(study, cal: Calibration | None = None) -> Correction:
    """The correction judged at the field, then at the measurands' ends; built once.

    Cached per study and calibration object (``cal`` defaults to ``study.calibration``).
    """
    cal = study.calibration if cal is None else cal
    fits = _CORRECTIONS.setdefault(study, {})
    if cal not in fits:
        fits[cal] = Correction(cal, study.model, np.vstack([study.field_mm, cal.measurand_points]))
    return fits[cal]


def inspection_errors(
    study, machines, rng: np.random.Generator, cal: Calibration | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """What a block of machines inspects after calibration: the Monte Carlo engine's input.

    Draws, from ``rng`` and in this order, the drift (one uniform per drift
    band and machine) and the target noise's share of each machine's fit
    (standard normals (n, p), :meth:`Correction.draw_fit_noise`), so that a
    block's numbers depend only on its generator.

    Parameters
    ----------
    machines : Machines
    rng : numpy.random.Generator
        The block's generator, after the machines' own draws.
    cal : Calibration, optional
        Default ``study.calibration`` (``--calibration`` passes another).

    Returns
    -------
    pixels : ndarray, shape (2, n, m)
        Residual image errors at the field, x and y pixels.
    lengths_um : ndarray, shape (n, k)
        Change of each measured length, object um.
    """
    cal = study.calibration if cal is None else cal
    fit = correction_for(study, cal)
    n, mf = len(machines.errors), len(study.field_mm)
    drift = drift_errors(study, cal, rng.random((n, len(cal.drift)))) if cal.drift else None
    fit_noise = fit.draw_fit_noise(noise_sigma(cal, study.camera), rng, n)
    r = calibrated_errors(study, fit, machines, drift, fit_noise=fit_noise)
    ends = split_geometry(fit.judged, mf)
    lengths = length_errors(study.model, cal, ends, r[:, :, mf:]) if cal.measurands else None
    return to_pixels(study, r[:, :, :mf]), (np.zeros((n, 0)) if lengths is None else 1e3 * lengths)


def split_geometry(g: Geometry, start: int) -> Geometry:
    """The points of ``g`` from index ``start`` on (the measurands' ends after the field)."""
    return Geometry(g.points[start:], g.image[start:], g.q[start:], g.slope[start:])
