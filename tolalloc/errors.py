"""The exceptions tolalloc raises, one small hierarchy for the whole project.

Every error meant for the user derives from :class:`TolallocError`, itself a
:class:`ValueError`, so ``except ValueError`` still catches them. The CLI maps
each class to an exit code (``EXIT_CODES``) and prints its message, never a
traceback.

- :class:`StudyError`: a bad study or input file; names the file and the key.
- :class:`ParameterError`: a bad argument of the Python API; names the
  parameter (the CLI translates it to its flag).
- :class:`InfeasibleBudget`: no bands within their bounds meet the budget.
- :class:`NumericalError`: a solver or a numerical method failed.

``cvxpy.SolverError`` is not shadowed: a solver failure reaches the user as a
:class:`NumericalError` whose ``__cause__`` is cvxpy's.
"""

from __future__ import annotations


class TolallocError(ValueError):
    """A user-facing error: bad study, bad CSV, bad argument.

    Parameters
    ----------
    message : str
        What was expected and what was found.
    path : str, optional
        The file the problem is in.
    key : str, optional
        The key (``[camera] focal_length_mm``) or column the problem is at.
    """

    def __init__(self, message: str, path: str | None = None, key: str | None = None):
        self.path = path
        self.key = key
        self.detail = message
        where = ": ".join(str(p) for p in (path, key) if p)
        super().__init__(f"{where}: {message}" if where else message)


class StudyError(TolallocError):
    """A study file, or a CSV it or the user names, is malformed (exit 2)."""


class ParameterError(TolallocError):
    """An argument of the Python API is out of range or of the wrong kind (exit 2).

    Parameters
    ----------
    parameter : str
        The parameter's name in the Python API (``samples``, ``budget_x``).
    message : str
        What was expected and what was given.
    """

    def __init__(self, parameter: str, message: str):
        self.parameter = parameter
        super().__init__(message, key=parameter)


class InfeasibleBudget(TolallocError):
    """No bands within their bounds meet the budget (exit 2)."""


class NumericalError(TolallocError):
    """A solver or a numerical method failed (exit 3)."""


EXIT_CODES: dict[type[TolallocError], int] = {
    NumericalError: 3,
    InfeasibleBudget: 2,
    ParameterError: 2,
    StudyError: 2,
    TolallocError: 2,
}


def exit_code(error: TolallocError) -> int:
    """The CLI's exit code for ``error``: the entry of its nearest class in ``EXIT_CODES``."""
    for cls in type(error).__mro__:
        if cls in EXIT_CODES:
            return EXIT_CODES[cls]
    return 2
