"""Study files: reading, validating and writing the TOML description of one
machine (the reader, tolerance bands, cost models, drawing units, CSV input
tables, revisions and their diff), and the :class:`Study` they produce, which
builds its :class:`~tolalloc.model.error_model.ErrorModel`. It may import
``model`` and tolalloc's base modules, never ``analysis`` or ``report``.

Names are imported on first use: ``load_study`` needs neither the revision
writer (tomlkit) nor anything of the analysis.
"""

from tolalloc.lazy import lazy_exports

_NAMES = {
    "Study": "tolalloc.study.loader",
    "Budget": "tolalloc.study.loader",
    "AllocationSettings": "tolalloc.study.loader",
    "load_study": "tolalloc.study.loader",
    "Tolerance": "tolalloc.study.types",
    "CostModel": "tolalloc.study.costs",
    "diff": "tolalloc.study.revisions",
    "write_revision": "tolalloc.study.revisions",
}
__all__ = sorted(_NAMES)
__getattr__, __dir__ = lazy_exports(__name__, _NAMES, globals())
