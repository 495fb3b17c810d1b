"""Sheets of equal mesh panels: their sizes in inches, the metric window every panel shows, and
atomic PNG writing.

Every figure of several meshes shares one metric scale: all panels show a window of the same size in
metres, each mesh standing on the window's floor line, so a small cat next to a horse looks small
(``scale="each"`` lets every mesh fill its panel instead).
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Sequence

import numpy as np

from .camera import View
from .raster import fit_window, screen_points
from .style import DPI, LABEL_INCHES, PANEL_INCHES


class Sheet:
    """A figure of ``rows x cols`` equal mesh panels, each with a caption line under it.

    Sizes are in inches so that a figure grows with its rows and columns and text keeps its size.
    """

    def __init__(self, rows: int, cols: int, window: tuple[float, float], *, title: str | None = None,
                 left: float = 0.08, right: float = 0.08, colorbar: bool = False, dpi: int = DPI):
        from matplotlib.figure import Figure

        self.rows, self.cols = rows, cols
        self.pw = PANEL_INCHES
        # Panels keep the window's aspect, within limits so that a tall person does not make a
        # thin sliver nor a long tail a letterbox.
        self.ph = PANEL_INCHES * float(np.clip(window[1] / window[0], 0.45, 1.8))
        self.gap = 0.06
        self.left, self.right = left, right + (1.05 if colorbar else 0.0)  # the bar, its ticks and two lines of label
        self.top = 0.42 if title else 0.08
        self.bottom = 0.06
        self.cell_h = self.ph + LABEL_INCHES
        self.width = self.left + cols * self.pw + (cols - 1) * self.gap + self.right
        self.height = self.top + rows * self.cell_h + (rows - 1) * self.gap + self.bottom
        self.fig = Figure(figsize=(self.width, self.height), dpi=dpi, facecolor="white")
        if title:
            self.fig.text(0.5, 1 - 0.2 / self.height, title, ha="center", va="center", fontsize=11)

    def rect(self, r: int, c: int) -> tuple[float, float, float, float]:
        """The panel's (left, bottom, width, height) in figure fractions."""
        x = self.left + c * (self.pw + self.gap)
        y_top = self.top + r * (self.cell_h + self.gap)
        y = self.height - y_top - self.ph
        return (x / self.width, y / self.height, self.pw / self.width, self.ph / self.height)

    def panel(self, r: int, c: int, caption: str | None = None, color=None):
        """A new Axes at panel ``(r, c)``, with ``caption`` under it and an optional face colour."""
        ax = self.fig.add_axes(self.rect(r, c))
        if caption:
            ax.text(0.5, -0.03, caption, transform=ax.transAxes, ha="center", va="top", fontsize=8,
                    color="0.15", clip_on=False)
        if color is not None:
            ax.set_facecolor(color)
        return ax

    def colorbar(self, mappable, label: str, extend: str = "neither"):
        """A colour bar right of the panels, centred on them, at most 3 inches tall; its end ticks' labels
        and its label stay inside the figure."""
        x = (self.width - self.right + 0.25) / self.width
        h = min(self.rows * self.cell_h - 0.15, 3.0)  # half a tick label's height free at each end
        y = (self.height - self.top - 0.5 * self.rows * self.cell_h - 0.5 * h) / self.height
        cax = self.fig.add_axes((x, y, 0.14 / self.width, h / self.height))
        bar = self.fig.colorbar(mappable, cax=cax, extend=extend)
        bar.ax.tick_params(labelsize=7)
        bar.set_label(label, fontsize=8)
        # A label longer than the bar runs off the figure: break it into lines until it fits.
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        renderer = (self.fig.canvas if isinstance(self.fig.canvas, FigureCanvasAgg)
                    else FigureCanvasAgg(self.fig)).get_renderer()
        width = len(label)
        while width > 8:
            box = bar.ax.yaxis.label.get_window_extent(renderer)
            if box.y0 >= 0 and box.y1 <= self.fig.bbox.height and box.x1 <= self.fig.bbox.width:
                break
            width = max(8, int(width * 0.75))
            bar.set_label(textwrap.fill(label, width), fontsize=8)

    def save(self, path) -> Path:
        """Write the sheet as a PNG (:func:`save_png`)."""
        return save_png(self.fig, path)


def save_png(fig, path) -> Path:
    """Write ``fig`` as PNG atomically (parent folders created) and release it."""
    from ..files import atomic_write

    path = Path(path)
    try:
        with atomic_write(path) as fh:
            fig.savefig(fh, format="png", facecolor=fig.get_facecolor())
    finally:
        fig.clear()
    return path


class Windows:
    """The window (width, height in metres) each panel of a figure shows.

    ``scale="shared"``: one window for all, so sizes compare; ``"each"``: every mesh fills its panel
    (for data whose sizes differ so much that the small ones become specks), at the shared aspect.
    """

    def __init__(self, meshes: Sequence[np.ndarray], view: View, scale: str):
        if scale not in ("shared", "each"):
            raise ValueError(f"scale: expected 'shared' or 'each', got {scale!r}")
        self.view, self.scale = view, scale
        self.shared = fit_window([screen_points(m, view, True) for m in meshes])

    def __call__(self, mesh: np.ndarray) -> tuple[float, float]:
        if self.scale == "shared":
            return self.shared
        w, h = fit_window([screen_points(mesh, self.view, True)])
        aspect = self.shared[1] / self.shared[0]
        return (w, w * aspect) if h < w * aspect else (h / aspect, h)
