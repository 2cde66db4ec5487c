"""The paper's validation experiment (eq. 19) on synthetic measurements."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tolalloc.analysis.validation import read_measurements, validate

DEGREES = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * 3600  # arcsec, as in sec. 4.2


def synthetic(study, rng, noise_px=0.05, repeats=3, wrong=None):
    """Images of key points with one source set to each value, from the exact model."""
    rows = []
    plan = [
        ("eps15y", "x", [(0.0, y) for y in (-100, -50, 0, 50, 100)]),
        ("eps56x", "y", [(x, 0.0) for x in (-100, -50, 0, 50, 100)]),
    ]
    for source, direction, points in plan:
        i = study.sources.index(source)
        E = np.zeros((len(DEGREES), len(study.sources)))
        E[:, i] = DEGREES * study.scale[i]
        xi, yi = study.model.image(E, np.array(points))
        pixels = {"x": xi / study.camera.scan_pitch_mm, "y": yi / study.camera.pixel_pitch_mm}[
            direction
        ]
        for j, p in enumerate(points):
            gain = 1.1 if wrong == (source, p) else 1.0
            for _ in range(repeats):
                for k, value in enumerate(DEGREES):
                    px = pixels[k, j] * gain + 500.0 + rng.normal(0, noise_px)
                    rows.append(
                        {
                            "source": source,
                            "value": value,
                            "x_mm": p[0],
                            "y_mm": p[1],
                            f"{direction}_px": px,
                        }
                    )
    return pd.DataFrame(rows), plan


def test_known_slopes_are_recovered_within_their_standard_error(paper):
    rng = np.random.default_rng(4)
    df, plan = synthetic(paper, rng)
    result = validate(paper, df)
    noiseless, _ = synthetic(paper, rng, noise_px=0.0)
    truth = validate(paper, noiseless)
    assert len(result) == 10
    z = (result.measured - truth.measured) / result.measured_se
    assert np.all(np.abs(z) < 4), z
    assert (result.measured_se > 0).all()
    # The model's first-order sensitivities hold at +-1 degree to well within the paper's 2.38 %.
    assert result.deviation_pct.abs().max() < 1.0
    assert not result.flagged.any()
    # Predicted values are Table 2 and 3's: eps15y in x is z15 - z12 - z23 - z34 = 455 mm/rad.
    assert result.query("source == 'eps15y'").predicted.to_numpy() == pytest.approx(455.0)


def test_a_wrong_measurement_is_flagged(paper):
    df, _ = synthetic(paper, np.random.default_rng(5), wrong=("eps56x", (50.0, 0.0)))
    result = validate(paper, df)
    flagged = result[result.flagged]
    assert len(flagged) == 1
    assert flagged.iloc[0][["source", "x_mm"]].tolist() == ["eps56x", 50.0]
    assert flagged.iloc[0].deviation_pct == pytest.approx(10.0, abs=1.0)


def test_validate_command(cli, paper, tmp_path):
    df, _ = synthetic(paper, np.random.default_rng(6))
    path = tmp_path / "m.csv"
    df.to_csv(path, index=False)
    result = cli("validate", paper.path, "--measurements", path, "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["worst_deviation_pct"] < 1.0 and len(out["sensitivities"]) == 10
    text = cli("validate", paper.path, "--measurements", path)
    assert text.exit_code == 0 and "worst deviation" in text.output


@pytest.mark.parametrize(
    "csv, message",
    [
        ("source,value,x_mm,y_mm,x_px\neps99y,1,0,0,3\n", "unknown source"),
        ("source,value,x_mm,y_mm,x_px\neps15y,1,0,0,3\neps15y,1,0,0,4\n", "single value"),
        ("source,value,x_mm,x_px\neps15y,1,0,3\n", "y_mm"),
        ("source,value,x_mm,y_mm\neps15y,1,0,0\n", "x_px"),
        ("source,value,x_mm,y_mm,x_px\neps15y,abc,0,0,3\n", "row 1"),
        ("source,value,x_mm,y_mm,x_px,z_px\neps15y,1,0,0,3,4\n", "z_px"),
    ],
)
def test_bad_measurements(cli, paper, tmp_path, csv, message):
    path = tmp_path / "m.csv"
    path.write_text(csv)
    result = cli("validate", paper.path, "--measurements", path)
    assert result.exit_code == 2, result.output
    assert (
        message in result.output and "m.csv" in result.output and "Traceback" not in result.output
    )


def test_read_measurements_types(paper, tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("source, value, x_mm, y_mm, y_px\neps56x, -1, 0, 0, 10\neps56x, 1, 0, 0, 12\n")
    df = read_measurements(paper, path)
    assert df.value.dtype == float and list(df.source) == ["eps56x", "eps56x"]
