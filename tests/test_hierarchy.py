"""warpshape.hierarchy: sizes, selection D, barycentric U, manifold coarse levels, determinism, cache."""

import numpy as np
import pytest
import trimesh

from warpshape.hierarchy import build_hierarchy, from_arrays, level_sizes, to_arrays


def _bumpy(subdivisions: int):
    """A closed, smooth, non-convex surface: a bumped icosphere (``10 * 4**subdivisions + 2`` vertices)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices)
    v = v * (1 + 0.15 * np.sin(3 * v[:, :1]) * np.cos(2 * v[:, 1:2]))
    return v, np.asarray(m.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def bumpy():
    """The surface at 2562 vertices."""
    return _bumpy(4)


def test_sizes_follow_ceil(bumpy):
    v, f = bumpy
    levels = build_hierarchy(v, f, factors=(4, 4, 4, 4))
    assert [lv.num_vertices for lv in levels] == level_sizes(len(v), (4, 4, 4, 4)) == [2562, 641, 161, 41, 11]
    for fine, coarse in zip(levels[:-1], levels[1:]):
        assert coarse.down.shape == (coarse.num_vertices, fine.num_vertices)
        assert coarse.up.shape == (fine.num_vertices, coarse.num_vertices)


def test_down_is_selection_and_up_is_barycentric(bumpy):
    v, f = bumpy
    levels = build_hierarchy(v, f)
    for fine, coarse in zip(levels[:-1], levels[1:]):
        d = coarse.down.toarray()
        assert set(np.unique(d)) <= {0.0, 1.0}
        assert np.all(d.sum(1) == 1)
        assert len(np.unique(coarse.kept)) == coarse.num_vertices  # each coarse vertex is a distinct fine one
        np.testing.assert_array_equal(d.argmax(1), coarse.kept)
        np.testing.assert_array_equal(coarse.down @ fine.vertices, coarse.vertices)
        up = coarse.up.tocsr()
        assert up.data.min() >= 0
        np.testing.assert_allclose(np.asarray(up.sum(1)).ravel(), 1.0, atol=1e-12)
        assert np.diff(up.indptr).max() <= 3
        # U's weights sit on one coarse face per fine vertex.
        face_sets = {tuple(sorted(t)) for t in coarse.faces}
        for i in range(0, fine.num_vertices, 97):
            cols = tuple(sorted(up.indices[up.indptr[i] : up.indptr[i + 1]]))
            assert len(cols) < 3 or cols in face_sets
        # A kept vertex is reproduced exactly by U D.
        ud = up @ coarse.down
        kept_rows = ud[coarse.kept].toarray()
        np.testing.assert_allclose(kept_rows[np.arange(coarse.num_vertices), coarse.kept], 1.0, atol=1e-9)


def test_up_down_reproduces_smooth_surface(bumpy):
    v, f = bumpy
    levels = build_hierarchy(v, f)
    fine, coarse = levels[0], levels[1]
    rec = coarse.up @ (coarse.down @ fine.vertices)
    err = np.linalg.norm(rec - fine.vertices, axis=1)
    diag = np.linalg.norm(np.ptp(v, axis=0))
    # Stated tolerance: at factor 4 on a smooth surface, the worst vertex is within 2% of the bounding
    # box diagonal, the mean within 0.5%.
    assert err.max() < 0.02 * diag and err.mean() < 0.005 * diag
    # And the map is linear: a smooth function on the surface (here x*y) is reproduced likewise.
    g = (v[:, 0] * v[:, 1])[:, None]
    assert np.abs(coarse.up @ (coarse.down @ g) - g).max() < 0.05 * np.ptp(g)


def test_coarse_levels_are_closed_manifolds(bumpy):
    v, f = bumpy
    for lv in build_hierarchy(v, f):
        m = trimesh.Trimesh(lv.vertices, lv.faces, process=False)
        assert m.is_watertight and m.is_winding_consistent
        assert m.euler_number == 2
        assert len(np.unique(lv.faces)) == lv.num_vertices


@pytest.fixture(scope="module")
def small_bumpy():
    """The same surface at 642 vertices: four builds of it check determinism and the cache."""
    return _bumpy(3)


def test_deterministic_and_cached(small_bumpy, monkeypatch):
    v, f = small_bumpy
    a = build_hierarchy(v, f, factors=(4, 2), use_cache=False)
    b = build_hierarchy(v, f, factors=(4, 2), use_cache=False)
    c1 = build_hierarchy(v, f, factors=(4, 2))  # writes the cache
    import warpshape.hierarchy as h

    def fail(*_):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(h, "_coarsen", fail)
    c2 = build_hierarchy(v, f, factors=(4, 2))
    for x, y, z, w in zip(a, b, c1, c2):
        np.testing.assert_array_equal(x.faces, y.faces)
        np.testing.assert_array_equal(x.faces, z.faces)
        np.testing.assert_array_equal(x.faces, w.faces)
        if x.up is not None:
            assert (x.up != y.up).nnz == 0 and (x.up != w.up).nnz == 0
            np.testing.assert_array_equal(x.kept, w.kept)
    # Another setting is another cache entry, not a stale hit.
    monkeypatch.undo()
    assert [lv.num_vertices for lv in build_hierarchy(v, f, factors=(2,))] == [642, 321]


def test_bad_input(bumpy):
    v, f = bumpy
    with pytest.raises(ValueError, match="too small"):
        build_hierarchy(v[:4], np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]), factors=(4,))
    with pytest.raises(ValueError, match="every vertex"):
        build_hierarchy(np.concatenate([v, [[9, 9, 9]]]), f)
    with pytest.raises(ValueError, match="NaN"):
        build_hierarchy(np.where(np.arange(len(v))[:, None] == 3, np.nan, v), f)
    with pytest.raises(ValueError, match="factors"):
        build_hierarchy(v, f, factors=(0,))


def test_degenerate_templates_are_refused(bumpy):
    v, f = bumpy
    with pytest.raises(ValueError, match="all 2562 vertices are at one point"):
        build_hierarchy(np.zeros_like(v), f, use_cache=False)
    line = np.zeros_like(v)
    line[:, 0] = np.arange(len(v))  # every face collapses onto one line
    with pytest.raises(ValueError, match="faces have zero area"):
        build_hierarchy(line, f, use_cache=False)


def test_from_arrays_checks_every_array(bumpy, monkeypatch):
    v, f = bumpy
    arrays = to_arrays(build_hierarchy(v, f, factors=(4, 4)))
    assert len(from_arrays(arrays, 2)) == 3

    def broken(key, index, value):
        a = {k: x.copy() for k, x in arrays.items()}
        a[key].reshape(-1)[index] = value
        return a

    cases = [
        (broken("up_indices1", 0, 641), "hierarchy up_indices1: index 641 out of range [0, 641)"),
        (broken("up_indptr2", 0, 1), "hierarchy up_indptr2: starts at 1, not 0"),
        (broken("up_indptr1", 5, 0), "hierarchy up_indptr1: decreases at row 4"),
        (broken("up_indptr1", -1, 10**6), "hierarchy up_indptr1: ends at 1000000"),
        (broken("up_data1", 0, np.nan), "hierarchy up_data1: contains NaN"),
        (broken("kept2", 0, -1), "hierarchy kept2: index -1 out of range"),
        (broken("f1", 0, 641), "hierarchy f1: index 641 out of range"),
        (broken("v0", 0, np.inf), "hierarchy v0: contains NaN or inf"),
        ({k: x for k, x in arrays.items() if k != "kept1"}, "hierarchy: missing array 'kept1'"),
    ]
    for a, message in cases:
        with pytest.raises(ValueError) as e:
            from_arrays(a, 2)
        assert message in str(e.value), (message, str(e.value))
    # A damaged cache entry is rebuilt, not trusted.
    import warpshape.hierarchy as h

    monkeypatch.setattr(h, "load_npz", lambda path: cases[0][0])
    levels = build_hierarchy(v, f, factors=(4, 4))
    np.testing.assert_array_equal(levels[1].up.indices, arrays["up_indices1"])
