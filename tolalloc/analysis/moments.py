"""Each source's first-order description: mean, half-band and spread, drawing units.

The one place the stacks, the allocation surrogate and the report take a
source's moments from, so that the three cannot disagree.
"""

from __future__ import annotations

import numpy as np

from tolalloc.analysis.sampling import standard_deviation


def source_bands(study):
    """Per source: mean, half-band and standard deviation, drawing units, shape (S,) each."""
    mean, half, sigma = (np.zeros(len(study.sources)) for _ in range(3))
    for i, name in enumerate(study.sources):
        tol = study.tolerances.get(name)
        if tol is not None:
            mean[i], half[i], sigma[i] = tol.mean, tol.half_width, standard_deviation(tol)
    return mean, half, sigma
