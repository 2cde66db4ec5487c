"""Where blocks of machines are computed: this machine's cores, or a Dask cluster.

A backend maps a task function over jobs and yields the results in job order;
callers fold them in that order, so every backend gives the same bits. The
study travels to each Dask worker once, not with every block.
"""

from __future__ import annotations

import collections
import os
from concurrent.futures import ThreadPoolExecutor

from tolalloc.errors import TolallocError

BACKENDS = ("local", "dask")


class LocalBackend:
    """numpy and numba over blocks, in threads (numpy's kernels release the GIL)."""

    name = "local"

    def __init__(self, workers: int | None = None):
        self.workers = workers or os.cpu_count() or 1

    def map(self, fn, study, jobs):
        jobs = list(jobs)
        if self.workers <= 1 or len(jobs) <= 1:
            yield from (fn(study, *job) for job in jobs)
            return
        with ThreadPoolExecutor(self.workers) as pool:
            futures = collections.deque()
            for job in jobs:  # a bounded window of blocks in flight
                futures.append(pool.submit(fn, study, *job))
                if len(futures) >= 2 * self.workers:
                    yield futures.popleft().result()
            while futures:
                yield futures.popleft().result()

    def close(self):
        pass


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
                self.client = Client(scheduler, timeout=5)
        except OSError as exc:
            raise TolallocError(
                f"cannot reach the Dask scheduler ({exc})", key="--scheduler"
            ) from None
        self._shipped = {}

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def _ship(self, study):
        key = id(study)
        if key not in self._shipped:  # keep the study alive with its future
            self._shipped[key] = (study, self.client.scatter(study, broadcast=True, hash=False))
        return self._shipped[key][1]

    def map(self, fn, study, jobs):
        remote = self._ship(study)
        window = 4 * self.workers
        futures = collections.deque()
        for job in jobs:
            futures.append(self.client.submit(fn, remote, *job, pure=False))
            if len(futures) >= window:
                yield futures.popleft().result()
        while futures:
            yield futures.popleft().result()

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def get_backend(name="local", scheduler=None, workers=None):
    """A backend by name; ``scheduler`` only for ``"dask"``."""
    if name not in BACKENDS:
        raise TolallocError(f"expected one of {', '.join(BACKENDS)}, got {name!r}", key="--backend")
    if name == "local":
        if scheduler is not None:
            raise TolallocError("--scheduler needs --backend dask", key="--scheduler")
        return LocalBackend(workers)
    return DaskBackend(scheduler)
