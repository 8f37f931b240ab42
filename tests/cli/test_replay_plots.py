"""``malc replay --plots``: the figures a controls engineer expects, read back from matplotlib."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import matplotlib
import numpy as np
import pytest

from runtime.cli import replay
from runtime.logs.reader import read_run
from tests.helpers.malc import run_malc

matplotlib.use("Agg")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A lockstep run of the default config with a tight tolerance: four complete trials."""
    logs = tmp_path_factory.mktemp("logs")
    config = logs / "tight.toml"
    config.write_text("[learning]\ntolerance_deg = 0.01\n")
    result = run_malc("run", str(config), "--fast", "--trials", "4", "--no-status",
                      "--logs", str(logs / "runs"), timeout=120)
    assert result.returncode == 0, result.stderr
    (folder,) = (logs / "runs").iterdir()
    return folder


@pytest.fixture
def figures(monkeypatch):
    """Every figure ``plots`` saves, by file name, inspected before it is closed."""
    saved: dict[str, dict] = {}
    original = replay._save

    def keep(fig, path):
        axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
        bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
        saved[path.name] = {
            "xlabels": [ax.get_xlabel() for ax in axes],
            "ylabels": [ax.get_ylabel() for ax in axes],
            "legends": [[t.get_text() for t in ax.get_legend().get_texts()]
                        if ax.get_legend() else [] for ax in axes],
            "lines": [ax.get_lines() and [(ln.get_color(), ln.get_label(), ln.get_ydata())
                                          for ln in ax.get_lines()] for ax in axes],
            "colorbars": [ax.get_ylabel() for ax in bars],
            "titles": [fig.get_suptitle()] + [ax.get_title() for ax in axes],
            "log_labels": [visible_labels(ax.yaxis) for ax in axes
                           if ax.get_yscale() == "log"],
        }
        return original(fig, path)

    monkeypatch.setattr(replay, "_save", keep)
    return saved


def visible_labels(axis) -> list[str]:
    """The tick labels an axis shows inside its view (drawn, so the locator has run)."""
    axis.axes.figure.canvas.draw()
    lo, hi = sorted(axis.get_view_interval())
    return [tick.label1.get_text() for tick in axis.get_major_ticks()
            if tick.label1.get_text() and lo <= tick.get_loc() <= hi]


def luminance(color) -> float:
    r, g, b, _ = matplotlib.colors.to_rgba(color)
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def test_every_figure_has_units_on_its_axes_and_a_trial_colour_bar(run_dir, tmp_path, figures):
    run = read_run(run_dir)
    written = replay.plots(run.trials, ["shoulder", "elbow"], tmp_path, tolerance=run.config
                           .learning.tolerance, torque_limit=[60.0, 18.0], realtime=True)
    assert [p.name for p in written] == ["tracking_error.png", "torque.png", "joint_paths.png",
                                         "error_per_trial.png", "lateness.png"]
    units = {"tracking_error.png": "(deg)", "torque.png": "(N m)", "joint_paths.png": "(deg)",
             "error_per_trial.png": "(deg)", "lateness.png": "ticks"}
    for name, unit in units.items():
        fig = figures[name]
        assert all(label.endswith(unit) for label in fig["ylabels"]), (name, fig["ylabels"])
        assert fig["xlabels"][-1] in ("t (s)", "trial") or "(us" in fig["xlabels"][-1]
    for name in ("tracking_error.png", "torque.png", "joint_paths.png"):
        assert figures[name]["colorbars"] == ["trial"]
        assert figures[name]["ylabels"][0].startswith("shoulder")


def test_tracking_error_has_a_line_per_trial_and_the_labelled_tolerance(run_dir, tmp_path,
                                                                       figures):
    run = read_run(run_dir)
    replay.plots(run.trials, ["shoulder", "elbow"], tmp_path, tolerance=math.radians(0.01),
                 torque_limit=[60.0, 18.0], realtime=False)
    assert "lateness.png" not in figures
    fig = figures["tracking_error.png"]
    assert fig["legends"][0] == ["tolerance ±0.01 deg"]
    trial_lines = [line for line in fig["lines"][0] if line[1].startswith("_child")]
    per_trial = trial_lines[: len(run.trials)]
    assert len(per_trial) == len(run.trials)
    # The error plotted is qD - q in degrees.
    record = run.trials[0].record
    expected = np.degrees(record.desired.q[:, 0] - record.q[:, 0])
    np.testing.assert_allclose(per_trial[0][2], expected)
    # One sequential map: the first trial lightest, the last darkest, and plainly visible.
    shades = [luminance(color) for color, _, _ in per_trial]
    assert shades == sorted(shades, reverse=True)
    assert shades[-1] < 0.15 and shades[0] < 0.8  # no near-white or yellow line on white
    torque = figures["torque.png"]
    assert torque["legends"] == [["torque limit ±60 N m"], ["torque limit ±18 N m"]]
    assert "tolerance 0.01 deg" in figures["error_per_trial.png"]["legends"][0]


def test_the_lateness_histogram_marks_p99_and_the_overrun_threshold(run_dir, tmp_path, figures):
    run = read_run(run_dir)
    for log in run.trials:  # give the lockstep log a real-time-looking lateness to draw
        log.record.lateness_ns[: log.record.ticks_done] = np.arange(log.record.ticks_done) * 20
        log.record.lateness_ns[7] = 3_000_000  # one tick 3 ms late: an overrun
    replay.plots(run.trials, ["shoulder", "elbow"], tmp_path, realtime=True)
    (legend,) = figures["lateness.png"]["legends"]
    assert legend[0].startswith("p99 ")
    assert legend[1] == "one period, 1000 us: overruns beyond it: 4"


def test_a_lockstep_run_through_the_command_has_no_lateness_histogram(run_dir, tmp_path):
    result = run_malc("replay", str(run_dir), "--plots", str(tmp_path / "figs"))
    assert result.returncode == 0, result.stderr
    assert not (tmp_path / "figs" / "lateness.png").exists()
    assert (tmp_path / "figs" / "tracking_error.png").is_file()


def test_a_folder_of_runs_replays_its_newest_run(run_dir, tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    older, newer = runs / "20261215-090000-arm1", runs / "20261215-080000-arm1"
    for folder in (older, newer):
        folder.mkdir()
        for f in run_dir.iterdir():
            (folder / f.name).write_bytes(f.read_bytes())
    past = time.time() - 3600
    os.utime(older, (past, past))  # written last wins, whatever the names say
    result = run_malc("replay", str(runs))
    assert result.returncode == 0, result.stderr
    assert result.stderr == f"malc replay: {newer} (the newest run in {runs})\n"
    assert result.stdout.startswith(f"run {run_dir.name}: 4 trial(s) in {newer}")


def test_every_title_names_the_run_and_log_axes_read(run_dir, tmp_path, figures):
    run = read_run(run_dir)
    replay.plots(run.trials, ["shoulder", "elbow"], tmp_path, tolerance=math.radians(0.01),
                 realtime=True, run_id="20261215-005758-arm1")
    for name, fig in figures.items():
        assert any(t.startswith("run 20261215-005758-arm1: ") for t in fig["titles"]), name
    # Four trials from 3.6 to 0.08 deg: under two decades, several labelled ticks, plain numbers.
    (labels,) = figures["error_per_trial.png"]["log_labels"]
    assert len(labels) >= 3, labels
    assert all("^" not in label and "times" not in label for label in labels), labels
    values = [float(label) for label in labels]
    assert values == sorted(values)


@pytest.mark.parametrize(("low", "high", "at_least"), [(0.4, 3.0, 3), (0.02, 4.0, 4),
                                                       (1e-6, 10.0, 4)])
def test_a_log_axis_of_any_span_has_several_labels(low, high, at_least):
    import matplotlib.pyplot as plt

    from runtime.paper.figures import readable_log_ticks

    fig, ax = plt.subplots()
    ax.semilogy([0, 1], [low, high])
    readable_log_ticks(ax.yaxis)
    labels = visible_labels(ax.yaxis)
    plt.close(fig)
    assert len(labels) >= at_least, labels
