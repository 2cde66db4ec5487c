"""Reporting: the design review (every analysis of a study in one run and its
verdict), its self-contained HTML report (Jinja2 templates in ``templates/``,
figures as inline SVG) and the matplotlib figures. It may import ``analysis``,
``study``, ``model`` and tolalloc's base modules; only the CLI, the benchmark
and the top-level API sit above it.

Names are imported on first use (matplotlib and Jinja2 only when asked for).
"""

from tolalloc.lazy import lazy_exports

_NAMES = {
    "Review": "tolalloc.report.review",
    "run_review": "tolalloc.report.review",
    "render": "tolalloc.report.html",
    "plot_simulation": "tolalloc.report.plots",
    "plot_sobol": "tolalloc.report.plots",
    "plot_shares": "tolalloc.report.plots",
    "plot_sweep": "tolalloc.report.plots",
    "plot_bands": "tolalloc.report.plots",
}
__all__ = sorted(_NAMES)
__getattr__, __dir__ = lazy_exports(__name__, _NAMES, globals())
