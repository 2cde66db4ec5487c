"""The Dask backend gives the local backend's numbers bit for bit: Monte Carlo,
Sobol and allocation, on a LocalCluster of two worker processes on loopback."""

from __future__ import annotations

import numpy as np
import pytest

import tolalloc
from tolalloc.analysis.backends import DaskBackend, LocalBackend
from tolalloc.analysis.montecarlo import BLOCK_SIZE, run_blocks
from tolalloc.errors import TolallocError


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
    assert r.exit_code == 2 and "--scheduler: " in r.output and "dask backend" in r.output


# Faults: workers killed mid-run. A fresh cluster per test, so that a kill cannot
# disturb the other tests; the nannies restart killed worker processes.


@pytest.fixture
def fault_backend():
    pytest.importorskip("distributed")
    try:
        backend = DaskBackend(n_workers=2)
        backend.client.wait_for_workers(2, timeout=60)
    except Exception as exc:  # noqa: BLE001 - only a cluster that cannot start skips
        pytest.skip(f"dask's LocalCluster cannot start here: {type(exc).__name__}: {exc}")
    yield backend
    backend.close()


def _kill_workers(backend, count):
    import os
    import signal

    pids = sorted(backend.client.run(os.getpid).values())
    for pid in pids[:count]:
        os.kill(pid, signal.SIGKILL)
    return pids[:count]


@pytest.mark.parametrize("count", [1, 2], ids=["one-worker", "all-workers"])
def test_killed_workers_give_the_same_bits(paper, fault_backend, count):
    sizes = [512] * 12
    expected = run_blocks(paper, 8, 0, sizes, backend=LocalBackend(1))
    killed = []

    def kill_after_first_block(done, planned):
        if not killed:
            killed.extend(_kill_workers(fault_backend, count))

    got = run_blocks(paper, 8, 0, sizes, kill_after_first_block, backend=fault_backend)
    assert len(killed) == count
    assert_same_stats(expected, got)


def test_workers_lost_for_good_end_in_one_clear_error(paper, fault_backend):
    import os

    def always_dies(study, job):
        os._exit(1)  # the worker process dies with every attempt

    fault_backend.retries = 1
    with pytest.raises(TolallocError, match="lost its workers|no workers left"):
        list(fault_backend.map(always_dies, paper, [(k,) for k in range(4)]))


@pytest.mark.parametrize("address", ["foo://", "notanaddress"])
def test_a_malformed_scheduler_address_is_a_parameter_error(address):
    """It was an internal ValueError (exit 1)."""
    from tolalloc.errors import ParameterError

    with pytest.raises(ParameterError) as info:
        DaskBackend(address)
    assert info.value.parameter == "scheduler" and address in str(info.value)


def test_a_server_that_is_no_scheduler_is_given_up_on(monkeypatch):
    """A port held by another kind of server: the client waited for ever (dask's own timeout
    does not cover the handshake); another answered garbage, read as a 3 EiB message."""
    import socket
    import threading
    import time

    from tolalloc.analysis import backends
    from tolalloc.errors import ParameterError

    held = []
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()

    def accept():  # accepts, then says nothing
        while True:
            try:
                held.append(server.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    monkeypatch.setattr(backends, "CONNECT_S", 2.0)
    address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
    t = time.perf_counter()
    with pytest.raises(ParameterError, match="no Dask scheduler answered within 2 s") as info:
        DaskBackend(address)
    assert info.value.parameter == "scheduler" and time.perf_counter() - t < 10
    server.close()
    for conn in held:
        conn.close()
