"""Drawing one mesh into a matplotlib Axes: flat-shaded triangles, headless.

An orthographic camera (:class:`~warpshape.render.camera.View`), one Lambert key light fixed to the
camera plus a weak head-on fill and a depth cue, the painter's algorithm (faces sorted far to near)
and one ``PolyCollection`` per mesh, with a ground shadow under it. For the 1-10 k faces of warpshape's
meshes this is much faster and cleaner than ``mplot3d``, which sorts and re-projects every polygon
itself. Closed surfaces drop their back faces; open ones are lit two-sided.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from .camera import View, axis_vector, resolve_view
from ..checks import as_array, check_faces, check_meshes
from .style import DPI, ERROR_CMAP, PANEL_COLOR, PANEL_INCHES, RESULT_COLOR

# Lights in camera coordinates (right, up, towards the eye): the key from the upper left, in front.
_KEY = np.array([-0.6, 0.7, 0.4]) / np.linalg.norm([-0.6, 0.7, 0.4])
_AMBIENT, _DIFFUSE, _FILL = 0.22, 0.68, 0.22
_DEPTH_CUE = 0.28  # the farthest faces are this much darker: separates near legs from far ones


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


def fit_window(projected: Sequence[np.ndarray], pad: float = 0.06) -> tuple[float, float]:
    """The (width, height) in metres that fits every projected mesh (camera x, y), with a margin."""
    w = max(float(np.ptp(p[:, 0])) for p in projected)
    h = max(float(np.ptp(p[:, 1])) for p in projected)
    size = max(w, h, 1e-9)
    return w + 2 * pad * size, h + 2 * pad * size


def shadow_points(vertices: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Vertices dropped straight down onto the ground plane under the mesh's lowest point."""
    height = vertices @ up
    return vertices - (height - height.min())[:, None] * up


def screen_points(vertices: np.ndarray, view: View, shadow: bool) -> np.ndarray:
    """Camera (x, y) of everything that will be drawn for this mesh (its shadow included)."""
    pts = view.project(vertices)[:, :2]
    if shadow:
        up = axis_vector(view.up, "view up")
        pts = np.concatenate([pts, view.project(shadow_points(vertices, up))[:, :2]])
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

    view = resolve_view(view)
    v = check_meshes(vertices, "vertices", ())
    f = check_faces(faces, len(v))
    values = None
    if vertex_values is not None:
        values = as_array(vertex_values, "vertex_values")
        if values.shape != (len(v),):
            raise ValueError(f"vertex_values: expected shape ({len(v)},), got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError("vertex_values: contains NaN or inf")
    pts = screen_points(v, view, shadow)
    if window is None:
        window = fit_window([pts])
    if ax is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        aspect = float(np.clip(window[1] / window[0], 0.3, 3.0))
        fig = Figure(figsize=(2 * PANEL_INCHES, 2 * PANEL_INCHES * aspect), dpi=DPI)
        FigureCanvasAgg(fig)  # headless: draw to memory or savefig without choosing a backend
        ax = fig.add_axes((0, 0, 1, 1))

    basis = view.basis()
    up = axis_vector(view.up, "view up")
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
        ground = shadow_points(v, up) @ basis.T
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
    hide_frame(ax)
    return Drawn(ax, mappable)



def hide_frame(ax) -> None:
    """No ticks and no spines: a panel shows its mesh only."""
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
