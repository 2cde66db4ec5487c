"""Where blocks of machines are computed: this machine's cores, or a Dask cluster.

A backend maps a task function over jobs and yields the results in job order;
callers fold them in that order, so every backend gives the same bits. The
study travels to each Dask worker once, not with every block.
"""

from __future__ import annotations

import collections
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor

from tolalloc import arguments
from tolalloc.errors import ParameterError, TolallocError

BACKENDS = ("local", "dask")


class LocalBackend:
    """numpy and numba over blocks, in threads (numpy's kernels release the GIL).

    Parameters
    ----------
    workers : int, optional
        Threads (>= 1; 1 runs the blocks one after the other here). Default:
        the machine's cores.
    """

    name = "local"

    def __init__(self, workers: int | None = None):
        if workers is None:
            self.workers = os.cpu_count() or 1
        else:
            self.workers = arguments.positive_int("workers", workers)

    def map(self, fn: Callable, study, jobs: Iterable[tuple]) -> Iterator:
        """``fn(study, *job)`` for each job, yielded in job order.

        Parameters
        ----------
        fn : callable
            The task: ``fn(study, *job)``.
        study : Study
            Passed to every task.
        jobs : iterable of tuple
            Each task's further arguments.

        Yields
        ------
        object
            The tasks' results, in the order of ``jobs``.
        """
        jobs = list(jobs)
        if self.workers <= 1 or len(jobs) <= 1:
            yield from (fn(study, *job) for job in jobs)
            return
        from tolalloc.model import kernels  # numba: only once blocks run

        with ThreadPoolExecutor(self.workers, initializer=kernels.use_one_thread) as pool:
            futures = collections.deque()
            for job in jobs:  # a bounded window of blocks in flight
                futures.append(pool.submit(fn, study, *job))
                if len(futures) >= 2 * self.workers:
                    yield futures.popleft().result()
            while futures:
                yield futures.popleft().result()

    def close(self):
        """Nothing to release: each run's threads end with it."""


#: Seconds a scheduler has to answer. dask's own connect timeout does not cover the
#: handshake: a server of another kind on the port held the connection for ever.
CONNECT_S = 20.0


def _connect(client_class, scheduler: str):
    """A Client of ``scheduler``, or a ParameterError: a wrong address, a server that is no
    Dask scheduler (which can answer garbage, read as a 3 EiB message) or none in time.

    In a daemon thread, so that a connection that never completes is left behind."""
    box = {}

    def connect():
        try:
            box["client"] = client_class(scheduler, timeout=5)
        except Exception as exc:  # noqa: BLE001 - any failure to connect is the address's
            box["error"] = exc

    thread = threading.Thread(target=connect, name="tolalloc-dask-connect", daemon=True)
    thread.start()
    thread.join(CONNECT_S)
    if "client" in box:
        return box["client"]
    if thread.is_alive():
        why = f"no Dask scheduler answered within {CONNECT_S:g} s"
    else:
        exc = box["error"]
        why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    raise ParameterError(
        "scheduler", f"cannot use {scheduler!r} as a Dask scheduler ({why[:300]})"
    ) from None


class DaskBackend:
    """dask.distributed: an existing cluster at ``scheduler``, or a LocalCluster here.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``).
    n_workers : int
        Worker processes of the LocalCluster started when no scheduler is given.
    """

    name = "dask"

    def __init__(self, scheduler: str | None = None, n_workers: int = 2):
        n_workers = arguments.positive_int("n_workers", n_workers)
        if scheduler is not None and not isinstance(scheduler, str):
            raise ParameterError("scheduler", f"expected an address string, got {scheduler!r}")
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise TolallocError("the dask backend needs dask[distributed] installed") from None
        self.cluster = None
        try:
            if scheduler is None:
                self.cluster = LocalCluster(
                    n_workers=n_workers,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                )
                self.client = Client(self.cluster)
            else:
                self.client = _connect(Client, scheduler)
        except OSError as exc:
            raise ParameterError("scheduler", f"cannot reach the Dask scheduler ({exc})") from None
        self._shipped = {}

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def _ship(self, study):
        key = id(study)
        if key not in self._shipped:  # keep the study alive with its future
            self._shipped[key] = (study, self.client.scatter(study, broadcast=True, hash=False))
        return self._shipped[key][1]

    def map(self, fn: Callable, study, jobs: Iterable[tuple]) -> Iterator:
        """``fn(study, *job)`` for each job on the cluster, yielded in job order.

        A block lost with its worker is computed again (its job fixes its
        random numbers, so the bits are the same), the study re-sent to the
        workers there are then; after :attr:`retries` losses in a row, or with
        no worker back within :attr:`wait_s`, a :class:`TolallocError`.

        Parameters
        ----------
        fn : callable
            The task: ``fn(study, *job)``, importable on the workers.
        study : Study
            Sent to every worker once, then passed to every task.
        jobs : iterable of tuple
            Each task's further arguments.

        Yields
        ------
        object
            The tasks' results, in the order of ``jobs``.
        """
        remote = self._ship(study)
        window = 4 * self.workers
        pending = collections.deque()  # (job, future), in job order
        jobs = iter(jobs)
        losses = 0
        while True:
            for job in jobs:
                pending.append((job, self.client.submit(fn, remote, *job, pure=False)))
                if len(pending) >= window:
                    break
            if not pending:
                return
            job, future = pending[0]
            try:
                result = future.result()
            except _lost_errors() as exc:
                losses += 1
                if losses > self.retries:
                    raise TolallocError(
                        f"the Dask cluster lost its workers {losses} times in a row "
                        f"({type(exc).__name__}); giving up"
                    ) from None
                remote = self._recover(study)
                pending = collections.deque(
                    (j, self.client.submit(fn, remote, *j, pure=False)) for j, _ in pending
                )
                continue
            losses = 0
            pending.popleft()
            yield result

    #: Losses of a block in a row before giving up.
    retries = 3
    #: Seconds to wait for a worker to come back after a loss.
    wait_s = 60.0

    def _recover(self, study):
        """Wait for a worker, then send the study again (the scattered copy may be gone)."""
        try:
            self.client.wait_for_workers(1, timeout=self.wait_s)
        except (TimeoutError, OSError):
            raise TolallocError(
                f"the Dask cluster has no workers left (none came back within {self.wait_s:g} s)"
            ) from None
        self._shipped.pop(id(study), None)
        return self._ship(study)

    def close(self):
        """Close the client, and the local cluster if this backend started one."""
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _lost_errors() -> tuple[type[BaseException], ...]:
    """The exceptions by which dask says a task's worker or data was lost, not its code."""
    from concurrent.futures import CancelledError

    from distributed import KilledWorker
    from distributed.comm import CommClosedError

    lost = [CancelledError, KilledWorker, CommClosedError]
    try:
        from distributed.client import FutureCancelledError

        lost.append(FutureCancelledError)
    except ImportError:  # older distributed: a plain CancelledError
        pass
    return tuple(lost)


def get_backend(
    name: str = "local", scheduler: str | None = None, workers: int | None = None
) -> LocalBackend | DaskBackend:
    """A backend by name.

    Parameters
    ----------
    name : {"local", "dask"}
        This machine's threads, or dask.distributed.
    scheduler : str, optional
        The Dask scheduler's address (only with ``"dask"``; default a LocalCluster).
    workers : int, optional
        Threads of the local backend.

    Returns
    -------
    LocalBackend or DaskBackend
        Close it with ``close()`` when done.
    """
    arguments.choice("name", name, BACKENDS)
    if name == "local":
        if scheduler is not None:
            raise ParameterError("scheduler", "a scheduler needs the dask backend")
        return LocalBackend(workers)
    return DaskBackend(scheduler)


def check_backend(backend, parameter: str = "backend"):
    """``backend`` if it maps tasks like the backends here (``map`` and ``close``)."""
    if not (callable(getattr(backend, "map", None)) and callable(getattr(backend, "close", None))):
        raise ParameterError(
            parameter, f"expected a LocalBackend or DaskBackend, got {type(backend).__name__}"
        )
    return backend
