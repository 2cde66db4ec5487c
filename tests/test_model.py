"""The exact model against independent computations; the Jacobian against the
exact model; exact versus first order as errors shrink."""

from __future__ import annotations

import numpy as np
import pytest
import reference

from tolalloc.model.camera import LineScanCamera
from tolalloc.model.chain import Chain, Joint
from tolalloc.model.error_model import ErrorModel

CAMERA = LineScanCamera(72.0, 8.64e-3, 0.007, 0.0304)

# The camera rides the rail over a fixed object; offsets in x and y as well as z.
CAMERA_RIDES = {
    "object": [("1a", (0.0, 0.0, 100.0), False), ("ab", (20.0, -10.0, 5.0), False)],
    "camera": [
        ("1c", (0.0, 0.0, 400.0), False),
        ("cs", (0.0, 5.0, 0.0), True),
        ("c6", (3.0, 0.0, -50.0), False),
    ],
}
# More bodies on the object side, object rides the rail, offsets off-axis.
LONG_OBJECT = {
    "object": [
        ("12", (1.0, 2.0, 140.0), False),
        ("23", (0.0, -3.0, 30.0), False),
        ("23s", (0.0, 0.0, 0.0), True),
        ("34", (5.0, 0.0, 12.0), False),
        ("45", (0.0, 4.0, 8.0), False),
    ],
    "camera": [("16", (-2.0, 1.0, 600.0), False), ("67", (0.0, 0.0, -60.0), False)],
}


def as_chain(spec):
    def joints(branch):
        return tuple(
            Joint(n, o, prismatic=p, travel_mm=(-500.0, 500.0) if p else None) for n, o, p in branch
        )

    return Chain(object=joints(spec["object"]), camera=joints(spec["camera"]))


def _errors_along_rail(static, rail, cols, i):
    """Machine ``i``'s error vector at rail position ``q``: its static errors with the
    rail's six, as ``rail`` gives them there, added at ``cols`` (for the reference)."""
    n = len(static)

    def errors_at(q):
        e = static[i].copy()
        e[cols] += [np.broadcast_to(c, (n, 1))[i, 0] for c in rail(np.full((n, 1), q))]
        return e

    return errors_at


def random_errors(rng, n, S, linear=0.05, angular=1e-3):
    scale = np.tile([linear] * 3 + [angular] * 3, S // 6)
    return rng.uniform(-1, 1, size=(n, S)) * scale


POINTS = np.array([[0.0, 0.0], [80.0, -60.0], [-100.0, 100.0], [37.0, 12.5]])


@pytest.mark.parametrize("spec", [CAMERA_RIDES, LONG_OBJECT], ids=["camera_rides", "long_object"])
def test_exact_model_matches_reference(spec):
    model = ErrorModel(as_chain(spec), CAMERA)
    E = random_errors(np.random.default_rng(1), 5, len(model.sources))
    ex, ey = model.image_error(E, POINTS)
    for i in range(len(E)):
        for j, p in enumerate(POINTS):
            rx, ry = reference.image_error(spec, (72.0, 8.64e-3), E[i], p)
            assert ex[i, j] == pytest.approx(rx, abs=1e-10)
            assert ey[i, j] == pytest.approx(ry, abs=1e-10)


@pytest.mark.parametrize("spec", [CAMERA_RIDES, LONG_OBJECT], ids=["camera_rides", "long_object"])
def test_jacobian_matches_reference_differences(spec):
    model = ErrorModel(as_chain(spec), CAMERA)
    J = model.jacobian(POINTS)
    S, h = len(model.sources), 1e-6
    for s in range(S):
        e = np.zeros(S)
        e[s] = h
        for j, p in enumerate(POINTS):
            plus = reference.image_error(spec, (72.0, 8.64e-3), e, p)
            minus = reference.image_error(spec, (72.0, 8.64e-3), -e, p)
            fd = (np.array(plus) - np.array(minus)) / (2 * h)
            np.testing.assert_allclose(J[:, j, s], fd, atol=2e-7, err_msg=model.sources[s])


def test_jacobian_matches_central_differences_of_exact_model(paper):
    model, P = paper.model, paper.field_mm
    J = model.jacobian(P)
    S, h = len(model.sources), 1e-6
    E = np.zeros((2 * S, S))
    E[np.arange(S), np.arange(S)] = h
    E[S + np.arange(S), np.arange(S)] = -h
    ex, ey = model.image_error(E, P)
    fd = np.stack([(ex[:S] - ex[S:]).T, (ey[:S] - ey[S:]).T]) / (2 * h)
    # Central differences are exact for the affine parts; the rest has O(h^2)
    # truncation and O(eps/h) rounding, both far below 1e-7 here.
    np.testing.assert_allclose(J, fd, atol=1e-7 * np.abs(J).max())


@pytest.mark.parametrize("spec", [None, CAMERA_RIDES], ids=["paper", "camera_rides"])
def test_exact_minus_first_order_shrinks_quadratically(paper, spec):
    model = paper.model if spec is None else ErrorModel(as_chain(spec), CAMERA)
    P = paper.field_mm
    J = model.jacobian(P)
    direction = random_errors(np.random.default_rng(3), 1, len(model.sources), 0.02, 2e-4)[0]
    hs = np.array([1.0, 0.3, 0.1, 0.03])
    residual = []
    for h in hs:
        ex, ey = model.image_error(h * direction[None], P)
        lin = J @ (h * direction)
        residual.append(max(np.abs(ex[0] - lin[0]).max(), np.abs(ey[0] - lin[1]).max()))
    slope = np.polyfit(np.log(hs), np.log(residual), 1)[0]
    assert slope == pytest.approx(2.0, abs=0.05)
    assert residual[0] > 0


def test_zero_error_gives_zero_image_error(paper):
    ex, ey = paper.model.image_error(np.zeros((3, 36)), paper.field_mm)
    assert ex.shape == ey.shape == (3, 12 * 11)
    assert np.abs(ex).max() < 1e-12 and np.abs(ey).max() < 1e-15


def test_batch_equals_one_at_a_time(paper):
    E = random_errors(np.random.default_rng(5), 7, 36)
    ex, ey = paper.model.image_error(E, paper.field_mm)
    for i in range(len(E)):
        one = paper.model.image_error(E[i : i + 1], paper.field_mm)
        np.testing.assert_array_equal(one[0][0], ex[i])
        np.testing.assert_array_equal(one[1][0], ey[i])


def test_single_linear_source_is_exact(paper):
    """A pure x shift of the rail moves the image by exactly that much in x."""
    e = np.zeros((1, 36))
    e[0, paper.sources.index("delta23sx")] = 0.123
    ex, ey = paper.model.image_error(e, paper.field_mm)
    np.testing.assert_allclose(ex, 0.123, rtol=1e-12)
    np.testing.assert_allclose(ey, 0.0, atol=1e-15)


def test_rail_profile_on_a_camera_that_rides_the_rail():
    """Varying rail errors in the camera branch, against the brentq reference."""
    from tolalloc.model.profiles import RailProfiles

    model = ErrorModel(as_chain(CAMERA_RIDES), CAMERA)
    rng = np.random.default_rng(8)
    n, S = 2, len(model.sources)
    static = random_errors(rng, n, S)
    cols = model._rail_columns
    static[:, cols] = 0.0
    rail = RailProfiles(n, (-500.0, 500.0))
    rail.add_polynomial(1, rng.normal(size=(4, n)) * 0.01)  # delta y straightness, mm
    rail.add_periodic(4, np.full(n, 2e-4), rng.uniform(0, 6, n), 37.0)  # pitch, rad
    rail.add_constant(5, np.full(n, 1e-4))
    ex, ey = model.image_error(static, POINTS, rail)
    for i in range(n):
        errors_at = _errors_along_rail(static, rail, cols, i)

        for j, p in enumerate(POINTS):
            rx, ry = reference.image_error(CAMERA_RIDES, (72.0, 8.64e-3), errors_at, p, S)
            assert ex[i, j] == pytest.approx(rx, abs=1e-11)
            assert ey[i, j] == pytest.approx(ry, abs=1e-11)


@pytest.mark.parametrize("spec", [None, CAMERA_RIDES], ids=["paper", "camera_rides"])
def test_profile_kernel_matches_the_numpy_path(paper, spec):
    """RailProfiles take the numba kernel; any other callable takes numpy. Same numbers."""
    from tolalloc.model.profiles import RailProfiles

    model = paper.model if spec is None else ErrorModel(as_chain(spec), CAMERA)
    rng = np.random.default_rng(11)
    n, S = 50, len(model.sources)
    static = random_errors(rng, n, S, 0.02, 2e-4)
    rail = RailProfiles(n, (-500.0, 500.0))
    rail.add_polynomial(2, rng.normal(size=(4, n)) * 0.003)
    rail.add_periodic(0, np.full(n, 0.004), rng.uniform(0, 6, n), 10.0)
    rail.add_table(4, [-500.0, 0.0, 500.0], [1e-5, -2e-5, 3e-5])
    rail.add_constant(3, rng.normal(size=n) * 1e-5)
    kernel = model.image_error(static, paper.field_mm, rail)
    numpy = model.image_error(static, paper.field_mm, lambda q, extra=None: rail(q, extra))
    for a, b in zip(kernel, numpy, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_small_angle_series_are_the_library_functions_to_rounding():
    """Within their ranges the kernel's series give np.sin / np.cos to 1 ulp."""
    from tolalloc.model import kernels

    for fn, limit in (
        (kernels._sincos_small, kernels.SMALL_ANGLE),
        (kernels._sincos_mid, kernels.MID_ANGLE),
    ):
        x = np.concatenate([np.linspace(-limit, limit, 2001), np.geomspace(1e-12, limit, 200)])
        got = np.array([fn(v) for v in x])
        np.testing.assert_array_max_ulp(got[:, 0], np.sin(x), maxulp=1)
        np.testing.assert_array_max_ulp(got[:, 1], np.cos(x), maxulp=1)


def steep_rail(model, rng, n, period, angle):
    """Static errors and a rail whose phase offsets and angles leave the series' ranges."""
    from tolalloc.model.profiles import RailProfiles

    static = random_errors(rng, n, len(model.sources), 0.5, 2e-3)
    rail = RailProfiles(n, (-500.0, 500.0))
    rail.add_periodic(0, np.full(n, 0.004), rng.uniform(0, 6, n), period)
    rail.add_polynomial(4, rng.normal(size=(3, n)) * angle)
    rail.add_polynomial(5, rng.normal(size=(6, n)) * 1e-4)  # two Horner chunks
    rail.add_constant(3, np.full(n, angle))
    return static, rail


@pytest.mark.parametrize("spec", [None, CAMERA_RIDES], ids=["paper", "camera_rides"])
def test_profile_kernel_outside_the_series_ranges(paper, spec, monkeypatch):
    """Large crossing shifts and rail angles take the library functions: same numbers as numpy.

    A 1 mm lead error is steep enough that numpy's four steps stop 1e-12 short;
    given eight it converges, as the kernel does on its own.
    """
    from tolalloc.model import error_model, kernels

    monkeypatch.setattr(error_model, "NEWTON_STEPS", 8)
    model = paper.model if spec is None else ErrorModel(as_chain(spec), CAMERA)
    static, rail = steep_rail(model, np.random.default_rng(12), 30, 1.0, 3 * kernels.SMALL_ANGLE)
    kernel = model.image_error(static, paper.field_mm, rail)
    numpy = model.image_error(static, paper.field_mm, lambda q, extra=None: rail(q, extra))
    for a, b in zip(kernel, numpy, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)


def test_profile_kernel_beyond_the_travel(paper):
    """Crossings beyond the series' bounds stop on the step alone: numpy's numbers still."""
    from tolalloc.model.profiles import RailProfiles

    rng = np.random.default_rng(14)
    n = 20
    static = random_errors(rng, n, len(paper.sources), 0.02, 2e-4)
    rail = RailProfiles(n, (-40.0, 40.0))  # the field reaches |x| = 100 mm: |s| up to 2.5
    rail.add_polynomial(1, rng.normal(size=(4, n)) * 1e-3)
    rail.add_polynomial(4, rng.normal(size=(3, n)) * 2e-5)
    rail.add_periodic(0, np.full(n, 0.004), rng.uniform(0, 6, n), 10.0)
    kernel = paper.model.image_error(static, paper.field_mm, rail)
    numpy = paper.model.image_error(static, paper.field_mm, lambda q, extra=None: rail(q, extra))
    for a, b in zip(kernel, numpy, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def _steep_series_machines():
    """Three machines of LONG_OBJECT with delta x = a s^3 over an 80 mm travel: tens of mm
    at the outer points, slopes over 0.5 there, where the earlier kernel took the nominal
    slope and had not converged. Returns the model, static errors, rail and the rng."""
    from tolalloc.model.profiles import RailProfiles

    model = ErrorModel(as_chain(LONG_OBJECT), CAMERA)
    rng = np.random.default_rng(15)
    n, S, cols = 3, len(model.sources), model._rail_columns
    static = random_errors(rng, n, S, 0.02, 2e-4)
    static[:, cols] = 0.0
    rail = RailProfiles(n, (-40.0, 40.0))
    a = np.array([3.0, 2.0, -0.3])
    rail.add_polynomial(0, np.array([0.0 * a, 0.6 * a, 0.0 * a, 0.4 * a]))  # (3 P1 + 2 P3) / 5
    return model, static, rail, rng


def test_profile_kernel_on_a_steep_series_far_beyond_its_travel():
    """A slope far from the nominal one: Newton's exact derivative still converges (brentq)."""
    model, static, rail, _ = _steep_series_machines()
    n, S, cols = len(static), len(model.sources), model._rail_columns
    ex, ey = model.image_error(static, POINTS, rail)
    for i in range(n):

        def errors_at(q, i=i):
            # Held beyond +-150 mm (the crossings lie within): brentq's bracket is +-1000.
            q = np.clip(q, -150.0, 150.0)
            e = static[i].copy()
            e[cols] += [np.broadcast_to(c, (n, 1))[i, 0] for c in rail(np.full((n, 1), q))]
            return e

        for j, p in enumerate(POINTS):
            rx, ry = reference.image_error(LONG_OBJECT, (72.0, 8.64e-3), errors_at, p, S)
            assert ex[i, j] == pytest.approx(rx, abs=1e-11)
            assert ey[i, j] == pytest.approx(ry, abs=1e-11)


def test_profile_kernel_bits_do_not_depend_on_threads_or_batch(paper):
    """Each point stops on its own: one machine at a time, or in threads, the same bits."""
    import numba

    from tolalloc.analysis.sampling import space_for

    space = space_for(paper)
    machines = space.map(np.random.default_rng(2).random((300, space.dimension)))
    whole = paper.model.image_error(machines.errors, paper.field_mm, machines.rail)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        serial = paper.model.image_error(machines.errors, paper.field_mm, machines.rail)
    finally:
        numba.set_num_threads(before)
    some = space.map(np.random.default_rng(2).random((300, space.dimension))[:7])
    first = paper.model.image_error(some.errors, paper.field_mm, some.rail)
    for a, b, c in zip(whole, serial, first, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a[:7], c)


def test_profile_kernel_bits_do_not_depend_on_the_other_points(paper):
    """A point's crossing stops on its own tolerance: any subset of the field, the same bits."""
    from tolalloc.analysis.sampling import space_for

    space = space_for(paper)
    machines = space.map(np.random.default_rng(3).random((40, space.dimension)))
    P = paper.field_mm
    whole = paper.model.image_error(machines.errors, P, machines.rail)
    order = np.random.default_rng(4).permutation(len(P))
    for part in (order[:1], order[1:17], order[17:]):
        some = paper.model.image_error(machines.errors, P[part], machines.rail)
        for a, b in zip(whole, some, strict=True):
            np.testing.assert_array_equal(a[:, part], b)


def test_kernel_interpolation_is_numpy_interp_to_the_bit():
    """The kernel's table lookup against np.interp: inside, at every knot, beyond both ends."""
    from tolalloc.model import kernels

    rng = np.random.default_rng(13)
    xp = np.sort(rng.uniform(-3.0, 7.0, 9))
    fp = rng.normal(size=9) / 3.0
    x = np.concatenate([rng.uniform(-5.0, 9.0, 500), xp, np.nextafter(xp, np.inf)])
    got = np.array([kernels._interp(v, xp, fp) for v in x])
    np.testing.assert_array_equal(got, np.interp(x, xp, fp))


def test_the_table_lookup_keeps_numpys_bits_under_the_kernels_fused_multiply_add():
    """The profile kernel compiles with ``fastmath={"contract"}``, which numba hands on to
    the helpers it calls; the lookup opts out, or a fused ``slope * dx + f`` rounds once."""
    import numba

    from tolalloc.model import kernels

    @numba.njit(fastmath={"contract"})
    def lookup(x, xp, fp):  # called as the kernel calls it
        out = np.empty_like(x)
        for j in range(x.shape[0]):
            out[j] = kernels._interp_slope(x[j], xp, fp)[0]
        return out

    rng = np.random.default_rng(17)
    xp = np.sort(rng.uniform(-3.0, 7.0, 9))
    fp = rng.normal(size=9) / 3.0
    x = np.concatenate([rng.uniform(-5.0, 9.0, 2000), xp, np.nextafter(xp, np.inf)])
    np.testing.assert_array_equal(lookup(x, xp, fp), np.interp(x, xp, fp))


def test_the_profile_path_refuses_errors_that_do_not_fit_its_rail(paper):
    """The kernel reads rows and columns unchecked: the model checks the shapes first."""
    from tolalloc.analysis.sampling import space_for

    space = space_for(paper)
    machines = space.map(np.random.default_rng(5).random((5, space.dimension)))
    P = paper.field_mm
    for bad in (machines.errors[:, :-1], machines.errors[:4], machines.errors[:, :, None]):
        with pytest.raises(ValueError, match=r"errors must be \(5, 36\)|shape \(n, 36\)"):
            paper.model.image_error(bad, P, machines.rail)


def test_the_profile_path_takes_one_machine_as_a_vector_and_any_count_in_threads(paper):
    """One machine's errors as a 1-D vector, and 100 machines (between one and two threads'
    worth) split over two threads: the numbers of each machine computed alone."""
    import numba

    from tolalloc.analysis.sampling import space_for

    space = space_for(paper)
    u = np.random.default_rng(8).random((100, space.dimension))
    machines = space.map(u)
    P = paper.field_mm
    one = space.map(u[:1])
    vector = paper.model.image_error(one.errors[0], P, one.rail)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        both = paper.model.image_error(machines.errors, P, machines.rail)
    finally:
        numba.set_num_threads(before)
    for i in (0, 37, 63, 64, 99):
        alone = space.map(u[i : i + 1])
        single = paper.model.image_error(alone.errors, P, alone.rail)
        for a, b in zip(both, single, strict=True):
            np.testing.assert_array_equal(a[i : i + 1], b)
    for a, b in zip(vector, paper.model.image_error(one.errors, P, one.rail), strict=True):
        np.testing.assert_array_equal(a, b)


def test_every_helper_the_kernels_call_sets_what_numba_would_hand_down():
    """numba compiles a helper that leaves ``fastmath`` or ``error_model`` unset with its
    first caller's, and serves that version to every later caller (from the cache too):
    each helper compiled on its own sets both. Inlined helpers compile as their caller."""
    import numba

    from tolalloc.model import kernels

    entries = {"image_error", "profile_image_error", "series_and_curvature"}  # from Python
    helpers = {
        name: obj.targetoptions
        for name, obj in vars(kernels).items()
        if isinstance(obj, numba.core.registry.CPUDispatcher) and name not in entries
    }
    compiled_alone = [n for n, o in helpers.items() if o.get("inline", "never") != "always"]
    assert {"_split", "_joint", "_profile_machine", "_interp_slope"} <= set(compiled_alone)
    for name in compiled_alone:
        assert {"fastmath", "error_model"} <= set(helpers[name]), name


_COMPILE_ORDER = """
import sys
import numpy as np
from tolalloc.analysis.sampling import space_for
from tolalloc.study.loader import load_study
study = load_study(sys.argv[1])
space = space_for(study)
machines = space.map(np.random.default_rng(5).random((64, space.dimension)))
if sys.argv[2] == "closed form first":
    study.model.image_error(machines.errors[:3], study.field_mm)
x, y = study.model.image_error(machines.errors, study.field_mm, machines.rail)
np.save(sys.argv[3], np.stack([x, y]))
"""


def test_the_profile_paths_bits_do_not_depend_on_which_kernel_compiled_first(tmp_path):
    """In a fresh numba cache, the closed form compiled before the profile path or not:
    the same bits (they differed by 3e-14 mm when the chain's helpers inherited the
    profile kernel's fused multiply-add only if it compiled them first)."""
    import os
    import subprocess
    import sys

    from conftest import PAPER

    script = tmp_path / "order.py"
    script.write_text(_COMPILE_ORDER)
    results = []
    for k, order in enumerate(("profile path first", "closed form first")):
        env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / f"cache{k}"))
        out = tmp_path / f"{k}.npy"
        subprocess.run(
            [sys.executable, str(script), str(PAPER), order, str(out)], env=env, check=True
        )
        results.append(np.load(out))
    np.testing.assert_array_equal(results[0], results[1])


def _profile_in_child(model, errors, points, rail, queue):
    queue.put(model.image_error(errors, points, rail))


def test_the_profile_paths_kept_threads_are_made_anew_in_a_forked_child(paper):
    """The profile path keeps its helper threads for the process; a forked child has the
    parent's pool object but none of its threads, and must start its own (it hung)."""
    import multiprocessing

    import numba

    from tolalloc.analysis.sampling import space_for
    from tolalloc.model import error_model

    space = space_for(paper)
    machines = space.map(np.random.default_rng(9).random((300, space.dimension)))
    P = paper.field_mm
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        parent = paper.model.image_error(machines.errors, P, machines.rail)
        if numba.get_num_threads() < 2:
            pytest.skip("one thread: the profile path keeps no helper threads")
        assert error_model._POOL, "the parent kept no helper threads"
        ctx = multiprocessing.get_context("fork")
        queue = ctx.Queue()
        child = ctx.Process(
            target=_profile_in_child, args=(paper.model, machines.errors, P, machines.rail, queue)
        )
        child.start()
        try:
            got = queue.get(timeout=60)
        finally:
            child.join(30)
            if child.is_alive():
                child.kill()
    finally:
        numba.set_num_threads(before)
    assert child.exitcode == 0
    for a, b in zip(parent, got, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("spec", [LONG_OBJECT, CAMERA_RIDES], ids=["lead_error", "camera_pitch"])
def test_profile_kernel_on_a_rail_that_nearly_stops_the_scan(spec):
    """A profile that flattens camera x along the rail to a tenth of its nominal slope (still
    monotone: one crossing) converges to the crossing, not to where the passes ran out.

    The nominal slope's step converges only by the factor (1 - slope) a pass there: the
    kernel once returned errors of 0.02-0.04 mm (about 1 px) for a lead error of A k = 0.9.
    """
    from tolalloc.model.profiles import RailProfiles

    model = ErrorModel(as_chain(spec), CAMERA)
    rng = np.random.default_rng(21)
    n, S, cols = 12, len(model.sources), model._rail_columns
    static = random_errors(rng, n, S, 0.01, 1e-4)
    static[:, cols] = 0.0
    rail = RailProfiles(n, (-500.0, 500.0))
    k = 2.0 * np.pi / 2.0  # a 2 mm period
    steep = np.linspace(0.80, 0.97, n)  # the profile's slope over the nominal one, at its steepest
    if spec is LONG_OBJECT:  # delta x = A sin(k q + phase), slope A k
        rail.add_periodic(0, steep / k, rng.uniform(0, 2 * np.pi, n), 2.0)
    else:  # pitch B sin(k q + phase) over the lever from the rail to the object plane
        lever = 400.0 - 105.0  # the rail's frame (z = 400 mm) over the object plane (105)
        rail.add_periodic(4, steep / (k * lever), rng.uniform(0, 2 * np.pi, n), 2.0)
    ex, ey = model.image_error(static, POINTS, rail)
    for j in range(len(POINTS)):  # the bracketed passes too: a point's bits are its own
        alone = model.image_error(static, POINTS[j : j + 1], rail)
        np.testing.assert_array_equal(alone[0][:, 0], ex[:, j])
        np.testing.assert_array_equal(alone[1][:, 0], ey[:, j])
    worst = 0.0
    for i in range(n):
        errors_at = _errors_along_rail(static, rail, cols, i)

        for j, p in enumerate(POINTS):
            q = reference.crossing(spec, errors_at, p)
            qs = q + np.linspace(-3.0, 3.0, 601)  # one crossing: camera x monotone around it
            x = [reference.object_point_in_camera(spec, errors_at, p, s)[0] for s in qs]
            assert np.all(np.diff(x) > 0) or np.all(np.diff(x) < 0)
            rx, ry = reference.image_error(spec, (72.0, 8.64e-3), errors_at, p, S)
            worst = max(worst, abs(ex[i, j] - rx), abs(ey[i, j] - ry))
    assert worst < 1e-11


def test_profile_kernel_breaks_a_newton_cycle(paper):
    """A monotone rail table on which Newton's method from the profile-free crossing
    bounces between two rail positions forever: the bracketed passes halve it instead.

    Only the lead error, a table: camera x of the point x = 1 mm is ``g(q) = 1 + q +
    delta(q)``, here piecewise linear with slope 1/2 beyond |q| = 1/2 and 3/2 between,
    ``g(-1) = -1``, ``g(1) = 1``: each end's step lands on the other. Its crossing is q = 0,
    so the image x error is -1 mm (closed form), where plain Newton ends 1 mm off.
    """
    from tolalloc.model.profiles import RailProfiles

    def g(q):  # the camera x wanted, continuous and increasing
        return np.where(q <= -0.5, 0.5 * q - 0.5, np.where(q < 0.5, 1.5 * q, 0.5 * q + 0.5))

    xp = np.array([-150.0, -0.5, 0.5, 150.0])
    rail = RailProfiles(1, paper.chain.rail_joint.travel_mm)
    rail.add_table(0, xp, g(xp) - xp - 1.0)  # delta x = g(q) - q - x
    ex, ey = paper.model.image_error(np.zeros((1, len(paper.sources))), [[1.0, 0.0]], rail)
    assert ex[0, 0] == pytest.approx(-1.0, abs=1e-12)  # image x = -q = 0 where x = 1
    assert ey[0, 0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("shape", [(2, 35), (3, 37), (3, 1), (2, 36, 1)])
def test_the_model_refuses_error_vectors_of_another_width(paper, shape):
    """A (2, 35) array was read on: machine 0 got machine 1's first value as its last
    source (1 mm of x error for a machine without error)."""
    from tolalloc.errors import ParameterError

    for call in (paper.model.image_error, paper.model.image_error_array):
        with pytest.raises(ParameterError, match=r"shape \(n, 36\)") as info:
            call(np.zeros(shape), paper.field_mm)
        assert info.value.parameter == "errors"


def test_the_model_refuses_points_of_another_shape(paper):
    from tolalloc.errors import ParameterError

    for call in (
        lambda P: paper.model.image_error(np.zeros((1, 36)), P),
        paper.model.jacobian,
    ):
        with pytest.raises(ParameterError, match=r"shape \(m, 2\)"):
            call(np.zeros((4, 3)))
    one = paper.model.image_error(np.zeros(36), [10.0, 20.0])  # one machine, one point
    assert one[0].shape == (1, 1) and one[0][0, 0] == 0.0


def _one_exact_pass(model, static, points, rail):
    """The profile kernel's output after one exact pass (NaN where a point is unsolved),
    and after as many as it needs."""
    from tolalloc.model import kernels

    errors = np.ascontiguousarray(static, dtype=float)
    x_ideal, y_ideal = model._ideal_image(points)
    frames, imaging = model._kernel_inputs(points, x_ideal[0], y_ideal[0])
    n, m = errors.shape[0], len(points)
    outs = []
    for passes in (1, kernels.FAST_PASSES):
        out = np.empty((2, n, m))
        unsolved = np.zeros(n, dtype=np.bool_)
        packed = rail.packed()
        camera = kernels.riding_camera(frames)
        kernels.profile_image_error(
            errors, frames, imaging, packed, passes, 0, n, *out, unsolved, None, camera
        )
        outs.append(out)
    return outs


@pytest.mark.parametrize("spec", [None, CAMERA_RIDES], ids=["paper", "camera_rides"])
def test_the_first_order_step_leaves_one_exact_pass(paper, spec):
    """The kernel's first step (a first-order model of the rail) lands close enough that
    the first exact Newton pass solves every point of a lead error, straightness and a
    pitch of the paper's sizes (two exact passes without it): the same bits as a run
    allowed eight passes. The step decides nothing itself; this is what makes it pay."""
    from tolalloc.model.profiles import RailProfiles

    model = paper.model if spec is None else ErrorModel(as_chain(spec), CAMERA)
    rng = np.random.default_rng(12)
    n, S = 200, len(model.sources)
    static = random_errors(rng, n, S, 0.02, 1e-4)
    rail = RailProfiles(n, (-500.0, 500.0))
    rail.add_periodic(0, rng.uniform(-5e-3, 5e-3, n), rng.uniform(0, 6, n), 10.0)
    rail.add_polynomial(1, rng.normal(size=(4, n)) * 1e-3)
    rail.add_polynomial(4, rng.normal(size=(3, n)) * 2e-5)
    rail.add_periodic(5, np.full(n, 1e-5), rng.uniform(0, 6, n), 37.0)
    one, many = _one_exact_pass(model, static, paper.field_mm, rail)
    assert not np.isnan(one).any()
    np.testing.assert_array_equal(one, many)


def test_a_steep_series_is_solved_by_the_vectorised_passes():
    """delta x = a s^3 with slopes over 0.5 at the outer points (see the brentq test
    above): Newton's method with the series' exact derivative converges quadratically,
    so every point is solved within the vectorised passes, none left for the bracketed
    ones (a derivative off by the travel's scale converged by a few per cent a pass)."""
    model, static, rail, rng = _steep_series_machines()
    rail.add_polynomial(4, rng.normal(size=(3, len(static))) * 1e-3)  # and a pitch, degree 2
    _, many = _one_exact_pass(model, static, POINTS, rail)
    assert not np.isnan(many).any()
