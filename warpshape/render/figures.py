"""The paper's figures of many meshes, each a function that writes one PNG.

- :func:`pose_transfer_grid` (Fig. 5): rows are shape sources, columns pose sources, cell ``(r, c)``
  the shape of ``r`` in the pose of ``c``; optionally coloured by per-vertex error in mm.
- :func:`interpolation_strip` (Fig. 6): one or more rows of meshes along a latent path.
- :func:`retrieval_rows` (Fig. 4): each query, then its nearest neighbours.
- :func:`mesh_row`: any meshes side by side (each with its own topology).
- :func:`registration_figure`: an input mesh, the template registered onto it, and the input coloured
  by its distance to the registration.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from .camera import resolve_view
from ..checks import as_array, check_faces, check_meshes, check_titles
from .layout import Sheet, Windows
from .raster import hide_frame, render_mesh
from .style import MARGIN_COLOR, RESULT_COLOR, SOURCE_COLOR


def error_mm(results: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-vertex Euclidean distance in mm of ``(..., V, 3)`` meshes in metres: ``(..., V)``."""
    return 1000.0 * np.linalg.norm(results - truth, axis=-1)


def mesh_row(meshes, path, titles=None, *, view=None, color=None, title: str | None = None,
             scale: str = "shared") -> Path:
    """Meshes side by side at one scale; each may have its own topology.

    Args:
        meshes: a sequence of ``(vertices (V_i, 3), faces (F_i, 3))`` pairs, metres.
        path: the PNG to write (parent folders are created; written atomically).
        titles: one caption per mesh (default none).
        view: a :class:`View` or preset name (default the quadruped's).
        color: one colour for all meshes (default warpshape's clay).
        title: a line above the row.
        scale: ``"shared"`` (default): every panel at one metric scale, so sizes compare;
            ``"each"``: every mesh fills its panel.

    Returns:
        ``path`` as a ``Path``.
    """
    view = resolve_view(view)
    if len(meshes) == 0:
        raise ValueError("mesh_row: no meshes")
    checked = []
    for i, item in enumerate(meshes):
        try:
            vertices, faces = item
        except (TypeError, ValueError):
            raise ValueError(f"meshes[{i}]: expected a (vertices, faces) pair") from None
        v = check_meshes(vertices, f"meshes[{i}] vertices", ())
        checked.append((v, check_faces(faces, len(v))))
    titles = check_titles(titles, len(checked), "titles", lambda i: "")
    window = Windows([v for v, _ in checked], view, scale)
    sheet = Sheet(1, len(checked), window.shared, title=title)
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
    view = resolve_view(view)
    shapes = check_meshes(shape_sources, "shape_sources", (None,))
    R, V = shapes.shape[0], shapes.shape[1]
    poses = check_meshes(pose_sources, "pose_sources", (None,), V)
    C = poses.shape[0]
    res = check_meshes(results, "results", (R, C), V)
    f = check_faces(faces, V)
    errors = None
    if ground_truth is not None:
        truth = check_meshes(ground_truth, "ground_truth", (R, C), V)
        errors = error_mm(res, truth)  # (R, C, V)
    shape_titles = check_titles(shape_titles, R, "shape_titles", lambda i: f"shape {i + 1}")
    pose_titles = check_titles(pose_titles, C, "pose_titles", lambda i: f"pose {i + 1}")

    window = Windows(list(shapes) + list(poses) + list(res.reshape(-1, V, 3)), view, scale)
    sheet = Sheet(R + 1, C + 1, window.shared, title=title, colorbar=errors is not None)
    corner = sheet.panel(0, 0, color="white")
    corner.text(0.5, 0.5, "rows: shape\ncolumns: pose\ncell: shape of its row\nin pose of its column",
                transform=corner.transAxes, ha="center", va="center", fontsize=7.5, color="0.25")
    hide_frame(corner)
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
    view = resolve_view(view)
    a = as_array(meshes, "meshes")
    if a.ndim == 3:
        a = a[None]
    m = check_meshes(a, "meshes", (None, None))
    rows, S, V = m.shape[0], m.shape[1], m.shape[2]
    f = check_faces(faces, V)
    if label is None or isinstance(label, str):
        labels = [label or ""] * rows if rows == 1 or label is None else [label] + [""] * (rows - 1)
    else:
        labels = check_titles(label, rows, "label", lambda i: "")
    # A row label runs up the row, whose height is the panels' (short for a long animal): lines of a
    # dozen characters fit the shortest rows drawn.
    labels = [textwrap.fill(t, 12, break_long_words=False, break_on_hyphens=False) if t and "\n" not in t else t
              for t in labels]
    steps = check_titles(step_labels, S, "step_labels", lambda i: f"t = {i / max(S - 1, 1):.2f}")
    window = Windows(list(m.reshape(-1, V, 3)), view, scale)
    left = 0.08 + (0.35 if any(labels) else 0.0)
    sheet = Sheet(rows, S, window.shared, title=title, left=left)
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
    view = resolve_view(view)
    q = check_meshes(queries, "queries", (None,))
    Q, V = q.shape[0], q.shape[1]
    res = check_meshes(results, "results", (Q, None), V)
    K = res.shape[1]
    f = check_faces(faces, V)
    d = None
    if distances is not None:
        d = as_array(distances, "distances")
        if d.shape != (Q, K):
            raise ValueError(f"distances: expected shape ({Q}, {K}), got {d.shape}")
        if not np.all(np.isfinite(d)):
            raise ValueError("distances: contains NaN or inf")
    query_titles = check_titles(query_titles, Q, "query_titles", lambda i: f"query {i + 1}")
    window = Windows(list(q) + list(res.reshape(-1, V, 3)), view, scale)
    sheet = Sheet(Q, K + 1, window.shared, title=title)
    sheet.gap = 0.06
    for i in range(Q):
        render_mesh(q[i], f, sheet.panel(i, 0, query_titles[i]), view, color=SOURCE_COLOR, window=window(q[i]),
                    background=MARGIN_COLOR)
        for k in range(K):
            caption = f"#{k + 1}" + ("" if d is None else f"  d = {d[i, k]:.3g}")
            render_mesh(res[i, k], f, sheet.panel(i, k + 1, caption), view, window=window(res[i, k]))
    return sheet.save(path)


def registration_figure(input_vertices, input_faces, registered_vertices, template_faces, residuals_mm, path, *,
                        title: str | None = None, view=None, vmax_mm: float | None = None) -> Path:
    """A registration in three panels: the input (source colour), the template registered onto it, and the
    input coloured by each vertex's distance to the registered mesh (mm, shared colour bar).

    Args:
        input_vertices: ``(N, 3)`` metres; input_faces: ``(M, 3)``, the input's own topology.
        registered_vertices: ``(V, 3)`` metres, the registered template; template_faces: ``(F, 3)``.
        residuals_mm: ``(N,)`` per input vertex (:attr:`warpshape.register.Registration.residuals_mm`).
        path: the PNG to write (parent folders are created; written atomically).
        title: a line above the panels. view: a :class:`View` or preset name (default the quadruped's).
        vmax_mm: top of the colour scale (default the 99th percentile of the residuals, at least 0.01).

    Returns:
        ``path`` as a ``Path``. The panels share one metric scale.
    """
    view = resolve_view(view)
    v_in = check_meshes(input_vertices, "input_vertices", ())
    f_in = check_faces(input_faces, len(v_in), name="input_faces")
    v_reg = check_meshes(registered_vertices, "registered_vertices", ())
    f_reg = check_faces(template_faces, len(v_reg), name="template_faces")
    res = as_array(residuals_mm, "residuals_mm")
    if res.shape != (len(v_in),) or not np.all(np.isfinite(res)):
        raise ValueError(f"residuals_mm: expected {len(v_in)} finite values, got shape {res.shape}")
    # (a floor of 0.01 mm, so that an exact registration gets a readable scale, not one of 1e-6 mm)
    vmax = float(vmax_mm) if vmax_mm is not None else max(float(np.percentile(res, 99)), 0.01)
    window = Windows([v_in, v_reg], view, "shared")
    sheet = Sheet(1, 3, window.shared, title=title, colorbar=True)
    render_mesh(v_in, f_in, sheet.panel(0, 0, f"input, {len(v_in)} vertices"), view, color=SOURCE_COLOR,
                window=window(v_in), background=MARGIN_COLOR)
    render_mesh(v_reg, f_reg, sheet.panel(0, 1, f"registered template, {len(v_reg)}"), view, color=RESULT_COLOR,
                window=window(v_reg))
    drawn = render_mesh(v_in, f_in, sheet.panel(0, 2, f"residual: mean {res.mean():.1f} mm, p90 "
                                                      f"{np.percentile(res, 90):.1f}"),
                        view, vertex_values=res, vmin=0.0, vmax=vmax, window=window(v_in))
    sheet.colorbar(drawn.mappable, "distance to the registration (mm)", "max" if float(res.max()) > vmax else "neither")
    return sheet.save(path)
