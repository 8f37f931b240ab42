"""PNG figures of the examples in the manner of the paper's Figs. 1, 2 and 4.

Each trajectory figure has one panel per state component with the trajectory of every iteration
(lighter for early ones) against the desired one (dashed black); ``error_per_iteration.png``
plots the maximum absolute error of every example and law per iteration on a log scale with the
tolerances. matplotlib runs on its Agg backend: no display is needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.errors import BadInput
from runtime.paper.examples import ExampleResult

FIGURE_NAMES = {
    (1, "mac"): ("fig1_example1_mac.png", "Fig. 1: state trajectories by the MAC law"),
    (1, "arimoto-d"): ("fig2_example1_arimoto.png", "Fig. 2: trajectories by Arimoto's law"),
    (2, "mac"): ("fig4_example2_mac.png", "Fig. 4: joint angle trajectories by the MAC law"),
}
ERROR_FIGURE = "error_per_iteration.png"


def _pyplot():  # noqa: ANN202 - matplotlib's module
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


def write_figures(results: list[ExampleResult], folder: str | Path) -> list[Path]:
    """Write the figures of ``results`` into ``folder`` (created); returns the paths written."""
    folder = prepare_folder(folder)
    plt = _pyplot()
    written = []
    for result in results:
        name, title = FIGURE_NAMES[(result.example, result.law)]
        panels = len(result.components)
        fig, axes = plt.subplots(panels, 1, figsize=(7, 3 * panels), sharex=True, squeeze=False)
        count = len(result.trajectories)
        shades = plt.cm.viridis(np.linspace(0.0, 0.9, count))
        for c, ax in enumerate(axes[:, 0]):
            for k, x in enumerate(result.trajectories):
                ax.plot(result.t, x[:, c], color=shades[k], lw=1, label=f"k = {k}")
            ax.plot(result.t, result.desired[:, c], "k--", lw=1.5, label="desired")
            unit = " [rad]" if result.example == 2 else ""
            ax.set_ylabel(f"{result.components[c]}{unit}")
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("t [s]")
        axes[0, 0].set_title(title)
        axes[0, 0].legend(fontsize=6, ncol=4, loc="upper left")
        fig.tight_layout()
        written.append(_save(fig, folder / name, plt))
    fig, ax = plt.subplots(figsize=(7, 4))
    for result in results:
        errors = np.asarray(result.max_abs_error)
        for c, component in enumerate(result.components):
            label = f"Ex. {result.example} {result.law} {component}"
            ax.semilogy(errors[:, c], marker="o", ms=3, label=label)
    for tolerance in sorted({r.tolerance for r in results}):
        ax.axhline(tolerance, color="grey", ls=":", lw=1)
    ax.xaxis.get_major_locator().set_params(integer=True)  # iterations are whole numbers
    ax.set_xlabel("iteration k")
    ax.set_ylabel("max |e_k(t)|")
    ax.set_title("Maximum absolute error per iteration (dotted: tolerances)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(_save(fig, folder / ERROR_FIGURE, plt))
    return written


def _save(fig, path: Path, plt) -> Path:  # noqa: ANN001 - matplotlib objects
    try:
        fig.savefig(path, dpi=120)
    except OSError as exc:
        raise BadInput(f"--figures: cannot write {path}: {exc.strerror}") from exc
    finally:
        plt.close(fig)
    return path
