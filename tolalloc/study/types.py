"""The data types a study's ``[tolerances]`` parse into (parsing lives in
:mod:`tolalloc.study.tolerances`; the cost models' type stays in
:mod:`tolalloc.study.costs`).

Mean shift semantics (one rule for every distribution): ``shift`` moves the
*process*, i.e. the whole distribution a source's values are drawn from, by
``shift`` drawing units; the band stays where the drawing puts it. ``normal``,
``uniform`` and ``triangular`` describe parts as the process makes them, so a
shifted one may leave its band (and the Monte Carlo counts those machines);
``truncnormal`` describes inspected parts: the shifted normal is cut at the
band's limits, so its values never leave the band and its actual mean lies
between the band's centre and ``centre + shift``. The analysis takes every
source's actual mean and spread from scipy (:mod:`tolalloc.analysis.moments`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tolalloc.study.costs import CostModel
from tolalloc.study.units import source_kind

DISTRIBUTIONS = ("normal", "uniform", "triangular", "truncnormal")
PROFILES = ("constant", "polynomial", "periodic", "table")
DEFAULTS = {"distribution": "normal", "coverage": 3.0}
#: Free-text keys a tolerance entry or a joint may carry, naming the part and its
#: drawing for the reviewer; a source takes its joint's for those it does not set.
NOTE_KEYS = ("description", "drawing", "note")


class StudyWarning(UserWarning):
    """Something in a study that loads but deserves a reviewer's attention."""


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
        How far the process (the distribution before any cut) is moved from the
        band's centre, drawing units.
    value : float or None
        A fixed measured value; then the band is ``(value, value)``.
    profile : str
        Rail sources only: one of :data:`PROFILES`.
    degree : int
        Polynomial profiles: the curve's degree.
    period_mm : float
        Periodic profiles: the period along the travel.
    table : ndarray, shape (k, 2)
        Table profiles: ``position_mm, value`` rows, increasing positions.
    locked : bool
        Allocation keeps this band as it is.
    min_band, max_band : float or None
        Allocation bounds on the half-width, drawing units.
    cost : CostModel or None
        This source's own cost model (None: the study's default for its kind).
    description, drawing, note : str or None
        Free text for the reviewer: what the feature is ("flatness of the
        camera bracket's mounting face"), the drawing it is dimensioned on
        ("LS-2041") and any remark; each one the source's own or else its joint's.
    """

    name: str
    lower: float
    upper: float
    distribution: str = DEFAULTS["distribution"]
    coverage: float = DEFAULTS["coverage"]
    shift: float = 0.0
    value: float | None = None
    profile: str = "constant"
    degree: int = 0
    period_mm: float = 0.0
    table: np.ndarray | None = field(default=None, repr=False, compare=False)
    locked: bool = False
    min_band: float | None = None
    max_band: float | None = None
    cost: CostModel | None = None
    description: str | None = None
    drawing: str | None = None
    note: str | None = None

    @property
    def kind(self) -> str:
        """``"linear"`` or ``"angular"`` (see :func:`tolalloc.study.units.source_kind`)."""
        return source_kind(self.name)

    @property
    def notes(self) -> dict[str, str]:
        """The free-text keys that are set, in :data:`NOTE_KEYS` order."""
        return {k: getattr(self, k) for k in NOTE_KEYS if getattr(self, k) is not None}

    @property
    def random(self) -> bool:
        """Whether the source has a random part (a band) at all."""
        return self.value is None and self.upper > self.lower

    @property
    def half_width(self) -> float:
        return 0.5 * (self.upper - self.lower)

    @property
    def centre(self) -> float:
        """The band's centre (a fixed value: the value), drawing units."""
        if self.value is not None:
            return self.value
        return 0.5 * (self.upper + self.lower)

    @property
    def process_mean(self) -> float:
        """The process's mean, ``centre + shift``, drawing units.

        The mean of the values drawn for every distribution but a shifted
        ``truncnormal``, whose cut pulls it back towards the centre; take actual
        moments from :func:`tolalloc.analysis.moments.source_bands`.
        """
        return self.centre + self.shift

    #: Kept while callers move to :attr:`process_mean` or the analysis's moments.
    mean = process_mean

    @property
    def bound_warning(self) -> str | None:
        """Why the band lies outside its own ``min``/``max`` bounds, or None.

        Such a drawing loads (it is what review is for); the allocation never
        proposes a band outside the bounds.
        """
        t = self.half_width
        if self.min_band is not None and t < self.min_band:
            return f"half-band {t:g} is below its own min = {self.min_band:g}"
        if self.max_band is not None and t > self.max_band:
            return f"half-band {t:g} is above its own max = {self.max_band:g}"
        return None
