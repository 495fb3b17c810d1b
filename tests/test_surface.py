"""Closest points through Warp's BVH against a brute-force NumPy reference, and the surface quantities."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from warpshape.surface import SurfaceBVH, face_normals, surface_points, vertex_areas, vertex_normals


def closest_on_triangles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """The obvious version: for every point the nearest of the closest points on every triangle
    (Ericson's region tests, vectorised over points x triangles). ``points (N, 3)``, ``tri (F, 3, 3)``."""
    p = points[:, None, :]
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v, w = vb * denom, vc * denom
        out = a + ab * v[..., None] + ac * w[..., None]  # inside the face
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    out = np.where(on_bc[..., None], b + (c - b) * t_bc[..., None], out)
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out = np.where(on_ac[..., None], a + ac * t_ac[..., None], out)
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out = np.where(on_ab[..., None], a + ab * t_ab[..., None], out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)
    dist = np.linalg.norm(out - p, axis=-1)
    k = dist.argmin(1)
    return out[np.arange(len(points)), k]


@pytest.fixture(scope="module")
def bumpy():
    """A closed, bumpy icosphere (162 vertices) and a second, bent copy."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(m.vertices) * (1 + 0.2 * np.sin(3 * np.asarray(m.vertices)[:, :1]))
    bent = v.copy()
    bent[:, 1] += 0.3 * v[:, 0] ** 2
    return np.stack([v, bent]).astype(np.float32), np.asarray(m.faces, dtype=np.int64)


def test_closest_points_match_brute_force(bumpy):
    v, f = bumpy
    rng = np.random.default_rng(0)
    q = rng.normal(0, 1.0, (2, 300, 3)).astype(np.float32)
    bvh = SurfaceBVH(torch.as_tensor(v), f)
    fi, bary = bvh.closest(torch.as_tensor(q))
    assert fi.shape == (2, 300) and fi.dtype == torch.int64 and bary.shape == (2, 300, 3)
    assert bool((fi >= 0).all()) and torch.allclose(bary.sum(-1), torch.ones(2, 300), atol=1e-5)
    assert bool((bary >= -1e-5).all())
    got = surface_points(torch.as_tensor(v), torch.as_tensor(f), fi, bary).numpy()
    for b in range(2):
        ref = closest_on_triangles(q[b].astype(np.float64), v[b][f].astype(np.float64))
        # the distances agree; the points too, but for ties between faces at equal distance
        np.testing.assert_allclose(np.linalg.norm(got[b] - q[b], axis=1), np.linalg.norm(ref - q[b], axis=1),
                                   atol=2e-5)
        assert np.mean(np.linalg.norm(got[b] - ref, axis=1) < 1e-4) > 0.97


def test_one_tree_answers_every_row_and_refits(bumpy):
    v, f = bumpy
    q = torch.as_tensor(np.random.default_rng(1).normal(0, 1.0, (3, 50, 3)), dtype=torch.float32)
    one = SurfaceBVH(torch.as_tensor(v[0]), f)
    fi, bary = one.closest(q)  # a single tree, three rows of points
    assert fi.shape == (3, 50)
    for b in range(3):
        fb, bb = one.closest(q[b])
        assert torch.equal(fb[0], fi[b]) and torch.equal(bb[0], bary[b])
    # After update(), the answers are those of a tree built on the new vertices.
    one.update(torch.as_tensor(v[1])[None])
    fresh = SurfaceBVH(torch.as_tensor(v[1]), f)
    a, b = one.closest(q), fresh.closest(q)
    pa = surface_points(torch.as_tensor(v[1])[None].expand(3, -1, -1), torch.as_tensor(f), *a)
    pb = surface_points(torch.as_tensor(v[1])[None].expand(3, -1, -1), torch.as_tensor(f), *b)
    assert torch.allclose(pa, pb, atol=1e-6)


def test_bounded_queries_and_bad_input(bumpy):
    v, f = bumpy
    bvh = SurfaceBVH(torch.as_tensor(v), f)
    far = torch.tensor([[[10.0, 0.0, 0.0], [1.0, 0.0, 0.0]]]).expand(2, -1, -1)
    fi, bary = bvh.closest(far, max_dist=0.5)
    assert fi[:, 0].tolist() == [-1, -1] and bool((bary[:, 0] == 0).all()) and bool((fi[:, 1] >= 0).all())
    with pytest.raises(ValueError, match="rows"):
        bvh.closest(torch.zeros(3, 4, 3))
    with pytest.raises(ValueError, match="NaN"):
        bvh.closest(torch.full((2, 4, 3), float("nan")))
    with pytest.raises(ValueError, match="NaN"):
        SurfaceBVH(torch.full((5, 3), float("nan")), [[0, 1, 2]])
    with pytest.raises(ValueError, match="out of range"):
        SurfaceBVH(torch.zeros(3, 3), [[0, 1, 3]])
    with pytest.raises(ValueError, match="batch"):
        bvh.update(torch.as_tensor(v[:1]))


def test_surface_points_are_differentiable_in_the_vertices(bumpy):
    v, f = bumpy
    x = torch.as_tensor(v[:1], dtype=torch.float64).requires_grad_(True)
    fi = torch.tensor([[0, 5, 17]])
    bary = torch.tensor([[[0.2, 0.3, 0.5], [1.0, 0.0, 0.0], [0.1, 0.1, 0.8]]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: surface_points(x, torch.as_tensor(f), fi, bary), (x,))


def test_areas_and_normals(sphere):
    v, f = sphere
    x, faces = torch.as_tensor(v), torch.as_tensor(f)
    area = vertex_areas(x, faces)
    import trimesh

    assert area.shape == (len(v),) and torch.isclose(area.sum(), torch.tensor(trimesh.Trimesh(v, f).area,
                                                                              dtype=area.dtype))
    # On a sphere about the origin the outward normals point along the position.
    n = vertex_normals(x, faces)
    assert float((n * torch.nn.functional.normalize(x, dim=-1)).sum(-1).min()) > 0.99
    fn = face_normals(x, faces)
    centres = x[faces].mean(1)
    assert float((fn * torch.nn.functional.normalize(centres, dim=-1)).sum(-1).min()) > 0.99
