"""Mesh files as a trained model takes them: in its template's topology, centred, in metres.

A mesh of the template's topology (same vertex count and faces, in the same order) is centred and used
as it is. Any other triangle mesh is registered onto the template (:func:`warpshape.register.register`)
and its registered template, in the model's frame, stands in for it.
"""

from __future__ import annotations

import numpy as np

from . import messages
from .mesh import has_template_topology, load_mesh
from .units import SIZE_RATIO_LIMIT, mesh_size, scale_advice

__all__ = ["as_model_mesh", "read_model_mesh", "read_template_mesh", "warn_if_out_of_scale"]


def read_template_mesh(path, model, scale: float = 1.0) -> np.ndarray:
    """Read a mesh that must share ``model``'s template topology; return it centred, ``(V, 3)`` float32
    in metres (``scale``: factor from the file's units to metres).

    Raises:
        ValueError: naming the file, if it is unreadable or its vertex count or faces differ from the
            template's (registered meshes share one topology).
    """
    v, f = load_mesh(path)
    expect_v, expect_f = model.num_vertices, model.faces.cpu().numpy()
    if len(v) != expect_v:
        raise ValueError(f"{path}: has {len(v)} vertices; the model's template has {expect_v} "
                         f"(meshes must be registered to the template: same vertices, same faces)")
    if not has_template_topology(v, f, model):
        raise ValueError(f"{path}: its faces differ from the model's template ({len(expect_f)} faces); "
                         "meshes must be registered to the template")
    v = v * np.float32(scale)
    return v - v.mean(axis=0, keepdims=True)


def warn_if_out_of_scale(model, meshes: np.ndarray, names, scale: float = 1.0) -> None:
    """Warn once (:func:`warpshape.messages.warn`) if meshes ``(N, V, 3)`` (metres after ``scale``) are
    over :data:`~warpshape.units.SIZE_RATIO_LIMIT` times larger or smaller than ``model``'s training
    meshes (its template, their mean; sizes by :func:`~warpshape.units.mesh_size`), naming the first
    such file and the ``--scale`` that would fit: a model trained in metres reads millimetres as a giant
    and answers nonsense without complaint."""
    reference = float(mesh_size(model.template.detach().cpu().numpy()))
    sizes = mesh_size(meshes)
    off = np.flatnonzero((sizes > SIZE_RATIO_LIMIT * reference) | (sizes < reference / SIZE_RATIO_LIMIT))
    if not off.size or not reference > 0:
        return
    i = int(off[0])
    ratio = sizes[i] / reference
    more = f" (and {off.size - 1} more)" if off.size > 1 else ""
    messages.warn(f"{names[i]}{more}: {ratio:.3g}x the size of the meshes the model was trained on (robust radius "
                  f"{sizes[i]:.4g} against {reference:.4g} m); the model works in metres: "
                  f"{scale_advice(ratio, scale)}")


def as_model_mesh(vertices: np.ndarray, faces: np.ndarray, model, *, name, scale: float = 1.0, up=None,
                  model_up: str = "y", config=None, oriented: bool = False):
    """A mesh as the model takes it: ``(V, 3)`` float32 in the model's frame, and how it was made.

    Args:
        vertices: ``(N, 3)`` float, in the units ``scale`` turns into metres; faces: ``(F, 3)`` int.
        name: the mesh's file (or a label) for messages.
        up, model_up, config, oriented: as for :func:`~warpshape.register.register` (used for meshes of
            another topology only).

    Returns:
        ``(mesh, registration)``: the ``(V, 3)`` float32 mesh (centred, metres) and the
        :class:`~warpshape.register.Registration`, ``None`` for a mesh of the template's topology.

    Raises:
        ValueError: naming ``name``, for a mesh the registration refuses or whose registration fails.
    """
    from .register import register

    if has_template_topology(vertices, faces, model):
        v = vertices * np.float32(scale)
        return v - v.mean(axis=0, keepdims=True), None
    try:
        reg = register(model, vertices, faces, scale=scale, up=up, model_up=model_up, config=config, oriented=oriented)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    if reg.failed:
        raise ValueError(f"{name}: its registration onto the model's template failed: {reg.failed}")
    for note in reg.notes:
        messages.note(f"{name}: {note}")
    return reg.canonical, reg


def read_model_mesh(path, model, scale: float = 1.0, up=None, model_up="y", config=None, oriented: bool = False):
    """:func:`as_model_mesh` of the mesh file ``path`` (``.obj``, ``.ply``, ``.off``).

    Raises:
        ValueError: naming the file, for an unreadable mesh or one the registration refuses.
    """
    v, f = load_mesh(path)
    return as_model_mesh(v, f, model, name=path, scale=scale, up=up, model_up=model_up, config=config,
                         oriented=oriented)
