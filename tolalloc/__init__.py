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

Names are imported on first use, so that a command loads only what it needs
(cvxpy alone takes most of a second).
"""

from importlib import import_module

from tolalloc.errors import TolallocError
from tolalloc.study.loader import Study, load_study
from tolalloc.version import __version__

_LAZY = {
    "allocate": "analysis.allocation",
    "evaluate": "analysis.evaluation",
    "sobol": "analysis.ranking",
    "sweep": "analysis.allocation",
    "simulate": "analysis.montecarlo",
    "plot_sweep": "report.plots",
    "run_review": "report.review",
    "jacobian_px": "analysis.sensitivity",
    "sensitivity_table": "analysis.sensitivity",
}

# No module is named like a function here: importing it would bind the module,
# not the function, on the package (and this hook would never be asked).
__all__ = ["Study", "TolallocError", "load_study", "__version__", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'tolalloc' has no attribute {name!r}")
