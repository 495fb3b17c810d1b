"""warpshape.spirals: spirals start at the vertex, then its oriented one-ring, then farther rings."""

import numpy as np
import pytest
import trimesh

from warpshape.spirals import build_spirals, one_ring_cycles, ring_sizes, spiral_length


def _faces_set(f):
    out = set()
    for a, b, c in f:
        out |= {(a, b, c), (b, c, a), (c, a, b)}
    return out


def test_entry_zero_and_one_ring(sphere):
    v, f = sphere
    n = len(v)
    s = build_spirals(f, n, 12).numpy()
    assert s.shape == (n, 12) and s.dtype == np.int64
    np.testing.assert_array_equal(s[:, 0], np.arange(n))
    oriented = _faces_set(f.tolist())
    for i in range(n):
        ring = np.unique(f[np.any(f == i, axis=1)])
        ring = ring[ring != i]
        k = len(ring)
        assert sorted(s[i, 1 : 1 + k]) == sorted(ring)
        # Circulator order agrees with the faces' orientation: (i, r_j, r_j+1) is a face, cyclically.
        r = s[i, 1 : 1 + k]
        for j in range(k):
            assert (i, r[j], r[(j + 1) % k]) in oriented
        assert r[0] == ring.min()  # the documented, deterministic start
        # The rest of the spiral lies in the two-ring, with no repeats.
        assert len(set(s[i])) == 12


def test_reversed_orientation_reverses_ring(sphere):
    v, f = sphere
    a = build_spirals(f, len(v), 7).numpy()
    b = build_spirals(f[:, ::-1], len(v), 7).numpy()
    for i in range(0, len(v), 37):
        k = 6 if len(np.unique(f[np.any(f == i, axis=1)])) == 7 else 5
        ring_a, ring_b = list(a[i, 1 : 1 + k]), list(b[i, 1 : 1 + k])
        assert ring_b[0] == ring_a[0] and ring_b[1:] == ring_a[1:][::-1]


def test_padding_only_where_mesh_is_small():
    tet = trimesh.creation.icosahedron()
    n = len(tet.vertices)
    s = build_spirals(tet.faces, n, 20).numpy()
    # 12 vertices: every spiral reaches all 12, then pads with V.
    assert np.all((s[:, :12] < n).all(axis=1))
    assert np.all(s[:, 12:] == n)
    # Long enough meshes never pad.
    m = trimesh.creation.icosphere(subdivisions=3)
    s2 = build_spirals(m.faces, len(m.vertices), 19).numpy()
    assert (s2 < len(m.vertices)).all()


def test_dilation_takes_every_other_entry(sphere):
    v, f = sphere
    full = build_spirals(f, len(v), 18).numpy()
    dil = build_spirals(f, len(v), 9, dilation=2).numpy()
    np.testing.assert_array_equal(dil, full[:, ::2])


def test_boundary_fan_starts_at_border():
    # A fan of 4 triangles around vertex 0, open between 1 and 5.
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    assert one_ring_cycles(f, 6)[0] == [1, 2, 3, 4, 5]
    s = build_spirals(f, 6, 8).numpy()
    assert list(s[0]) == [0, 1, 2, 3, 4, 5, 6, 6]


def test_length_rule(sphere):
    v, f = sphere
    sizes = ring_sizes(f, len(v), 1)
    degrees = np.bincount(np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [0, 2]]]), 1), axis=0).ravel())
    np.testing.assert_array_equal(sizes, degrees + 1)
    assert spiral_length(f, len(v), 1) == int(sizes.mean() + 2 * sizes.std())
    assert spiral_length(f, len(v), 2) > spiral_length(f, len(v), 1)


def test_bad_arguments(sphere):
    v, f = sphere
    with pytest.raises(ValueError):
        build_spirals(f, len(v), 0)
    with pytest.raises(ValueError, match="out of range"):
        build_spirals(f, len(v) - 1, 9)
