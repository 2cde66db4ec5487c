"""Rare failures by importance sampling: yields such as 99.9937 % (63 ppm out).

Plain Monte Carlo needs about ``3 / p`` machines before it can show a failure
rate ``p`` is small (61 000 for 63 ppm even with no failure at all). Here the
random inputs are drawn in a standard normal space ``z`` (``u = Phi(z)`` feeds
the study's :class:`~tolalloc.analysis.sampling.InputSpace`, so every source
keeps its own distribution) from a *defensive mixture*
(Hesterberg 1995, *Technometrics* 37):

    q(z) = pi_0 phi(z) + sum_r pi_r phi(z - z*_r)

The failure set of the first-order model is a union of half-spaces, one per
field point, image direction and sign: ``s (c_r + a_r . z) > B_r``. Its design
points ``z*_r = a_r t_r / |a_r|^2`` (``t_r = B_r - s c_r``) are where failure is
likeliest; each gets a weight proportional to its first-order probability
``Phi(-t_r / |a_r|)``, and the nominal density keeps ``pi_0`` so that no weight
exceeds ``1 / pi_0``. Failures are then decided on the exact model; the
estimate ``mean(1[fail] phi(z) / q(z))`` is unbiased whatever the surrogate's
errors (they only cost variance), and its interval is the normal one from the
sample variance of the weighted indicators.

Only the constant sources' dimensions are shifted; rail-profile coefficients
keep their nominal draws. Blocks are seeded like the Monte Carlo's and folded in
block order, so the same seed gives the same bits on every backend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.special import logsumexp

from tolalloc import arguments
from tolalloc.analysis.backends import LocalBackend
from tolalloc.analysis.moments import rail_table_shift_px, source_bands
from tolalloc.analysis.montecarlo import block_rng, block_sizes, pixel_errors
from tolalloc.analysis.products import by_rows
from tolalloc.analysis.sampling import space_for
from tolalloc.analysis.sensitivity import jacobian_px

#: Mixture components kept (the likeliest half-spaces; None: all), and the nominal share.
#: Keeping few misses failure modes (one direction's neighbouring points crowd out the
#: other's) and the estimate's variance explodes; all of them cost one small matrix product.
COMPONENTS = None
DEFENSIVE = 0.2


@dataclass(frozen=True)
class Proposal:
    """The mixture: component shares ``weights`` (K + 1,), the nominal first, and
    ``shifts`` (K + 1, D) in the standard normal input space."""

    weights: np.ndarray
    shifts: np.ndarray

    def log_ratio(self, z: np.ndarray) -> np.ndarray:
        """``log(phi(z) / q(z))`` for samples ``z`` of shape (n, D)."""
        half = 0.5 * np.sum(self.shifts**2, axis=1)
        return -logsumexp(by_rows(z, self.shifts.T) - half, b=self.weights, axis=1)


def proposal(study, components: int | None = COMPONENTS, defensive: float = DEFENSIVE) -> Proposal:
    """The defensive mixture for ``study``'s failure set, from its first-order model."""
    space = space_for(study)
    J = jacobian_px(study)  # (2, m, S) px per drawing unit
    bands = source_bands(study)
    budget = np.array([study.budget.x_px, study.budget.y_px])
    # Slope of each source's value in z at z = 0 is taken as its standard deviation:
    # exact for normal sources; for others it only shapes the proposal.
    A = np.zeros((2, J.shape[1], space.dimension))
    unshifted = np.zeros(J.shape[:2])  # first-order variance of the profiles, px^2
    for i, tol, col, dist in space._plan:
        if dist is not None:
            A[:, :, col] = J[:, :, i] * bands.sigma[i]
        elif tol.random:
            unshifted += (J[:, :, i] * bands.sigma[i]) ** 2
    centre = J @ bands.mean + rail_table_shift_px(study)  # (2, m)
    rows_a, rows_t, rows_v = [], [], []
    for sign in (1.0, -1.0):
        rows_a.append((sign * A).reshape(-1, space.dimension))
        rows_t.append((budget[:, None] - sign * centre).reshape(-1))
        rows_v.append(unshifted.reshape(-1))
    a, t, v = np.concatenate(rows_a), np.concatenate(rows_t), np.concatenate(rows_v)
    norm2 = np.sum(a**2, axis=1)
    keep = norm2 > 0
    a, t, v, norm2 = a[keep], t[keep], v[keep], norm2[keep]
    # The profiles' share of the spread is not shifted: the likeliest failing z of the
    # shifted dimensions is then a t / (|a|^2 + v), and the half-space's probability
    # Phi(-t / sqrt(|a|^2 + v)).
    beta = t / np.sqrt(norm2 + v)
    order = np.argsort(beta, kind="stable")[:components]
    shares = stats.norm.sf(beta[order])
    shifts = a[order] * (t[order] / (norm2[order] + v[order]))[:, None]
    if shares.sum() == 0:
        shares = np.ones_like(shares)
    weights = np.concatenate([[defensive], (1.0 - defensive) * shares / shares.sum()])
    return Proposal(weights, np.vstack([np.zeros(space.dimension), shifts]))


@dataclass(frozen=True)
class RareEstimate:
    """An importance-sampling estimate of the failure rate.

    Attributes
    ----------
    samples : int
        Machines run.
    failure_rate : float
        Estimated probability that a machine is out of budget.
    failure_ci : (float, float)
        Its 95 % interval (normal, from the weighted indicators' variance).
    effective_samples : float
        Kish's effective sample size of the failing samples' weights.
    """

    samples: int
    failure_rate: float
    failure_ci: tuple[float, float]
    effective_samples: float

    @property
    def yield_(self) -> float:
        return 1.0 - self.failure_rate

    @property
    def yield_ci(self) -> tuple[float, float]:
        return 1.0 - self.failure_ci[1], 1.0 - self.failure_ci[0]

    @property
    def ppm_out(self) -> float:
        return 1e6 * self.failure_rate


def _block(study, q: Proposal, seed: int, index: int, size: int):
    """Sums over one block: n, sum w 1[fail], sum (w 1[fail])^2."""
    rng = block_rng(seed, index)
    which = rng.choice(len(q.weights), size=size, p=q.weights)
    z = rng.standard_normal((size, q.shifts.shape[1])) + q.shifts[which]
    machines = space_for(study).map(stats.norm.cdf(z))
    worst = np.abs(pixel_errors(study, machines)).max(axis=2)
    budget = np.array([study.budget.x_px, study.budget.y_px])
    fail = np.any(worst > budget[:, None], axis=0)
    w = np.where(fail, np.exp(q.log_ratio(z)), 0.0)
    return size, float(w.sum()), float((w**2).sum())


def rare_failure_rate(
    study,
    samples: int = 65_536,
    seed: int = 0,
    components: int | None = COMPONENTS,
    defensive: float = DEFENSIVE,
    backend=None,
) -> RareEstimate:
    """Estimate a small out-of-budget rate by importance sampling on the exact model.

    Parameters
    ----------
    study : Study
        The loaded study; its budget decides failure.
    samples : int
        Machines drawn from the proposal.
    seed : int
        Seeds the blocks as :func:`~tolalloc.analysis.montecarlo.simulate` does.
    components : int, optional
        Half-spaces kept in the mixture (the likeliest first); default all.
    defensive : float
        The nominal density's share, ``0 < defensive < 1``; weights stay below
        ``1 / defensive``.
    backend : LocalBackend or DaskBackend, optional
        Where the blocks run.

    Returns
    -------
    RareEstimate
    """
    arguments.study(study)
    samples = arguments.sample_count("samples", samples)
    seed = arguments.seed("seed", seed)
    if components is not None:
        components = arguments.positive_int("components", components)
    defensive = arguments.fraction("defensive", defensive)
    q = proposal(study, components, defensive)
    backend = LocalBackend() if backend is None else backend
    jobs = [(q, seed, b, n) for b, n in enumerate(block_sizes(samples))]
    n = s1 = s2 = 0.0
    for size, a, b in backend.map(_block, study, jobs):
        n, s1, s2 = n + size, s1 + a, s2 + b
    p = s1 / n
    se = np.sqrt(max(s2 / n - p * p, 0.0) / n)
    half = stats.norm.ppf(0.975) * se
    ess = s1 * s1 / s2 if s2 > 0 else 0.0
    return RareEstimate(int(n), p, (max(p - half, 0.0), p + half), ess)
