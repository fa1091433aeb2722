"""The figures draw the numbers they are given (values read back from the artists)."""

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from toapos.analysis import checks, metrics, plots


def test_percentile_bars_draw_each_row_value_in_its_group():
    rows = [{"estimator": "gn", "67 % [m]": 10.0, "95 % [m]": 30.0},
            {"estimator": "ml", "67 % [m]": 7.5, "95 % [m]": 12.25}]
    fig = plots.plot_percentile_bars(rows, ["67 % [m]", "95 % [m]"])
    ax = fig.axes[0]
    heights = [[p.get_height() for p in c] for c in ax.containers]
    assert heights == [[10.0, 30.0], [7.5, 12.25]]
    # group centres at 0, 1; the two bars of a group side by side around them
    centres = [[p.get_x() + p.get_width() / 2 for p in c] for c in ax.containers]
    np.testing.assert_allclose(np.mean(centres, axis=0), [0.0, 1.0])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["67 %", "95 %"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["gn", "ml"]
    plt.close(fig)


def test_track_panels_draw_the_state_selection_of_a_bank_and_the_estimate_otherwise():
    t = np.arange(5.0)
    truth = {"true_x_m": t, "true_y_m": 2 * t}
    ekf = pd.DataFrame({**truth, "x_m": t + 1, "y_m": 2 * t - 1})
    bank = pd.DataFrame({**truth, "x_m": t * 0, "y_m": t * 0, "x_sel_m": t + 3, "y_sel_m": -t})
    stations = pd.DataFrame({"station": ["A", "B"], "x_m": [0.0, 100.0], "y_m": [0.0, 50.0]})
    fig = plots.plot_track_panels({"EKF": ekf, "bank": bank}, stations, period_s=5.0)
    a, b = fig.axes
    assert a.get_title() == "EKF" and b.get_title() == "bank (state selection)"
    for ax, (ex, ey) in ((a, (t + 1, 2 * t - 1)), (b, (t + 3, -t))):
        truth_line, est, st = ax.get_lines()
        np.testing.assert_array_equal(truth_line.get_xydata(), np.c_[t, 2 * t])
        np.testing.assert_array_equal(est.get_xydata(), np.c_[ex, ey])
        np.testing.assert_array_equal(st.get_xydata(), [[0.0, 0.0], [100.0, 50.0]])
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "truth", "estimate (T = 5 s)", "stations"]
    plt.close(fig)


@pytest.mark.parametrize("name", ["histogram_figure", "ecdf_figure", "pit_figure"])
def test_the_check_figures_live_in_plots_and_resolve_from_checks(name):
    assert getattr(checks, name) is getattr(plots, name)
    assert name not in checks.__all__ and name in plots.__all__


def test_error_cdf_figure_still_resolves_from_metrics():
    assert metrics.error_cdf_figure is plots.error_cdf_figure
