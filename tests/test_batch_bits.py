"""A machine's numbers do not depend on how many machines share its batch.

BLAS computes a one-row matrix product by another routine than a many-row one,
with its sums in another order; a machine alone in a block (the last block of a
run) then got other bits than the same machine in a larger block. Each test
computes machines in one batch and one by one and compares the bits.
"""

from __future__ import annotations

import numpy as np
import pytest

from tolalloc.analysis import calibration as C
from tolalloc.analysis.rare import proposal
from tolalloc.analysis.sampling import space_for
from tolalloc.study.calibration import Calibration

N = 40
#: Sub-batches of the 40 machines: alone, and a few together, anywhere in the batch.
SLICES = [slice(i, i + k) for k in (1, 2, 3, 7) for i in (0, 17, N - k)]


def test_rail_profile_coefficients_of_a_machine_alone_are_its_coefficients_in_a_batch(paper):
    space = space_for(paper)
    u = np.random.default_rng(4).random((N, space.dimension))
    batch = space.map(u).rail
    for rows in SLICES:
        part = space.map(u[rows]).rail
        for (kind, _, data), (_, _, one) in zip(batch.parts, part.parts, strict=True):
            if kind == "poly":  # the Legendre series' power coefficients
                np.testing.assert_array_equal(data[0][:, rows], one[0])


def test_a_machine_alone_has_its_image_errors_in_a_batch_on_the_profile_path(paper):
    space = space_for(paper)
    u = np.random.default_rng(4).random((N, space.dimension))
    machines = space.map(u)
    batch = paper.model.image_error(machines.errors, paper.field_mm, machines.rail)
    for rows in SLICES:
        part = space.map(u[rows])
        one = paper.model.image_error(part.errors, paper.field_mm, part.rail)
        for a, b in zip(batch, one, strict=True):
            np.testing.assert_array_equal(a[rows], b)


@pytest.mark.parametrize("model, degree", [("affine", 0), ("polynomial", 2), ("rigid", 0)])
def test_a_calibrated_residual_alone_is_its_residual_in_a_batch(paper, model, degree):
    grid = np.array([[x, y] for x in (-90.0, -30.0, 30.0, 90.0) for y in (-90.0, 0.0, 90.0)])
    fit = C.Correction(Calibration(model, degree, grid), paper.model, paper.field_mm)
    rng = np.random.default_rng(5)
    e_T = rng.normal(size=(2, N, len(grid))) * 1e-3
    e_F = rng.normal(size=(2, N, len(paper.field_mm))) * 1e-3
    batch = fit.residual(e_T, e_F)
    for rows in SLICES:
        np.testing.assert_array_equal(batch[:, rows], fit.residual(e_T[:, rows], e_F[:, rows]))


def test_an_importance_weight_alone_is_its_weight_in_a_batch(paper):
    q = proposal(paper)
    z = np.random.default_rng(6).normal(size=(N, q.shifts.shape[1]))
    batch = q.log_ratio(z)
    for rows in SLICES:
        np.testing.assert_array_equal(batch[rows], q.log_ratio(z[rows]))


def test_a_product_by_rows_does_not_depend_on_the_operands_layout():
    """einsum sums in the order of its operands' layout: a Fortran-ordered view (as a
    reshape of one target point's errors is in a block of many machines) got other bits."""
    from tolalloc.analysis.products import by_rows

    rng = np.random.default_rng(0)
    for r in (1, 3):  # one output column, as a one-parameter fit has, and several
        X, B = rng.normal(size=(50, 7)), rng.normal(size=(7, r))
        want = by_rows(X, B)
        np.testing.assert_array_equal(by_rows(np.asfortranarray(X), B), want)
        np.testing.assert_array_equal(by_rows(X, np.asfortranarray(B)), want)
    # One target value per direction, three unknowns: the reshape is a view.
    solve = np.linalg.lstsq(rng.normal(size=(2, 3)), np.eye(2), rcond=None)[0]
    apply = rng.normal(size=(5, 3))
    e = rng.normal(size=(2, 300, 1))

    def residual(e):
        return by_rows(by_rows(np.moveaxis(e, 0, 1).reshape(e.shape[1], 2), solve.T), apply.T)

    batch = residual(e)
    for rows in SLICES:
        np.testing.assert_array_equal(batch[rows], residual(e[:, rows]))
