"""The analyses of a study: sampling of the tolerance bands, streaming
statistics, the Monte Carlo engine and its result, first-order sensitivities
and tolerance stacks, Sobol ranking (SALib), allocation (cvxpy) and its sweep,
validation against measured sensitivities, evaluation of given machines, and
the backends that run blocks of machines (threads or Dask). It may import
``model``, ``study`` and tolalloc's base modules; never ``report`` (the one
listed exception: a result's ``plot()`` delegates, at call time, to
:mod:`tolalloc.report.plots`).

Names are imported on first use, so that ``tolalloc sensitivity`` never loads
cvxpy or SALib. No submodule is named like a function it exports (the cost
curve's module is ``cost_curve``, its function ``sweep``): importing the module
would otherwise replace the function on the package.
"""

from tolalloc.lazy import lazy_exports

_NAMES = {
    "simulate": "tolalloc.analysis.montecarlo",
    "SimulationResult": "tolalloc.analysis.results",
    "sobol": "tolalloc.analysis.ranking",
    "SobolResult": "tolalloc.analysis.ranking",
    "allocate": "tolalloc.analysis.allocation",
    "AllocationResult": "tolalloc.analysis.allocation",
    "sweep": "tolalloc.analysis.allocation",
    "evaluate": "tolalloc.analysis.evaluation",
    "validate": "tolalloc.analysis.validation",
    "jacobian_px": "tolalloc.analysis.sensitivity",
    "sensitivity_table": "tolalloc.analysis.sensitivity",
    "LocalBackend": "tolalloc.analysis.backends",
    "DaskBackend": "tolalloc.analysis.backends",
    "get_backend": "tolalloc.analysis.backends",
}
__all__ = sorted(_NAMES)
__getattr__, __dir__ = lazy_exports(__name__, _NAMES, globals())
