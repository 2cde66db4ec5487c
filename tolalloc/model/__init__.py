"""The machine model: homogeneous transforms, the kinematic chain, the line-scan
camera, guide-rail running-error profiles, and the error model (exact image
error through the numba kernels, and its first-order Jacobian). Units are mm
and rad. It is the bottom layer: it knows nothing of files, and imports only
numpy, numba and tolalloc's base modules (``errors``, ``version``,
``jsonable``, ``files``), never ``study``, ``analysis`` or ``report``.

Names are imported on first use, so that importing one module of the model
does not compile or load the kernels.
"""

from tolalloc.lazy import lazy_exports

_NAMES = {
    "Chain": "tolalloc.model.chain",
    "Joint": "tolalloc.model.chain",
    "LineScanCamera": "tolalloc.model.camera",
    "ErrorModel": "tolalloc.model.error_model",
    "RailProfiles": "tolalloc.model.profiles",
    "scaled_legendre": "tolalloc.model.profiles",
    "error_transform": "tolalloc.model.transforms",
    "rotation_xyz": "tolalloc.model.transforms",
}
__all__ = sorted(_NAMES)
__getattr__, __dir__ = lazy_exports(__name__, _NAMES, globals())
