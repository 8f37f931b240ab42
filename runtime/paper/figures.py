"""PNG figures of the examples in the manner of the paper's Figs. 1, 2 and 4.

Each trajectory figure has one panel per state component: the trajectory of every iteration k,
coloured along one sequential colour map (early iterations light, the last one dark) with a
colour bar, against the desired one (dashed black). ``error_per_iteration.png`` has one panel
per example: the maximum absolute error per component and law against the iteration, on a log
scale, with the tolerance drawn and labelled. Units are the paper's: Example 1's states have
none, Example 2's joint angles are in rad (its tolerance, 1 degree, is given in both). matplotlib
runs on its Agg backend: no display is needed.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from runtime.errors import BadInput
from runtime.paper.examples import ExampleResult

FIGURE_NAMES = {
    (1, "mac"): ("fig1_example1_mac.png", "Fig. 1: Example 1, state trajectories by the MAC law"),
    (1, "arimoto-d"): ("fig2_example1_arimoto.png",
                       "Fig. 2: Example 1, trajectories by Arimoto's law (19)"),
    (2, "mac"): ("fig4_example2_mac.png", "Fig. 4: Example 2, joint angles by the MAC law"),
}
ERROR_FIGURE = "error_per_iteration.png"
LEGEND_SIZE = 9


def _pyplot() -> ModuleType:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def prepare_folder(folder: str | Path) -> Path:
    """Create the figures folder (``BadInput`` if impossible), before any work is done."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"--figures: cannot create {folder}: {exc.strerror}") from exc
    return folder


def unit_label(result: ExampleResult, component: str) -> str:
    """An axis label for one state component, with the example's unit."""
    return f"{component} (rad)" if result.example == 2 else component


def tolerance_label(result: ExampleResult) -> str:
    if result.example == 2:
        degrees = math.degrees(result.tolerance)
        return f"tolerance eps = {result.tolerance:.4g} rad ({degrees:.3g} deg)"
    return f"tolerance eps = {result.tolerance:g}"


def write_figures(results: list[ExampleResult], folder: str | Path) -> list[Path]:
    """Write the figures of ``results`` into ``folder`` (created); returns the paths written."""
    folder = prepare_folder(folder)
    plt = _pyplot()
    from matplotlib.colors import ListedColormap, Normalize
    from matplotlib.ticker import MaxNLocator

    # viridis from yellow-green to dark violet: the last iteration is the darkest line.
    cmap = ListedColormap(plt.get_cmap("viridis_r")(np.linspace(0.12, 1.0, 256)))
    written = []
    for result in results:
        name, title = FIGURE_NAMES[(result.example, result.law)]
        panels = len(result.components)
        fig, axes = plt.subplots(panels, 1, figsize=(8, 2.8 * panels + 0.6), sharex=True,
                                 squeeze=False, layout="constrained")
        last = len(result.trajectories) - 1
        norm = Normalize(0, max(last, 1))
        for c, ax in enumerate(axes[:, 0]):
            for k, x in enumerate(result.trajectories):
                ax.plot(result.t, x[:, c], color=cmap(norm(k)), lw=1.5 if k == last else 0.9,
                        zorder=3 if k == last else 2)
            ax.plot(result.t, result.desired[:, c], "k--", lw=1.3, label="desired", zorder=4)
            ax.set_ylabel(unit_label(result, result.components[c]))
            ax.legend(loc="upper left", fontsize=LEGEND_SIZE)
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("t (s)")
        fig.suptitle(title)
        bar = fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes[:, 0], pad=0.01)
        bar.set_label("iteration k")
        bar.locator = MaxNLocator(integer=True)
        bar.update_ticks()
        written.append(_save(fig, folder / name, plt))
    written.append(_error_figure(results, folder, plt))
    return written


def _error_figure(results: list[ExampleResult], folder: Path, plt: Any) -> Path:
    """Max |e| per iteration: one panel per example, every law and component, the tolerance."""
    from matplotlib.ticker import MaxNLocator

    examples = sorted({r.example for r in results})
    fig, axes = plt.subplots(1, len(examples), figsize=(6.5 * len(examples), 4.6),
                             squeeze=False, layout="constrained")
    markers = {"mac": "o", "arimoto-d": "s"}
    for ax, example in zip(axes[0], examples, strict=True):
        shown = [r for r in results if r.example == example]
        for result in shown:
            errors = np.asarray(result.max_abs_error)
            for c, component in enumerate(result.components):
                ax.semilogy(errors[:, c], marker=markers.get(result.law, "o"), ms=4,
                            ls="-" if result.law == "mac" else ":",
                            label=f"{result.law}: {component}")
        ax.axhline(shown[0].tolerance, color="crimson", ls="--", lw=1.2,
                   label=tolerance_label(shown[0]))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # iterations are whole numbers
        readable_log_ticks(ax.yaxis)
        ax.set_xlabel("iteration k")
        unit = " (rad)" if example == 2 else ""
        ax.set_ylabel(f"max over t of |e_k(t)|{unit}")
        ax.set_title(f"Example {example}: maximum absolute error per iteration")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=LEGEND_SIZE)
    return _save(fig, folder / ERROR_FIGURE, plt)


def readable_log_ticks(axis: Any) -> None:
    """Label a logarithmic ``axis`` (``ax.yaxis``) so that a narrow range still reads: 1, 2, 5
    in every decade when it spans a few, more steps within one decade, the decades alone when
    it spans many; plain numbers (``0.05``, not ``5x10^-2``). Call it once the data is drawn:
    the range decides."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    lo, hi = sorted(abs(float(v)) for v in axis.get_view_interval())
    decades = math.log10(hi / lo) if lo > 0 and hi > 0 else 10.0
    if decades > 4:
        subs: tuple[float, ...] = (1.0,)
    elif decades > 1.2:
        subs = (1.0, 2.0, 5.0)
    else:
        subs = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.0)
    axis.set_major_locator(LogLocator(base=10, subs=subs))
    axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axis.set_minor_formatter(NullFormatter())


def _save(fig: Any, path: Path, plt: Any) -> Path:
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise BadInput(f"--figures: cannot write {path}: {exc.strerror}") from exc
    finally:
        plt.close(fig)
    return path
