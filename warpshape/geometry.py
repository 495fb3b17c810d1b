"""Triangle-mesh geometry that owes nothing to one model: marching tetrahedra, the cotangent Laplacian,
tangential relaxation and bone-heat skinning weights.

warpshape's quadruped (:mod:`warpshape.datasets.quadruped`) builds its template and skinning with them;
they work on any mesh. Plain NumPy/SciPy in float64.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph  # noqa: F401  (sp.csgraph)
import scipy.sparse.linalg as spla

from .mesh import Template

__all__ = ["marching_tetrahedra", "cotangent_laplacian", "relax_tangentially", "bone_heat_weights", "clean_faces",
           "face_areas"]


# The six tetrahedra of the Kuhn (Freudenthal) split of a unit cube: walking from corner 000 to 111
# along the axes in each of the 6 orders. Adjacent cubes split their shared faces the same way, so the
# tetrahedra form a conforming mesh and the piecewise-linear isosurface is closed and manifold.
def _kuhn_tets() -> np.ndarray:
    tets = []
    for perm in permutations(range(3)):
        c = np.zeros(3, dtype=np.int64)
        corners = [c.copy()]
        for axis in perm:
            c[axis] += 1
            corners.append(c.copy())
        tets.append(corners)
    return np.array(tets)  # (6, 4, 3)


def marching_tetrahedra(values: np.ndarray, origin, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Polygonise the zero level set of a sampled scalar field (negative inside).

    Args:
        values: ``(nx, ny, nz)`` float64 field at grid nodes; must be positive on the grid's boundary.
        origin: ``(3,)`` position of node ``(0, 0, 0)`` (m).
        cell: grid spacing (m).
    Returns:
        vertices ``(V, 3)`` float64 and faces ``(F, 3)`` int64 of a closed triangle mesh, outward facing.
    """
    # Keep nodes off the surface by a margin (a tenth of a cell): otherwise several grid edges cut the
    # surface at one node and give coincident vertices and slivers that simplification chokes on.
    margin = 0.1 * cell
    values = np.where(np.abs(values) < margin, np.where(values < 0, -margin, margin), values)
    nx, ny, nz = values.shape
    flat = values.ravel()
    idx = np.arange(flat.size).reshape(nx, ny, nz)
    inside = values < 0
    # active cubes: corners not all on one side
    corner_inside = [inside[i : nx - 1 + i, j : ny - 1 + j, k : nz - 1 + k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    any_in = np.logical_or.reduce(corner_inside)
    all_in = np.logical_and.reduce(corner_inside)
    cubes = np.argwhere(any_in & ~all_in)  # (C, 3)
    tets = _kuhn_tets()  # (6, 4, 3)
    corners = cubes[:, None, None, :] + tets[None]  # (C, 6, 4, 3)
    nodes = idx[corners[..., 0], corners[..., 1], corners[..., 2]].reshape(-1, 4)  # (T, 4)
    ins = flat[nodes] < 0
    count = ins.sum(axis=1)
    cut = (count > 0) & (count < 4)  # tetrahedra the surface passes through
    nodes, ins, count = nodes[cut], ins[cut], count[cut]
    # inside corners first (stable), so each case has a fixed layout
    order = np.argsort(~ins, axis=1, kind="stable")
    n = np.take_along_axis(nodes, order, axis=1)

    def edge(a, b):  # global key of the grid edge between nodes a and b
        return np.minimum(a, b) * flat.size + np.maximum(a, b)

    tris, refs = [], []  # refs: one outside node per triangle, to orient it
    one = count == 1  # corner 0 inside
    tris.append(np.stack([edge(n[one, 0], n[one, 1]), edge(n[one, 0], n[one, 2]), edge(n[one, 0], n[one, 3])], 1))
    refs.append(n[one, 1])
    three = count == 3  # corner 3 outside
    tris.append(np.stack([edge(n[three, 3], n[three, 0]), edge(n[three, 3], n[three, 1]), edge(n[three, 3], n[three, 2])], 1))
    refs.append(n[three, 3])
    two = count == 2  # corners 0, 1 inside; the quad a-c, a-d, b-d, b-c
    a, b, c, d = (n[two, i] for i in range(4))
    tris.append(np.stack([edge(a, c), edge(a, d), edge(b, d)], 1))
    refs.append(c)
    tris.append(np.stack([edge(a, c), edge(b, d), edge(b, c)], 1))
    refs.append(c)
    keys = np.concatenate(tris)
    ref = np.concatenate(refs)
    uniq, faces = np.unique(keys.ravel(), return_inverse=True)
    faces = faces.reshape(-1, 3).astype(np.int64)
    na, nb = uniq // flat.size, uniq % flat.size
    fa, fb = flat[na], flat[nb]
    t = fa / (fa - fb)
    coords = lambda m: np.stack(np.unravel_index(m, (nx, ny, nz)), axis=-1).astype(np.float64)  # noqa: E731
    verts = np.asarray(origin) + cell * (coords(na) + t[:, None] * (coords(nb) - coords(na)))
    p = verts[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    out = np.asarray(origin) + cell * coords(ref)
    flip = np.einsum("fk,fk->f", normal, out - p.mean(axis=1)) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces


def relax_tangentially(vertices: np.ndarray, faces: np.ndarray, iterations: int, step: float) -> np.ndarray:
    """Tangential Laplacian relaxation: rounder triangles, the surface where it was.

    Each pass moves every vertex ``step`` of the way towards the centroid of its one-ring, minus the
    normal component of that move, so triangles become rounder while the surface stays where it is (to
    second order); slivers (those quadric simplification leaves) even out.

    Args:
        vertices: ``(V, 3)`` float64; faces: ``(F, 3)`` int64, every vertex in some face.
        iterations: passes; step: fraction of the move per pass, in ``(0, 1]``.
    Returns:
        ``(V, 3)`` float64 relaxed positions (a new array).
    """
    A = Template.from_faces(faces, len(vertices)).adjacency()
    inv_deg = 1.0 / np.asarray(A.sum(axis=1)).ravel()
    v = np.array(vertices, dtype=np.float64)
    for _ in range(int(iterations)):
        p = v[faces]
        fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # area-weighted face normals
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, faces[:, k], fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        move = (A @ v) * inv_deg[:, None] - v
        move -= np.einsum("vk,vk->v", move, vn)[:, None] * vn
        v += step * move
    return v


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray):
    """The cotangent Laplacian of a triangle mesh and its lumped vertex areas.

    Args:
        vertices: ``(V, 3)`` float64 positions (any length unit); faces: ``(F, 3)`` int64.
    Returns:
        ``(L, mass)``: ``L`` a SciPy CSR ``(V, V)`` float64 stiffness matrix, symmetric and positive
        semi-definite, ``L_ij = -(cot a_ij + cot b_ij) / 2`` for an edge ``ij`` (the angles opposite it)
        and rows summing to 0, dimensionless; ``mass`` ``(V,)`` float64, a third of the area of the faces
        around each vertex (squared units).
    """
    p = vertices[faces]
    rows, cols, vals = [], [], []
    for k in range(3):  # the angle at corner k weighs the opposite edge (k+1, k+2)
        a, b = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        cot = np.einsum("fk,fk->f", a, b) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1), 1e-12)
        i, j = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    n = len(vertices)
    W = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    L = sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    area = face_areas(vertices, faces)
    mass = np.zeros(n)
    for k in range(3):
        np.add.at(mass, faces[:, k], area / 3.0)
    return L, mass



def bone_heat_weights(vertices: np.ndarray, faces: np.ndarray, nearest: np.ndarray, distance: np.ndarray,
                      num_bones: int, heat: float = 1.0, cutoff: float = 0.0) -> np.ndarray:
    """Skinning weights by bone heat (Baran and Popovic, "Automatic rigging and animation of 3D
    characters", 2007).

    Each vertex is attached to its nearest bone with heat ``H = heat / d^2`` (``d`` its distance to
    that bone, at least 1e-3), and the weights diffuse over the surface: ``(L + M H) w_s = M H
    [nearest = s]`` with the cotangent Laplacian ``L`` and lumped areas ``M``
    (:func:`cotangent_laplacian`). Smooth across joints, local elsewhere, and following the surface
    rather than straight-line distance.

    Args:
        vertices: ``(V, 3)`` float64 (m); faces: ``(F, 3)`` int64 of a connected mesh.
        nearest: ``(V,)`` int64 the bone each vertex is attached to, in ``[0, num_bones)``.
        distance: ``(V,)`` float64 its distance to that bone (m).
        num_bones: ``S``; heat: the attachment's strength (Baran and Popovic use 1; lower spreads the
            weights wider); cutoff: weights below it are dropped before the rows are normalised.
    Returns:
        ``(V, S)`` float64 weights, non-negative, rows summing to 1.
    """
    L, mass = cotangent_laplacian(vertices, faces)
    h = mass * heat / np.maximum(distance, 1e-3) ** 2
    rhs = np.zeros((len(vertices), int(num_bones)))
    rhs[np.arange(len(vertices)), nearest] = h
    w = spla.splu((L + sp.diags(h)).tocsc()).solve(rhs)
    w = np.clip(w, 0.0, None)
    w[w < cutoff] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The area of each triangle.

    Args:
        vertices: ``(V, 3)`` float64; faces: ``(F, 3)`` int64.

    Returns:
        ``(F,)`` float64, in the vertices' units squared (torch, per vertex:
        :func:`~warpshape.surface.vertex_areas`).
    """
    v, f = vertices, faces
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def clean_faces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, dict]:
    """The faces of a mesh as scanners and simplifiers leave it, less those that are no surface.

    Removes faces that repeat a vertex or have no area, and every copy of a face but the first (in
    either orientation); keeps what closest-point fitting needs no cleaner: edges in more than two faces
    (fins), boundaries (holes), several components.

    Args:
        vertices: ``(V, 3)`` float; faces: ``(F, 3)`` int64 (indices checked by the caller).

    Returns:
        ``(faces (F', 3) int64, found)``, ``found`` counting ``degenerate`` and ``duplicate`` faces
        removed, ``fin_edges`` (edges in more than two faces), ``boundary_edges`` and ``components``
        (connected through shared vertices) of what is kept.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    repeats = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area2 = 2.0 * face_areas(v, f)  # exactly the cross product's norm: the halving and doubling are exact
    scale = max(float(np.ptp(v, axis=0).max()), np.finfo(np.float64).tiny) if len(v) else 1.0
    flat = area2 <= 1e-12 * scale**2
    degenerate = repeats | flat
    f = f[~degenerate]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    duplicate = len(f) - len(first)
    f = f[np.sort(first)]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    used = np.unique(f)
    adjacency = sp.coo_matrix((np.ones(2 * len(e)), (np.concatenate([e[:, 0], e[:, 1]]),
                                                     np.concatenate([e[:, 1], e[:, 0]]))), shape=(len(v), len(v)))
    _, label = sp.csgraph.connected_components(adjacency, directed=False)
    found = dict(degenerate=int(degenerate.sum()), duplicate=int(duplicate), fin_edges=int((counts > 2).sum()),
                 boundary_edges=int((counts == 1).sum()), components=int(len(np.unique(label[used]))))
    return f, found
