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
"""

from .allocation import allocate, sweep
from .errors import TolallocError
from .evaluate import evaluate
from .montecarlo import simulate
from .plots import plot_sweep
from .review import run_review
from .sensitivity import jacobian_px, sensitivity_table
from .sobol import sobol
from .study import Study, load_study
from .version import __version__

__all__ = [
    "allocate",
    "sweep",
    "Study",
    "TolallocError",
    "evaluate",
    "jacobian_px",
    "load_study",
    "plot_sweep",
    "run_review",
    "sensitivity_table",
    "simulate",
    "sobol",
    "__version__",
]
