"""Two shortcuts of the review's hot paths give the long way's bits: the model's
errors in pixels built in one array (``ErrorModel.pixel_error``), and a figure laid
out once before ``savefig`` (``report.html.svg``)."""

from __future__ import annotations

import io

import matplotlib
import numpy as np
import pytest
from matplotlib.figure import Figure

from tolalloc.analysis.sampling import space_for
from tolalloc.report import html, plots


def bits(a):
    return np.ascontiguousarray(a, dtype=float).view(np.uint64)


def long_way(study, errors, points, rail):
    """Image errors in mm from the model, then each divided by its pitch, then stacked."""
    return np.stack(study.camera.to_pixels(*study.model.image_error(errors, points, rail)))


@pytest.mark.parametrize("rail", ["profiles", "callable", "none"])
def test_pixel_error_is_the_stacked_division_bit_for_bit(paper, rail):
    """Profile kernel (writes into the array), numpy path and closed-form kernel."""
    space = space_for(paper)
    machines = space.map(np.random.default_rng(4).random((300, space.dimension)))
    profiles = machines.rail
    given = {
        "profiles": profiles,
        "callable": lambda q, extra=None: profiles(q, extra),
        "none": None,
    }[rail]
    points = paper.field_mm[::3]
    got = paper.model.pixel_error(machines.errors, points, given)
    expected = long_way(paper, machines.errors, points, given)
    assert got.shape == expected.shape == (2, 300, len(points))
    np.testing.assert_array_equal(bits(got), bits(expected))
    if given is None:  # one machine's vector, one point
        assert paper.model.pixel_error(machines.errors[0], points[:1]).shape == (2, 1, 1)


def constrained_figure():
    fig = Figure(figsize=(6, 3), layout="constrained")
    axes = fig.subplots(1, 2)
    sc = axes[0].scatter([0, 1, 2], [1, 0, 2], c=[0.1, 0.5, 0.9])
    fig.colorbar(sc, ax=axes[0], label="a long colour-bar label [px]")
    axes[1].bar(range(4), [3.0, 1.0, 2.0, 0.5])
    axes[1].set_xticks(range(4), ["delta12x", "eps56y", "delta23sz", "eps01x"], rotation=70)
    fig.suptitle("a title that takes room")
    return fig


def savefig_svg(fig):
    """What ``svg`` did before: ``savefig`` with the engine, which lays out in a dry draw."""
    buf = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": "tolalloc", "svg.fonttype": "path"}):
        metadata = dict.fromkeys(("Date", "Creator", "Format", "Type"))
        fig.savefig(buf, format="svg", metadata=metadata)
    text = buf.getvalue()
    return text[text.index("<svg") :]


@pytest.mark.parametrize(
    "make",
    [constrained_figure, lambda: plots.plot_sweep(_sweep(), 2.0, (2.0, 30.0))],
    ids=["constrained", "sweep"],
)
def test_svg_lays_out_once_and_gives_savefigs_bytes(make):
    fig = make()
    assert fig.get_layout_engine() is not None
    assert html.svg(fig) == savefig_svg(make())
    assert fig.get_layout_engine() is None  # laid out: savefig drew it once


def _sweep():
    import pandas as pd

    budget = np.linspace(1.0, 4.0, 6)
    return pd.DataFrame({"budget_px": budget, "cost": 100.0 / budget, "status": "optimal"})


def test_the_distortion_maps_titles_and_keys_do_not_overlap(paper):
    """The two maps' titles ran into each other and into the arrows' key above the axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.quiver import QuiverKey

    import tolalloc

    fig = tolalloc.simulate(paper, 256, seed=1).plot()
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()

    def title_of(ax):  # centred or left
        return ax.title if ax.get_title() else ax._left_title

    maps = [ax for ax in fig.axes if title_of(ax).get_text().startswith("distortion field")]
    assert len(maps) == 2
    boxes = []
    for ax in maps:
        title = title_of(ax)
        keys = [c for c in ax.get_children() if isinstance(c, QuiverKey)]
        assert keys, "the arrows' key is gone"
        boxes.append((title.get_window_extent(renderer), keys[0].text.get_window_extent(renderer)))
    for title, key in boxes:
        assert not title.overlaps(key)
    assert not boxes[0][0].overlaps(boxes[1][0]) and not boxes[0][1].overlaps(boxes[1][0])
