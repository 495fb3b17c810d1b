"""warpshape.geometry against independent references: the sphere a field encloses, the Dirichlet energy
of piecewise-linear functions, and what bone heat must give on a two-bone tube."""

from __future__ import annotations

import numpy as np
import trimesh

from warpshape.geometry import bone_heat_weights, cotangent_laplacian, marching_tetrahedra, relax_tangentially


def test_marching_tetrahedra_sphere():
    axis = np.linspace(-1.5, 1.5, 41)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    v, f = marching_tetrahedra(np.sqrt(x**2 + y**2 + z**2) - 1.0, (-1.5, -1.5, -1.5), axis[1] - axis[0])
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.is_winding_consistent and len(m.split(only_watertight=False)) == 1
    assert abs(m.volume - 4 / 3 * np.pi) < 0.02 * 4 / 3 * np.pi  # outward facing, the right size
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=0.01)


def _dirichlet_energy(v: np.ndarray, f: np.ndarray, u: np.ndarray) -> float:
    """``int |grad u|^2`` of the piecewise-linear ``u``, face by face from its gradient (no Laplacian)."""
    p = v[f]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    du = np.stack([u[f[:, 1]] - u[f[:, 0]], u[f[:, 2]] - u[f[:, 0]]], 1)  # (F, 2)
    total = 0.0
    for k in range(len(f)):
        basis = np.stack([e1[k], e2[k]], 1)  # (3, 2): the gradient lies in the face's plane
        g = basis @ np.linalg.solve(basis.T @ basis, du[k])
        total += 0.5 * np.linalg.norm(np.cross(e1[k], e2[k])) * (g @ g)
    return total


def test_cotangent_laplacian_is_the_dirichlet_energy_of_linear_elements():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    v = np.asarray(mesh.vertices) * rng.uniform(0.8, 1.2, (1, 3))  # an ellipsoid: angles of all kinds
    f = np.asarray(mesh.faces, dtype=np.int64)
    L, mass = cotangent_laplacian(v, f)
    assert L.shape == (len(v), len(v))
    np.testing.assert_allclose((L - L.T).toarray(), 0.0, atol=1e-12)
    np.testing.assert_allclose(L @ np.ones(len(v)), 0.0, atol=1e-10)  # constants cost nothing
    for _ in range(3):
        u = rng.standard_normal(len(v))
        np.testing.assert_allclose(u @ (L @ u), _dirichlet_energy(v, f, u), rtol=1e-10)
    np.testing.assert_allclose(mass.sum(), trimesh.Trimesh(v, f, process=False).area, rtol=1e-12)
    assert (mass > 0).all()


def _tube(rings: int = 40, sections: int = 16, radius: float = 0.1):
    """An open tube along x from -1 to 1: ``rings`` rings of ``sections`` vertices, none at x = 0."""
    xs = -1.0 + (np.arange(rings) + 0.5) * 2.0 / rings
    a = 2 * np.pi * np.arange(sections) / sections
    v = np.stack([np.repeat(xs, sections), np.tile(radius * np.cos(a), rings), np.tile(radius * np.sin(a), rings)], 1)
    f = []
    for i in range(rings - 1):
        for j in range(sections):
            p, q = i * sections + j, i * sections + (j + 1) % sections
            f += [[p, q, q + sections], [p, q + sections, p + sections]]
    return v, np.array(f, dtype=np.int64)


def test_bone_heat_weights_on_a_tube_of_two_bones():
    # Bone 0 along x < 0, bone 1 along x > 0, the joint at x = 0; the tube is symmetric about it.
    v, f = _tube()
    nearest = (v[:, 0] > 0).astype(np.int64)
    distance = np.linalg.norm(v[:, 1:], axis=1)
    w = bone_heat_weights(v, f, nearest, distance, 2, heat=1.0, cutoff=1e-4)
    assert w.shape == (len(v), 2) and (w >= 0).all()
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    ends = np.abs(v[:, 0]) > 0.8
    np.testing.assert_allclose(w[ends, 0], (v[ends, 0] < 0).astype(float), atol=1e-3)  # far ends: one bone
    mirror = np.lexsort((v[:, 2], v[:, 1], -v[:, 0]))  # vertex (x, y, z) -> (-x, y, z)
    order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
    np.testing.assert_allclose(w[order, 0], w[mirror, 1], atol=1e-9)
    ring = w[:, 0].reshape(40, 16)
    np.testing.assert_allclose(ring, ring[:, :1].repeat(16, 1), atol=1e-9)  # the same all round
    profile = ring[:, 0]
    assert (np.diff(profile) <= 0).all() and profile[0] == 1.0 and profile[-1] == 0.0  # falls along x (cut off at the ends)
    assert 0.55 < profile[19] < 0.7 and 0.3 < profile[20] < 0.45  # a blend at the joint, not a step
    wider = bone_heat_weights(v, f, nearest, distance, 2, heat=0.3, cutoff=1e-4)[:, 0].reshape(40, 16)[:, 0]
    assert wider[14] < profile[14] - 0.05  # less heat spreads the blend further from the joint


def test_relaxation_rounds_triangles_and_keeps_the_surface():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64)
    rng = np.random.default_rng(1)
    jitter = rng.normal(0.0, 0.01, v.shape)
    jitter -= np.einsum("vk,vk->v", jitter, v)[:, None] * v  # along the surface only
    rough = v + jitter
    rough /= np.linalg.norm(rough, axis=1, keepdims=True)

    def worst_angle(x):
        return np.degrees(trimesh.Trimesh(x, f, process=False).face_angles.min())

    out = relax_tangentially(rough, f, iterations=10, step=0.5)
    assert worst_angle(out) > worst_angle(rough) + 5
    assert np.abs(np.linalg.norm(out, axis=1) - 1.0).max() < 5e-3  # still the unit sphere
    before = rough.copy()
    relax_tangentially(rough, f, iterations=1, step=0.5)
    np.testing.assert_array_equal(rough, before)  # a new array; the input is left as it was
