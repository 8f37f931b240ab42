"""``malc paper --figures``: labelled tolerances, the paper's units, a colour bar per figure."""

from __future__ import annotations

import pytest

from runtime.paper import figures
from runtime.paper.examples import run_example_1, run_example_2


@pytest.fixture(scope="module")
def results():
    return [run_example_1("mac"), run_example_1("arimoto-d"), run_example_2()]


@pytest.fixture
def saved(monkeypatch):
    found: dict[str, dict] = {}
    original = figures._save

    def keep(fig, path, plt):
        axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
        found[path.name] = {
            "ylabels": [ax.get_ylabel() for ax in axes],
            "xlabels": [ax.get_xlabel() for ax in axes],
            "legends": [[(t.get_text(), t.get_fontsize()) for t in ax.get_legend().get_texts()]
                        for ax in axes],
            "colorbars": [ax.get_ylabel() for ax in fig.axes if ax.get_label() == "<colorbar>"],
        }
        return original(fig, path, plt)

    monkeypatch.setattr(figures, "_save", keep)
    return found


def test_error_figure_has_a_panel_per_example_with_its_unit_and_labelled_tolerance(
        results, saved, tmp_path):
    figures.write_figures(results, tmp_path)
    error = saved["error_per_iteration.png"]
    assert error["ylabels"] == ["max over t of |e_k(t)|", "max over t of |e_k(t)| (rad)"]
    ex1, ex2 = ([text for text, _ in legend] for legend in error["legends"])
    assert ex1 == ["mac: x1", "mac: x2", "arimoto-d: x1", "arimoto-d: x2",
                   "tolerance eps = 0.005"]
    assert ex2 == ["mac: theta1", "mac: theta2", "tolerance eps = 0.01745 rad (1 deg)"]
    sizes = [size for legend in error["legends"] for _, size in legend]
    assert min(sizes) >= 9  # readable, not 6- or 7-point print


def test_trajectory_figures_use_the_papers_units_and_a_colour_bar(results, saved, tmp_path):
    figures.write_figures(results, tmp_path)
    assert saved["fig1_example1_mac.png"]["ylabels"] == ["x1", "x2"]
    assert saved["fig4_example2_mac.png"]["ylabels"] == ["theta1 (rad)", "theta2 (rad)"]
    for name in ("fig1_example1_mac.png", "fig2_example1_arimoto.png", "fig4_example2_mac.png"):
        assert saved[name]["colorbars"] == ["iteration k"]
        assert saved[name]["xlabels"][-1] == "t (s)"
        # One legend entry per panel (the desired path), not one per iteration.
        assert all(legend == [("desired", 9.0)] for legend in saved[name]["legends"])


def test_one_example_gives_one_error_panel(results, saved, tmp_path):
    figures.write_figures(results[2:], tmp_path)
    assert saved["error_per_iteration.png"]["ylabels"] == ["max over t of |e_k(t)| (rad)"]
