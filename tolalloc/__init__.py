"""tolalloc: Monte Carlo tolerance allocation for line-scan vision inspection machines.

The Python API returns plain numpy arrays, pandas DataFrames and matplotlib
figures::

    import tolalloc
    study = tolalloc.load_study("studies/line_scan_paper.toml")
    tolalloc.sensitivity_table(study)          # the paper's Fig. 5, as a DataFrame
    study.model.image_error(errors, points)    # exact model, mm and rad in
    tolalloc.simulate(study, 100_000).plot()   # Monte Carlo yield and distortion field
    tolalloc.sobol(study, 4096).to_pandas()    # Sobol indices with intervals
    tolalloc.allocate(study, 0.5, 0.5)         # cheapest verified bands
    tolalloc.plot_sweep(tolalloc.sweep(study, 0.4, 3.0, 12))   # cost against budget
    tolalloc.run_review(study).to_html()       # the design-review report

Every error meant for the user is a :class:`TolallocError` (a ``ValueError``):
:class:`StudyError` for a bad file, :class:`ParameterError` for a bad argument
(naming the parameter), :class:`InfeasibleBudget`, :class:`NumericalError`.

Names are imported on first use, so that a command loads only what it needs
(cvxpy alone takes most of a second); ``dir(tolalloc)`` lists them all.
"""

from tolalloc.errors import (
    InfeasibleBudget,
    NumericalError,
    ParameterError,
    StudyError,
    TolallocError,
)
from tolalloc.lazy import lazy_exports
from tolalloc.study.loader import Study, load_study
from tolalloc.version import __version__

# Each lazy name and the module that defines it (the subpackages re-export the
# same objects; tests/test_api.py checks that both agree).
_LAZY = {
    "allocate": "tolalloc.analysis.allocation",
    "sweep": "tolalloc.analysis.allocation",
    "AllocationResult": "tolalloc.analysis.allocation",
    "evaluate": "tolalloc.analysis.evaluation",
    "validate": "tolalloc.analysis.validation",
    "simulate": "tolalloc.analysis.montecarlo",
    "SimulationResult": "tolalloc.analysis.results",
    "sobol": "tolalloc.analysis.ranking",
    "SobolResult": "tolalloc.analysis.ranking",
    "jacobian_px": "tolalloc.analysis.sensitivity",
    "sensitivity_table": "tolalloc.analysis.sensitivity",
    "LocalBackend": "tolalloc.analysis.backends",
    "DaskBackend": "tolalloc.analysis.backends",
    "run_review": "tolalloc.report.review",
    "Review": "tolalloc.report.review",
    "plot_sweep": "tolalloc.report.plots",
}

__all__ = [
    "InfeasibleBudget",
    "NumericalError",
    "ParameterError",
    "Study",
    "StudyError",
    "TolallocError",
    "__version__",
    "load_study",
    *_LAZY,
]

__getattr__, __dir__ = lazy_exports(__name__, _LAZY, globals())
