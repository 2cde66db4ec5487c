"""The Dask backend gives the local backend's numbers bit for bit: Monte Carlo,
Sobol and allocation, on a LocalCluster of two worker processes on loopback."""

from __future__ import annotations

import numpy as np
import pytest

import tolalloc
from tolalloc.analysis.backends import DaskBackend, LocalBackend
from tolalloc.analysis.montecarlo import BLOCK_SIZE, run_blocks


@pytest.fixture(scope="module")
def dask_backend():
    pytest.importorskip("distributed")
    backend = DaskBackend(n_workers=2)
    assert backend.workers == 2
    yield backend
    backend.close()


def assert_same_stats(a, b):
    assert a.n == b.n and a.within == b.within
    np.testing.assert_array_equal(a.hist, b.hist)
    np.testing.assert_array_equal(a.max, b.max)
    np.testing.assert_array_equal(a.moments.mean, b.moments.mean)
    np.testing.assert_array_equal(a.moments.m2, b.moments.m2)


def test_simulate_is_bit_identical_across_backends(paper, dask_backend):
    sizes = [BLOCK_SIZE] * 6 + [77]
    local = run_blocks(paper, 21, 0, sizes, backend=LocalBackend(1))
    threads = run_blocks(paper, 21, 0, sizes, backend=LocalBackend(2))
    remote = run_blocks(paper, 21, 0, sizes, backend=dask_backend)
    assert_same_stats(local, threads)
    assert_same_stats(local, remote)


def test_constant_rail_study_through_the_kernel(with_tolerances, dask_backend):
    study = with_tolerances("delta12x = 10\neps15y = 20\neps56x = 30\ndelta23sz = 3\n")
    a = tolalloc.simulate(study, 3 * BLOCK_SIZE, seed=4, workers=1)
    b = tolalloc.simulate(study, 3 * BLOCK_SIZE, seed=4, backend=dask_backend)
    assert a.within == b.within
    np.testing.assert_array_equal(a.mean_px, b.mean_px)
    np.testing.assert_array_equal(a.std_px, b.std_px)


def test_the_study_is_shipped_once(paper, dask_backend):
    run_blocks(paper, 1, 0, [512] * 8, backend=dask_backend)
    run_blocks(paper, 2, 0, [512] * 8, backend=dask_backend)
    shipped = [s for s, _ in dask_backend._shipped.values()]
    assert sum(s is paper for s in shipped) == 1


def test_sobol_is_bit_identical_across_backends(paper, dask_backend):
    cols = ["S1", "S1_conf", "ST", "ST_conf"]
    a = tolalloc.sobol(paper, 64, seed=2, workers=2).to_pandas()[cols]
    b = tolalloc.sobol(paper, 64, seed=2, backend=dask_backend).to_pandas()[cols]
    np.testing.assert_array_equal(a.to_numpy(), b.to_numpy())


def test_allocation_is_the_same_on_dask(paper, dask_backend):
    a = tolalloc.allocate(paper, 1.0, 1.0, 0.99, samples=2048, seed=3)
    b = tolalloc.allocate(paper, 1.0, 1.0, 0.99, samples=2048, seed=3, backend=dask_backend)
    assert a.tolerances == b.tolerances
    assert a.verified_yield == b.verified_yield and a.yield_ci == b.yield_ci
    assert [t.yield_ for t in a.attempts] == [t.yield_ for t in b.attempts]


def test_backend_options(cli, paper):
    r = cli("simulate", paper.path, "--samples", "100", "--backend", "spark")
    assert r.exit_code == 2 and "--backend" in r.output
    r = cli("simulate", paper.path, "--samples", "100", "--scheduler", "tcp://127.0.0.1:8786")
    assert r.exit_code == 2 and "--backend dask" in r.output
