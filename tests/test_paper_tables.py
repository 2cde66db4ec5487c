"""The first-order model against the paper: Tables 2 and 3 (closed forms with
D(y), eq. 18) at every field point, and the shares of Fig. 5."""

from __future__ import annotations

import re

import numpy as np
import pytest

import tolalloc

# Table 4
z12, z23, z34, z15, z56 = 140.0, 30.0, 0.0, 625.0, -70.0
L = -(z12 + z23 + z34 - z15 - z56)
f, k1 = 72.0, 8.64e-3


def table2(x, y):
    """d x_error / d source (Table 2); sources not listed are zero."""
    one = np.ones_like(x)
    t = {s: one for s in ("delta12x", "delta23x", "delta23sx", "delta34x")}
    t |= {"delta15x": -one, "delta56x": -one}
    t |= {"eps12y": (z23 + z34) * one, "eps23y": z34 * one, "eps23sy": z34 * one}
    t |= {"eps15y": (z15 - z12 - z23 - z34) * one, "eps56y": (z15 + z56 - z12 - z23 - z34) * one}
    t |= {s: -y for s in ("eps12z", "eps23z", "eps23sz", "eps34z")}
    t |= {"eps15z": y, "eps56z": y}
    return t


def table3(x, y):
    """d y_error / d source (Table 3), image-plane mm."""
    D = 1 + 3 * k1 * (y / (f - L)) ** 2
    a = f / (L - f)
    b = f / (L - f) ** 2
    t = {s: -D * a for s in ("delta12y", "delta23y", "delta23sy", "delta34y")}
    t |= {"delta15y": D * a, "delta56y": D * a}
    t |= {s: -D * b * y for s in ("delta12z", "delta23z", "delta23sz", "delta34z")}
    t |= {"delta15z": D * b * y, "delta56z": D * b * y}
    t |= {"eps23sz": -D * a * x, "eps34z": -D * a * x}
    t |= {"eps23sy": D * b * x * y, "eps34y": D * b * x * y}
    t |= {"eps12x": D * (a * (z23 + z34) - b * y**2)}
    t |= {"eps23x": D * (a * z34 - b * y**2), "eps23sx": D * (a * z34 - b * y**2)}
    t |= {"eps34x": -D * b * y**2}
    t |= {"eps15x": D * (b * y**2 + a * (z15 - z12 - z23 - z34))}
    t |= {"eps56x": D * (b * y**2 + f * L / (L - f))}
    return t


@pytest.mark.parametrize("direction, table", [(0, table2), (1, table3)])
def test_jacobian_matches_paper_tables(paper, direction, table):
    P = paper.field_mm
    J = paper.model.jacobian(P)[direction]
    expected = table(P[:, 0], P[:, 1])
    assert len(expected) == (17 if direction == 0 else 22)
    for i, name in enumerate(paper.sources):
        if name in expected:
            np.testing.assert_allclose(J[:, i], expected[name], rtol=1e-9, atol=1e-12, err_msg=name)
        else:
            np.testing.assert_allclose(J[:, i], 0.0, atol=1e-12, err_msg=name)


def test_tables_hold_off_the_grid(paper):
    """Random points over the whole 300 x 300 mm object, not just the grid."""
    P = np.random.default_rng(7).uniform(-150, 150, size=(200, 2))
    J = paper.model.jacobian(P)
    for direction, table in ((0, table2), (1, table3)):
        expected = table(P[:, 0], P[:, 1])
        for i, name in enumerate(paper.sources):
            want = expected.get(name, np.zeros(len(P)))
            np.testing.assert_allclose(J[direction][:, i], want, rtol=1e-9, atol=1e-12)


FIG5 = {("x", "eps15y"): 31.0, ("x", "eps56y"): 26.2, ("y", "eps15x"): 37.6, ("y", "eps56x"): 32.2}


@pytest.fixture
def key_points(paper_text, write_study):
    """The paper study on the paper's own 11 x 11 key-point grid, 20 mm apart.

    The bundled study scans 12 columns (its lead error's period would alias
    the paper's); Fig. 5 is computed on the paper's grid.
    """
    field = re.search(r"\[field\].*?\n(?=\[)", paper_text, flags=re.S).group(0)
    grid = "[field]\nx_mm = [-100.0, 100.0]\ny_mm = [-100.0, 100.0]\nnx = 11\nny = 11\n\n"
    study = tolalloc.load_study(write_study(paper_text.replace(field, grid)))
    assert len(study.field_mm) == 121
    return study


@pytest.mark.parametrize("grid", ["key_points", "paper"])
def test_fig5_shares(grid, request):
    """On the paper's grid, and on the bundled field: the same corners, the same maxima."""
    df = tolalloc.sensitivity_table(request.getfixturevalue(grid)).set_index(["direction", "name"])
    for key, pct in FIG5.items():
        assert abs(df.loc[key, "share_pct"] - pct) < 0.1 / 2 + 1e-9, key
    # Fig. 5: the six x-direction linear sources share equally.
    lin_x = df.loc["x"].query("kind == 'linear' and max_abs > 0")
    assert len(lin_x) == 6
    np.testing.assert_allclose(lin_x.share_pct, 100 / 6)


def test_fig5_needs_the_key_point_region(paper, write_study, paper_text):
    """Over the whole 300 x 300 mm object the shares differ (the notes' caveat)."""
    text = paper_text.replace("x_mm = [-100.0, 100.0]", "x_mm = [-150.0, 150.0]").replace(
        "y_mm = [-100.0, 100.0]", "y_mm = [-150.0, 150.0]"
    )
    whole = tolalloc.load_study(write_study(text))
    share = tolalloc.sensitivity_table(whole).set_index(["direction", "name"]).share_pct
    assert abs(share[("x", "eps15y")] - 31.0) > 1.0


def test_pixels_per_drawing_unit(paper):
    df = tolalloc.sensitivity_table(paper).set_index(["direction", "name"])
    arcsec = np.pi / 648000
    assert df.loc[("x", "eps15y"), "max_abs_px"] == pytest.approx(455 * arcsec / 0.0304, rel=1e-12)
    y_px = 1e-3 * f / (L - f) / 0.007
    assert df.loc[("y", "delta12y"), "max_abs_px"] == pytest.approx(
        y_px * (1 + 3 * k1 * (100 / (f - L)) ** 2), rel=1e-12
    )
