"""Headless, shaded PNG pictures of meshes, and the ``warpshape-render`` command.

Meshes are drawn with matplotlib's Agg backend as flat-shaded triangles: an orthographic camera, one
Lambert key light fixed to the camera plus a weak head-on fill, the painter's algorithm (faces sorted
far to near) and one ``PolyCollection`` per mesh. For the 1-10 k faces of warpshape's meshes this is
much faster and cleaner than ``mplot3d``, which sorts and re-projects every polygon itself.

Every figure of several meshes shares one metric scale: all panels show a window of the same size in
metres, each mesh standing on the window's floor line, so a small cat next to a horse looks small.

Figures (after the paper's):

- :func:`pose_transfer_grid` (Fig. 5): rows are shape sources, columns pose sources, cell ``(r, c)``
  the shape of ``r`` in the pose of ``c``; optionally coloured by per-vertex error in mm.
- :func:`interpolation_strip` (Fig. 6): one or more rows of meshes along a latent path.
- :func:`retrieval_rows` (Fig. 4): each query, then its nearest neighbours.
- :func:`mesh_row`: any meshes side by side (each with its own topology).
- :func:`training_curves`: the losses of ``metrics.jsonl`` per epoch.

Conventions: vertices ``(..., V, 3)`` in metres (arrays or tensors), faces ``(F, 3)`` integers.
The camera's frame comes from :class:`View`: the model's up and forward axes, an azimuth about up and
an elevation above the ground. :data:`VIEWS` holds one per built-in dataset.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from ._cli import ArgumentParser
from .mesh import check_faces, check_vertices

__all__ = [
    "View",
    "VIEWS",
    "Drawn",
    "render_mesh",
    "mesh_row",
    "pose_transfer_grid",
    "interpolation_strip",
    "retrieval_rows",
    "training_curves",
    "main",
]

# Colours: sources (the inputs a figure is about) in a cool blue-grey, outputs in a warm clay, so
# the eye separates them at a glance; panels on a light grey that a shadow can darken.
SOURCE_COLOR = (0.56, 0.66, 0.80)
RESULT_COLOR = (0.82, 0.66, 0.50)
PANEL_COLOR = (0.955, 0.955, 0.95)
MARGIN_COLOR = (0.90, 0.92, 0.95)
ERROR_CMAP = "inferno_r"

PANEL_INCHES = 1.7  # width of one mesh panel
LABEL_INCHES = 0.24  # room for a caption under a panel
DPI = 110

_AXES = {"x": 0, "y": 1, "z": 2}


# --------------------------------------------------------------------------------------------------
# camera
# --------------------------------------------------------------------------------------------------
def _axis_vector(name: str, what: str) -> np.ndarray:
    s = str(name).strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXES:
        raise ValueError(f"{what}: expected an axis such as 'y', '+z' or '-x', got {name!r}")
    v = np.zeros(3)
    v[_AXES[s]] = sign
    return v


@dataclass(frozen=True)
class View:
    """An orthographic camera around a model standing on the ground.

    Attributes:
        azimuth: degrees about the up axis; 0 looks at the model's left side (its forward axis points
            right on screen), 90 looks at its front, -90 at its back.
        elevation: degrees above the ground plane (0: eye level, 90: from above).
        up: the model's up axis, e.g. ``"y"`` or ``"-z"``.
        forward: the model's forward (facing) axis, perpendicular to ``up``.
    """

    azimuth: float = 35.0
    elevation: float = 15.0
    up: str = "y"
    forward: str = "x"

    def basis(self) -> np.ndarray:
        """``(3, 3)`` rows: screen right, screen up, towards the camera (world coordinates)."""
        up = _axis_vector(self.up, "view up")
        fwd = _axis_vector(self.forward, "view forward")
        if abs(float(up @ fwd)) > 0.5:
            raise ValueError(f"view: forward {self.forward!r} must be perpendicular to up {self.up!r}")
        if not (math.isfinite(self.azimuth) and math.isfinite(self.elevation)) or abs(self.elevation) > 89.9:
            raise ValueError(f"view: elevation must lie in (-90, 90) degrees, got {self.elevation}")
        left = np.cross(fwd, up)
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        toward = math.cos(el) * (math.cos(az) * left + math.sin(az) * fwd) + math.sin(el) * up
        right = np.cross(up, toward)
        right /= np.linalg.norm(right)
        return np.stack([right, np.cross(toward, right), toward])

    def project(self, vertices: np.ndarray) -> np.ndarray:
        """``(..., 3)`` world points -> ``(..., 3)`` camera coordinates (right, up, depth towards the eye)."""
        return np.asarray(vertices, dtype=np.float64) @ self.basis().T


#: Views for the built-in datasets: the quadruped (``+x`` forward, ``+y`` up) from its front-left
#: three-quarter side, anny's people and hands (``+z`` up, facing ``-y``) from the front-left.
VIEWS = {
    "smal": View(),
    "humans": View(azimuth=60.0, elevation=10.0, up="z", forward="-y"),
    "hands": View(azimuth=60.0, elevation=20.0, up="z", forward="-y"),
    "faces": View(azimuth=70.0, elevation=10.0, up="z", forward="-y"),
}

# Lights in camera coordinates (right, up, towards the eye): the key from the upper left, in front.
_KEY = np.array([-0.6, 0.7, 0.4]) / np.linalg.norm([-0.6, 0.7, 0.4])
_AMBIENT, _DIFFUSE, _FILL = 0.22, 0.68, 0.22
_DEPTH_CUE = 0.28  # the farthest faces are this much darker: separates near legs from far ones


def _resolve_view(view) -> View:
    if view is None:
        return View()
    if isinstance(view, View):
        return view
    if isinstance(view, str):
        key = view.lower()
        if key in VIEWS:
            return VIEWS[key]
        raise ValueError(f"view: unknown preset {view!r} (choose from {', '.join(VIEWS)})")
    raise ValueError(f"view: expected a View or a preset name, got {type(view).__name__}")


# --------------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------------
def _array(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    return a


def _meshes(x, name: str, lead: tuple, num_vertices: int | None = None) -> np.ndarray:
    """Check ``x`` is ``(*lead, V, 3)`` (``None`` in ``lead``: any size) with finite values."""
    a = _array(x, name)
    want = "(" + ", ".join("?" if n is None else str(n) for n in lead) + (", " if lead else "") + "V, 3)"
    if a.ndim != len(lead) + 2 or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    for have, need in zip(a.shape, lead):
        if need is not None and have != need:
            raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if a.shape[-2] == 0 or any(n == 0 for n in a.shape[:-2]):
        raise ValueError(f"{name}: empty, shape {a.shape}")
    check_vertices(a, num_vertices, name=name)
    return a


def _faces(faces, num_vertices: int) -> np.ndarray:
    return check_faces(faces, num_vertices)


def _titles(titles, n: int, name: str, default) -> list[str]:
    if titles is None:
        return [default(i) for i in range(n)]
    titles = [str(t) for t in titles]
    if len(titles) != n:
        raise ValueError(f"{name}: expected {n} titles, got {len(titles)}")
    return titles


# --------------------------------------------------------------------------------------------------
# drawing one mesh
# --------------------------------------------------------------------------------------------------
class Drawn(NamedTuple):
    """What :func:`render_mesh` drew: the Axes, and for ``vertex_values`` a mappable for ``colorbar``."""

    ax: object
    mappable: object | None


def _closed_and_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[bool, bool]:
    """Whether every edge has exactly two faces, and whether the faces wind outwards (positive volume)."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    closed = bool(np.all(counts == 2))
    tri = vertices[faces]
    volume = np.einsum("fk,fk->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    return closed, bool(volume >= 0)


def _window(projected: Sequence[np.ndarray], pad: float = 0.06) -> tuple[float, float]:
    """The (width, height) in metres that fits every projected mesh (camera x, y), with a margin."""
    w = max(float(np.ptp(p[:, 0])) for p in projected)
    h = max(float(np.ptp(p[:, 1])) for p in projected)
    size = max(w, h, 1e-9)
    return w + 2 * pad * size, h + 2 * pad * size


def _shadow_points(vertices: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Vertices dropped straight down onto the ground plane under the mesh's lowest point."""
    height = vertices @ up
    return vertices - (height - height.min())[:, None] * up


def _screen_points(vertices: np.ndarray, view: View, shadow: bool) -> np.ndarray:
    """Camera (x, y) of everything that will be drawn for this mesh (its shadow included)."""
    pts = view.project(vertices)[:, :2]
    if shadow:
        up = _axis_vector(view.up, "view up")
        pts = np.concatenate([pts, view.project(_shadow_points(vertices, up))[:, :2]])
    return pts


def render_mesh(
    vertices,
    faces,
    ax=None,
    view=None,
    color=None,
    vertex_values=None,
    *,
    cmap: str = ERROR_CMAP,
    vmin: float | None = None,
    vmax: float | None = None,
    window: tuple[float, float] | None = None,
    shadow: bool = True,
    background=PANEL_COLOR,
) -> Drawn:
    """Draw one flat-shaded mesh into a matplotlib Axes.

    Args:
        vertices: ``(V, 3)`` array or tensor, metres.
        faces: ``(F, 3)`` integer indices into ``vertices``.
        ax: the Axes to draw into; ``None`` makes a new figure (``Drawn.ax.figure``) of one panel.
        view: a :class:`View` or a preset name of :data:`VIEWS` (default ``View()``: the quadruped's).
        color: RGB(A) or a matplotlib colour name for the whole mesh (default: warpshape's clay).
        vertex_values: optional ``(V,)`` values (e.g. per-vertex error in mm); each face is coloured
            by the mean of its corners through ``cmap`` between ``vmin`` (default 0 or the minimum)
            and ``vmax`` (default the maximum), then shaded.
        window: ``(width, height)`` in metres that the Axes shows; give the same to several panels to
            share one scale. Default: this mesh's own extent. The mesh is centred horizontally and
            stands on the window's floor.
        shadow: draw a ground shadow (the footprint seen from straight above) under the mesh.
        background: the panel's colour (the shadow is a darker tone of it).

    Returns:
        :class:`Drawn` ``(ax, mappable)``; ``mappable`` is a ``ScalarMappable`` for ``fig.colorbar``
        when ``vertex_values`` is given, else ``None``.

    Raises:
        ValueError: for shapes that do not match, out-of-range faces or NaN/inf values.
    """
    import matplotlib.colors as mcolors
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import PolyCollection

    view = _resolve_view(view)
    v = _meshes(vertices, "vertices", ())
    f = _faces(faces, len(v))
    values = None
    if vertex_values is not None:
        values = _array(vertex_values, "vertex_values")
        if values.shape != (len(v),):
            raise ValueError(f"vertex_values: expected shape ({len(v)},), got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError("vertex_values: contains NaN or inf")
    pts = _screen_points(v, view, shadow)
    if window is None:
        window = _window([pts])
    if ax is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        aspect = float(np.clip(window[1] / window[0], 0.3, 3.0))
        fig = Figure(figsize=(2 * PANEL_INCHES, 2 * PANEL_INCHES * aspect), dpi=DPI)
        FigureCanvasAgg(fig)  # headless: draw to memory or savefig without choosing a backend
        ax = fig.add_axes((0, 0, 1, 1))

    basis = view.basis()
    up = _axis_vector(view.up, "view up")
    cam = v @ basis.T  # (V, 3) right, up, depth
    tri = v[f]  # (F, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
    closed, outward = _closed_and_outward(v, f)
    if not outward:
        normal = -normal
    n_cam = normal @ basis.T  # (F, 3)
    facing = n_cam[:, 2]
    if closed:
        # A closed surface's back faces are always hidden: dropping them halves the work and removes
        # painter's-algorithm slivers at the silhouette.
        keep = np.flatnonzero(facing > 0)
        back = np.zeros(len(keep), dtype=bool)
    else:
        # Open surfaces (a cut-off face, a hand) show their inside through the holes: light it as if
        # two-sided, a little darker.
        keep = np.arange(len(f))
        back = facing[keep] < 0
    n_vis = np.where(back[:, None], -n_cam[keep], n_cam[keep])
    shade = _AMBIENT + _DIFFUSE * np.clip(n_vis @ _KEY, 0, None) + _FILL * np.clip(n_vis[:, 2], 0, None)
    shade = np.where(back, 0.7 * shade, shade)
    depth = cam[f[keep], 2].mean(axis=1)
    span = max(float(np.ptp(cam[:, 2])), 1e-12)
    shade = shade * (1.0 - _DEPTH_CUE * (cam[:, 2].max() - depth) / span)

    mappable = None
    if values is not None:
        lo = (0.0 if values.min() >= 0 else float(values.min())) if vmin is None else float(vmin)
        hi = float(values.max()) if vmax is None else float(vmax)
        norm = mcolors.Normalize(lo, hi if hi > lo else lo + 1e-9)
        cm = colormaps[cmap] if isinstance(cmap, str) else cmap
        base = cm(norm(values[f[keep]].mean(axis=1)))[:, :3]
        # Heat maps are read by hue: shade them more gently than a plain mesh.
        rgb = base * (0.55 + 0.45 * np.clip(shade, 0, 1.1))[:, None]
        mappable = ScalarMappable(norm=norm, cmap=cm)
        mappable.set_array(values)
    else:
        base = np.asarray(mcolors.to_rgb(RESULT_COLOR if color is None else color))
        rgb = base[None, :] * shade[:, None]
    rgb = np.clip(rgb, 0.0, 1.0)

    order = np.argsort(depth, kind="stable")  # far first
    faces_drawn = f[keep][order]
    rgb = rgb[order]
    polys = cam[:, :2][faces_drawn]  # (F', 3, 2)

    bg = np.asarray(mcolors.to_rgb(background))
    ax.set_facecolor(bg)
    if shadow:
        ground = _shadow_points(v, up) @ basis.T
        down = np.flatnonzero(normal @ up < 0)  # a closed mesh's footprint is covered by its underside
        shadow_faces = f[down] if closed and len(down) else f
        shade_rgb = tuple(bg * 0.80)
        ax.add_collection(PolyCollection(ground[:, :2][shadow_faces], facecolors=shade_rgb,
                                         edgecolors=shade_rgb, linewidths=0.6, zorder=1))
    # Edges in the face's own colour close the hairline seams that anti-aliasing leaves between
    # neighbouring triangles.
    ax.add_collection(PolyCollection(polys, facecolors=rgb, edgecolors=rgb, linewidths=0.3, zorder=2))

    lo_xy, hi_xy = pts.min(axis=0), pts.max(axis=0)
    w, h = float(window[0]), float(window[1])
    cx = 0.5 * (lo_xy[0] + hi_xy[0])
    # Every panel of a figure puts its mesh's lowest point the same height above the panel's bottom,
    # so meshes of one figure stand on one line.
    floor = lo_xy[1] - 0.05 * h
    ax.set_xlim(cx - 0.5 * w, cx + 0.5 * w)
    ax.set_ylim(floor, floor + h)
    ax.set_aspect("equal", adjustable="box", anchor="S")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    return Drawn(ax, mappable)


# --------------------------------------------------------------------------------------------------
# figures of many meshes
# --------------------------------------------------------------------------------------------------
class _Sheet:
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
        self.left, self.right = left, right + (0.9 if colorbar else 0.0)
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
        ax = self.fig.add_axes(self.rect(r, c))
        if caption:
            ax.text(0.5, -0.03, caption, transform=ax.transAxes, ha="center", va="top", fontsize=8,
                    color="0.15", clip_on=False)
        if color is not None:
            ax.set_facecolor(color)
        return ax

    def colorbar(self, mappable, label: str, extend: str = "neither"):
        x = (self.width - self.right + 0.25) / self.width
        h = min(self.rows * self.cell_h, 3.0)
        y = (self.height - self.top - 0.5 * self.rows * self.cell_h - 0.5 * h) / self.height
        cax = self.fig.add_axes((x, y, 0.14 / self.width, h / self.height))
        bar = self.fig.colorbar(mappable, cax=cax, extend=extend)
        bar.set_label(label, fontsize=8)
        bar.ax.tick_params(labelsize=7)

    def save(self, path) -> Path:
        return _save(self.fig, path)


def _save(fig, path) -> Path:
    """Write ``fig`` as PNG atomically (parent folders created) and release it."""
    from .cache import atomic_write

    path = Path(path)
    try:
        with atomic_write(path) as fh:
            fig.savefig(fh, format="png", facecolor=fig.get_facecolor())
    finally:
        fig.clear()
    return path


class _Windows:
    """The window (width, height in metres) each panel of a figure shows.

    ``scale="shared"``: one window for all, so sizes compare; ``"each"``: every mesh fills its panel
    (for data whose sizes differ so much that the small ones become specks), at the shared aspect.
    """

    def __init__(self, meshes: Sequence[np.ndarray], view: View, scale: str):
        if scale not in ("shared", "each"):
            raise ValueError(f"scale: expected 'shared' or 'each', got {scale!r}")
        self.view, self.scale = view, scale
        self.shared = _window([_screen_points(m, view, True) for m in meshes])

    def __call__(self, mesh: np.ndarray) -> tuple[float, float]:
        if self.scale == "shared":
            return self.shared
        w, h = _window([_screen_points(mesh, self.view, True)])
        aspect = self.shared[1] / self.shared[0]
        return (w, w * aspect) if h < w * aspect else (h / aspect, h)


def _error_mm(results: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return 1000.0 * np.linalg.norm(results - truth, axis=-1)


def mesh_row(meshes, path, titles=None, *, view=None, color=None, title: str | None = None,
             scale: str = "shared") -> Path:
    """Meshes side by side at one scale; each may have its own topology.

    Args:
        meshes: a sequence of ``(vertices (V_i, 3), faces (F_i, 3))`` pairs, metres.
        path: the PNG to write (parent folders are created; written atomically).
        titles: one caption per mesh (default none).
        view: a :class:`View` or preset name (default the quadruped's).
        scale: ``"shared"`` (default): every panel at one metric scale, so sizes compare;
            ``"each"``: every mesh fills its panel.
        color: one colour for all meshes (default warpshape's clay).
        title: a line above the row.
        scale: ``"shared"`` (default): every panel at one metric scale, so sizes compare;
            ``"each"``: every mesh fills its panel.

    Returns:
        ``path`` as a ``Path``.
    """
    view = _resolve_view(view)
    if len(meshes) == 0:
        raise ValueError("mesh_row: no meshes")
    checked = []
    for i, item in enumerate(meshes):
        try:
            vertices, faces = item
        except (TypeError, ValueError):
            raise ValueError(f"meshes[{i}]: expected a (vertices, faces) pair") from None
        v = _meshes(vertices, f"meshes[{i}] vertices", ())
        checked.append((v, _faces(faces, len(v))))
    titles = _titles(titles, len(checked), "titles", lambda i: "")
    window = _Windows([v for v, _ in checked], view, scale)
    sheet = _Sheet(1, len(checked), window.shared, title=title)
    for i, (v, f) in enumerate(checked):
        render_mesh(v, f, sheet.panel(0, i, titles[i]), view, color=color, window=window(v))
    return sheet.save(path)


def pose_transfer_grid(shape_sources, pose_sources, results, faces, path, *, shape_titles=None,
                       pose_titles=None, title: str | None = None, ground_truth=None, view=None,
                       vmax_mm: float | None = None, scale: str = "shared") -> Path:
    """The paper's Fig. 5: a grid of pose transfers, sources on the margins.

    Args:
        shape_sources: ``(R, V, 3)`` meshes whose shapes are transferred (left margin column).
        pose_sources: ``(C, V, 3)`` meshes whose poses are transferred (top margin row).
        results: ``(R, C, V, 3)``; cell ``(r, c)`` is shape ``r`` in pose ``c``.
        faces: ``(F, 3)`` shared topology.
        path: the PNG to write (parent folders are created; written atomically).
        shape_titles, pose_titles: ``R`` and ``C`` captions (default "shape r", "pose c").
        title: a line above the grid.
        ground_truth: optional ``(R, C, V, 3)`` true meshes; the results are then coloured by
            per-vertex distance to them in mm (shared colour bar) and captioned with its mean.
        view: a :class:`View` or preset name (default the quadruped's).
        scale: ``"shared"`` (default): every panel at one metric scale, so sizes compare;
            ``"each"``: every mesh fills its panel.
        vmax_mm: top of the error colour scale (default the 99th percentile of the errors).

    Returns:
        ``path`` as a ``Path``. All panels share one metric scale.
    """
    view = _resolve_view(view)
    shapes = _meshes(shape_sources, "shape_sources", (None,))
    R, V = shapes.shape[0], shapes.shape[1]
    poses = _meshes(pose_sources, "pose_sources", (None,), V)
    C = poses.shape[0]
    res = _meshes(results, "results", (R, C), V)
    f = _faces(faces, V)
    errors = None
    if ground_truth is not None:
        truth = _meshes(ground_truth, "ground_truth", (R, C), V)
        errors = _error_mm(res, truth)  # (R, C, V)
    shape_titles = _titles(shape_titles, R, "shape_titles", lambda i: f"shape {i + 1}")
    pose_titles = _titles(pose_titles, C, "pose_titles", lambda i: f"pose {i + 1}")

    window = _Windows(list(shapes) + list(poses) + list(res.reshape(-1, V, 3)), view, scale)
    sheet = _Sheet(R + 1, C + 1, window.shared, title=title, colorbar=errors is not None)
    corner = sheet.panel(0, 0, color="white")
    corner.text(0.5, 0.5, "rows: shape\ncolumns: pose\ncell: shape of its row\nin pose of its column",
                transform=corner.transAxes, ha="center", va="center", fontsize=7.5, color="0.25")
    _hide_frame(corner)
    for c in range(C):
        render_mesh(poses[c], f, sheet.panel(0, c + 1, pose_titles[c]), view, color=SOURCE_COLOR,
                    window=window(poses[c]), background=MARGIN_COLOR)
    vmax = None
    if errors is not None:
        # The 99th percentile, not the maximum: one wild vertex would wash every other cell out.
        vmax = float(vmax_mm) if vmax_mm is not None else max(float(np.percentile(errors, 99)), 1e-6)
    mappable = None
    for r in range(R):
        render_mesh(shapes[r], f, sheet.panel(r + 1, 0, shape_titles[r]), view, color=SOURCE_COLOR,
                    window=window(shapes[r]), background=MARGIN_COLOR)
        for c in range(C):
            caption = None if errors is None else f"{errors[r, c].mean():.1f} mm"
            drawn = render_mesh(res[r, c], f, sheet.panel(r + 1, c + 1, caption), view,
                                vertex_values=None if errors is None else errors[r, c], vmin=0.0, vmax=vmax,
                                window=window(res[r, c]))
            mappable = drawn.mappable or mappable
    if mappable is not None:
        sheet.colorbar(mappable, "per-vertex error (mm)", "max" if float(errors.max()) > vmax else "neither")
    return sheet.save(path)


def _hide_frame(ax) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def interpolation_strip(meshes, faces, path, label=None, *, step_labels=None, title: str | None = None,
                        view=None, scale: str = "shared") -> Path:
    """The paper's Fig. 6: meshes along a latent path, endpoints in the source colour.

    Args:
        meshes: ``(S, V, 3)`` one row, or ``(rows, S, V, 3)`` several (e.g. a shape-interpolation row
            and a pose-interpolation row).
        faces: ``(F, 3)`` shared topology.
        path: the PNG to write (parent folders are created; written atomically).
        label: a caption for the row (a string), or one per row (a sequence), shown at the left.
        step_labels: ``S`` captions under the panels (default ``t = 0.00 ... 1.00``).
        title: a line above the strip.
        view: a :class:`View` or preset name (default the quadruped's).
        scale: ``"shared"`` (default): every panel at one metric scale, so sizes compare;
            ``"each"``: every mesh fills its panel.

    Returns:
        ``path`` as a ``Path``. All panels share one metric scale.
    """
    view = _resolve_view(view)
    a = _array(meshes, "meshes")
    if a.ndim == 3:
        a = a[None]
    m = _meshes(a, "meshes", (None, None))
    rows, S, V = m.shape[0], m.shape[1], m.shape[2]
    f = _faces(faces, V)
    if label is None or isinstance(label, str):
        labels = [label or ""] * rows if rows == 1 or label is None else [label] + [""] * (rows - 1)
    else:
        labels = _titles(label, rows, "label", lambda i: "")
    steps = _titles(step_labels, S, "step_labels", lambda i: f"t = {i / max(S - 1, 1):.2f}")
    window = _Windows(list(m.reshape(-1, V, 3)), view, scale)
    left = 0.08 + (0.35 if any(labels) else 0.0)
    sheet = _Sheet(rows, S, window.shared, title=title, left=left)
    for r in range(rows):
        for s in range(S):
            ax = sheet.panel(r, s, steps[s])
            end = s in (0, S - 1)
            render_mesh(m[r, s], f, ax, view, color=SOURCE_COLOR if end else RESULT_COLOR,
                        window=window(m[r, s]))
            if s == 0 and labels[r]:
                ax.text(-0.08, 0.5, labels[r], transform=ax.transAxes, rotation=90, ha="right", va="center",
                        fontsize=9, clip_on=False)
    return sheet.save(path)


def retrieval_rows(queries, results, faces, path, distances=None, *, query_titles=None,
                   title: str | None = None, view=None, scale: str = "shared") -> Path:
    """The paper's Fig. 4: each row a query (source colour) then its ``K`` nearest meshes.

    Args:
        queries: ``(Q, V, 3)`` query meshes.
        results: ``(Q, K, V, 3)`` retrieved meshes, nearest first.
        faces: ``(F, 3)`` shared topology.
        path: the PNG to write (parent folders are created; written atomically).
        distances: optional ``(Q, K)`` code distances, printed under the results.
        query_titles: ``Q`` captions for the queries (default "query q").
        title: a line above the rows (e.g. "nearest by shape code").
        view: a :class:`View` or preset name (default the quadruped's).
        scale: ``"shared"`` (default): every panel at one metric scale, so sizes compare;
            ``"each"``: every mesh fills its panel.

    Returns:
        ``path`` as a ``Path``. All panels share one metric scale.
    """
    view = _resolve_view(view)
    q = _meshes(queries, "queries", (None,))
    Q, V = q.shape[0], q.shape[1]
    res = _meshes(results, "results", (Q, None), V)
    K = res.shape[1]
    f = _faces(faces, V)
    d = None
    if distances is not None:
        d = _array(distances, "distances")
        if d.shape != (Q, K):
            raise ValueError(f"distances: expected shape ({Q}, {K}), got {d.shape}")
        if not np.all(np.isfinite(d)):
            raise ValueError("distances: contains NaN or inf")
    query_titles = _titles(query_titles, Q, "query_titles", lambda i: f"query {i + 1}")
    window = _Windows(list(q) + list(res.reshape(-1, V, 3)), view, scale)
    sheet = _Sheet(Q, K + 1, window.shared, title=title)
    sheet.gap = 0.06
    for i in range(Q):
        render_mesh(q[i], f, sheet.panel(i, 0, query_titles[i]), view, color=SOURCE_COLOR, window=window(q[i]),
                    background=MARGIN_COLOR)
        for k in range(K):
            caption = f"#{k + 1}" + ("" if d is None else f"  d = {d[i, k]:.3g}")
            render_mesh(res[i, k], f, sheet.panel(i, k + 1, caption), view, window=window(res[i, k]))
    return sheet.save(path)


# --------------------------------------------------------------------------------------------------
# training curves
# --------------------------------------------------------------------------------------------------
_CURVES = (("loss", "total", "0.1"), ("loss_cross", "cross-consistency", "tab:blue"),
           ("loss_self", "self-consistency", "tab:orange"))


def _read_metrics(path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such metrics file")
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{n}: not a JSON line ({exc.msg})") from None
        if not isinstance(record, dict) or "epoch" not in record or "loss" not in record:
            raise ValueError(f"{path}:{n}: expected an object with 'epoch' and 'loss'")
        records.append(record)
    if not records:
        raise ValueError(f"{path}: no epochs recorded")
    return records


def training_curves(metrics_jsonl_path, path, *, title: str | None = None) -> Path:
    """Plot a run's losses per epoch (and held-out pose-transfer error, if recorded).

    Args:
        metrics_jsonl_path: ``metrics.jsonl`` written by ``warpshape-train``: one JSON object per line
            with ``epoch``, ``loss``, ``loss_cross``, ``loss_self`` (L1, metres), ``seconds`` and
            optionally ``val_pose_transfer_mm``.
        path: the PNG to write (parent folders are created; written atomically).
        title: a line above the plot (default: the run folder's name).

    Returns:
        ``path`` as a ``Path``.
    """
    from matplotlib.figure import Figure

    records = _read_metrics(metrics_jsonl_path)
    epochs = np.array([float(r["epoch"]) for r in records])
    val = [(float(r["epoch"]), float(r["val_pose_transfer_mm"])) for r in records
           if r.get("val_pose_transfer_mm") is not None]
    fig = Figure(figsize=(9.0 if val else 5.0, 3.4), dpi=DPI, facecolor="white")
    axes = fig.subplots(1, 2 if val else 1, squeeze=False)[0]
    ax = axes[0]
    from matplotlib.ticker import MaxNLocator

    positive = True
    for key, name, colour in _CURVES:
        ys = np.array([float(r[key]) if r.get(key) is not None else np.nan for r in records])
        if np.all(np.isnan(ys)):
            continue
        positive &= bool(np.nanmin(ys) > 0)
        ax.plot(epochs, ys, marker="o" if len(epochs) < 30 else None, ms=3, lw=1.5, color=colour, label=name)
    finite = [y for key, _, _ in _CURVES for r in records if (y := r.get(key)) is not None]
    # A log axis only pays when the losses span more than a decade; otherwise it hides the changes.
    if positive and finite and max(finite) / min(finite) > 10:
        ax.set_yscale("log")
    for a in axes:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("L1 loss (m)")
    ax.set_title("training losses", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, frameon=False)
    if val:
        ve, vm = np.array(val).T
        axes[1].plot(ve, vm, marker="o" if len(ve) < 30 else None, ms=3, lw=1.5, color="tab:green")
        axes[1].set_xlabel("epoch")
        axes[1].set_ylabel("pose-transfer error (mm)")
        axes[1].set_title(f"held-out pose transfer (last {vm[-1]:.1f} mm)", fontsize=10)
        axes[1].grid(True, alpha=0.3)
    seconds = sum(float(r.get("seconds", 0.0) or 0.0) for r in records)
    name = title if title is not None else Path(metrics_jsonl_path).resolve().parent.name
    fig.suptitle(f"{name}: {len(records)} epochs, {seconds / 60:.1f} min", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------------------------------
# the command line
# --------------------------------------------------------------------------------------------------
_EPILOG = """examples:
  warpshape-render a.obj b.ply c.off -o row.png
  warpshape-render --curves runs/smal/metrics.jsonl -o curves.png
  warpshape-render --checkpoint runs/smal/checkpoint.pt --grid 4 -o grid.png
"""


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="warpshape-render",
        description="Shaded PNG pictures of meshes (headless): a row of mesh files, a run's training "
                    "curves, or a pose-transfer grid from a trained checkpoint. Give exactly one of "
                    "MESH files, --curves or --checkpoint.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("meshes", nargs="*", metavar="MESH",
                   help="mesh files (.obj, .ply, .off) to draw side by side at one scale")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="the PNG to write")
    p.add_argument("--curves", metavar="METRICS.jsonl", help="plot the losses of a warpshape-train run")
    p.add_argument("--checkpoint", metavar="CK",
                   help="a warpshape-train checkpoint.pt (or its folder): draw a pose-transfer grid")
    p.add_argument("--grid", type=int, default=4, metavar="N",
                   help="with --checkpoint: N shape sources x N pose sources (default 4)")
    p.add_argument("--split", default="test", choices=("test", "train", "all"),
                   help="with --checkpoint: the split the grid's meshes come from (default test); shape "
                        "rows are topped up from the other split when it has fewer than N subjects")
    p.add_argument("--no-error", action="store_true",
                   help="with --checkpoint: plain colours even where the dataset can build the true meshes "
                        "(default: colour by per-vertex error in mm)")
    p.add_argument("--view", default=None, metavar="PRESET",
                   help=f"camera preset ({', '.join(VIEWS)}); default: the checkpoint's dataset, else smal")
    p.add_argument("--azimuth", type=float, default=None,
                   help="degrees about the up axis: 0 the model's left side, 90 its front")
    p.add_argument("--elevation", type=float, default=None, help="degrees above the ground (-90..90)")
    p.add_argument("--up", default=None, help="the meshes' up axis: x, y, z, -x, -y or -z")
    p.add_argument("--forward", default=None, help="the meshes' forward axis (perpendicular to --up)")
    p.add_argument("--scale", default="shared", choices=("shared", "each"),
                   help="shared (default): all panels at one metric scale, so sizes compare; "
                        "each: every mesh fills its panel")
    p.add_argument("--titles", default=None, metavar="A,B,...",
                   help="comma-separated captions for the MESH files (default their file names)")
    p.add_argument("--title", default=None, help="a line above the picture")
    return p


def _view_from(args, default: str) -> View:
    base = _resolve_view(args.view or default)
    view = View(
        azimuth=base.azimuth if args.azimuth is None else args.azimuth,
        elevation=base.elevation if args.elevation is None else args.elevation,
        up=base.up if args.up is None else args.up,
        forward=base.forward if args.forward is None else args.forward,
    )
    view.basis()  # reject a bad axis or angle before any work
    return view


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    modes = [bool(args.meshes), args.curves is not None, args.checkpoint is not None]
    if sum(modes) != 1:
        parser.error("give exactly one of: MESH files, --curves METRICS.jsonl, --checkpoint CK")
    if not args.output.lower().endswith(".png"):
        parser.error(f"--output must end in .png, got {args.output!r}")
    if args.grid < 1 or args.grid > 12:
        parser.error(f"--grid must be between 1 and 12, got {args.grid}")
    try:
        _view_from(args, "smal")  # a bad --view, axis or angle fails here, before any loading
    except ValueError as exc:
        parser.error(str(exc))
    try:
        if args.curves is not None:
            out = training_curves(args.curves, args.output, title=args.title)
        elif args.checkpoint is not None:
            out = _checkpoint_grid(args)
        else:
            out = _mesh_files(args)
    except ValueError as exc:
        parser.error(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    print(out)
    return 0


def _mesh_files(args) -> Path:
    from .mesh import load_mesh

    view = _view_from(args, "smal")
    titles = args.titles.split(",") if args.titles is not None else [Path(m).name for m in args.meshes]
    if len(titles) != len(args.meshes):
        raise ValueError(f"--titles: {len(titles)} titles for {len(args.meshes)} meshes")
    meshes = [load_mesh(m) for m in args.meshes]
    return mesh_row(meshes, args.output, titles, view=view, title=args.title, scale=args.scale)


def _pick_subjects(ds, n: int) -> list[int]:
    """One mesh index per subject, for up to ``n`` subjects in order of first appearance."""
    _, first = np.unique(ds.subjects, return_index=True)
    return [int(i) for i in np.sort(first)[:n]]


def _subject_name(ds, i: int) -> str:
    subject = int(ds.subjects[i])
    if ds.families is not None and len(ds.family_names):
        return f"{ds.family_names[int(ds.families[i])]} {subject}"
    if ds.subject_names and subject < len(ds.subject_names):
        return str(ds.subject_names[subject])
    return f"subject {subject}"


def _checkpoint_grid(args) -> Path:
    import torch

    from .checkpoint import read_checkpoint
    from .datasets import load
    from .model import load_model

    path = Path(args.checkpoint)
    info = read_checkpoint(path).get("dataset") or {}
    if "name" not in info:
        raise ValueError(f"{path}: the checkpoint does not say which dataset it was trained on")
    name, options = info["name"], dict(info.get("options") or {})
    view = _view_from(args, name if str(name).lower() in VIEWS else "smal")
    model = load_model(path)
    ds = load(name, split=args.split, **options)
    if ds.num_vertices != model.num_vertices:
        raise ValueError(f"{path}: the model has {model.num_vertices} vertices, the dataset {ds.num_vertices}")
    n = args.grid

    # Shape rows: one mesh per subject; pose columns: meshes of the split spread over it.
    rows = [(ds, i) for i in _pick_subjects(ds, n)]
    if len(rows) < n and args.split != "all":
        other = load(name, split="train" if args.split == "test" else "test", **options)
        extra = _pick_subjects(other, n - len(rows))
        rows += [(other, i) for i in extra]
        print(f"warpshape-render: the {args.split} split has {len(rows) - len(extra)} subject(s); "
              f"{len(extra)} shape row(s) come from the {'train' if args.split == 'test' else 'test'} split",
              file=sys.stderr)
    cols = [int(i) for i in np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(int)]
    cols = list(dict.fromkeys(cols))
    shapes = np.stack([d.vertices[i] for d, i in rows]).astype(np.float32)
    poses = ds.vertices[cols].astype(np.float32)
    R, C = len(shapes), len(poses)
    with torch.no_grad():
        a = torch.from_numpy(np.repeat(shapes, C, axis=0))
        b = torch.from_numpy(np.tile(poses, (R, 1, 1)))
        results = model.transfer(a, b).cpu().numpy().reshape(R, C, -1, 3)

    truth = None
    parametric = all(d.parametric and d.shape_params is not None for d, _ in rows) and ds.pose_params is not None
    if parametric and not args.no_error:
        sp = np.stack([d.shape_params[i] for d, i in rows])
        truth = ds.generate(np.repeat(sp, C, axis=0), np.tile(ds.pose_params[cols], (R, 1)))
        truth = truth.reshape(R, C, -1, 3)
    title = args.title or f"pose transfer, {path.parent.name or path.name} ({ds.name})"
    return pose_transfer_grid(
        shapes, poses, results, ds.faces, args.output,
        shape_titles=[f"{_subject_name(d, i)} ({d.split})" for d, i in rows],
        pose_titles=[f"{_subject_name(ds, i)}, mesh {i}" for i in cols],
        title=title, ground_truth=truth, view=view, scale=args.scale)


if __name__ == "__main__":
    sys.exit(main())
