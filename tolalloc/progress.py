"""Progress on the terminal (rich) for the CLI; off when stderr is not a terminal.

The analyses know nothing of terminals: they take a callback
(``simulate(progress=)``, ``run_review(step=)``) and these objects are such
callbacks, drawing a bar or a one-line status on stderr.
"""

from __future__ import annotations

import sys

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn


class Bar:
    """A progress bar as a ``progress(done, planned)`` callback (a context manager).

    Parameters
    ----------
    description : str
        The bar's label.
    show : bool, optional
        Draw it; default only when stderr is a terminal.
    """

    def __init__(self, description: str, show: bool | None = None):
        self.description = description
        self.show = sys.stderr.isatty() if show is None else show
        self._bar = self._task = None

    def __enter__(self) -> Bar:
        if self.show:
            columns = (
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
            )
            self._bar = Progress(*columns, console=Console(stderr=True), transient=True)
            self._bar.__enter__()
            self._task = self._bar.add_task(self.description, total=None)
        return self

    def __call__(self, done: int, planned: int) -> None:
        if self._bar is not None:
            # A new run (allocate verifies several) restarts the count.
            self._bar.update(self._task, completed=done, total=planned)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            self._bar = None


class Steps:
    """A one-line status naming the running step, as a ``step(name)`` callback.

    Parameters
    ----------
    description : str
        The status's label (``"reviewing"``).
    show : bool, optional
        Draw it; default only when stderr is a terminal.
    """

    def __init__(self, description: str, show: bool | None = None):
        self.description = description
        self.show = sys.stderr.isatty() if show is None else show
        self._status = None

    def __enter__(self) -> Steps:
        if self.show:
            self._status = Console(stderr=True).status(self.description)
            self._status.__enter__()
        return self

    def __call__(self, name: str) -> None:
        if self._status is not None:
            self._status.update(f"{self.description}: {name}")

    def __exit__(self, *exc) -> None:
        if self._status is not None:
            self._status.__exit__(*exc)
            self._status = None
