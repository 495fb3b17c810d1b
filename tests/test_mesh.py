"""warpshape.mesh: reading and writing keep vertices exactly; bad files give one clear ValueError."""

import numpy as np
import pytest

from warpshape.mesh import Template, load_mesh, save_mesh


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off"])
def test_round_trip_keeps_order_and_unreferenced_vertices(tmp_path, sphere, suffix):
    v, f = sphere
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(v))
    v = v[perm]
    f = np.argsort(perm)[f]
    # A duplicate position and an unreferenced vertex must both survive (no merging, no dropping).
    v = np.concatenate([v, v[:1], [[5.0, 5.0, 5.0]]]).astype(np.float32)
    path = tmp_path / f"m{suffix}"
    save_mesh(path, v, f)
    v2, f2 = load_mesh(path)
    assert v2.dtype == np.float32 and f2.dtype == np.int64
    assert v2.shape == v.shape
    np.testing.assert_allclose(v2, v, atol=1e-6)
    np.testing.assert_array_equal(f2, f)


def _write(path, text):
    path.write_text(text)
    return path


def test_quads_are_rejected(tmp_path):
    p = _write(tmp_path / "q.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    with pytest.raises(ValueError, match="q.obj.*not all triangles"):
        load_mesh(p)
    p = _write(tmp_path / "q.off", "OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    with pytest.raises(ValueError, match="not all triangles"):
        load_mesh(p)


def test_nan_and_out_of_range_and_broken_files(tmp_path):
    p = _write(tmp_path / "n.obj", "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="n.obj.*NaN"):
        load_mesh(p)
    p = _write(tmp_path / "r.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(ValueError, match="r.off"):
        load_mesh(p)
    p = _write(tmp_path / "g.obj", "this is not a mesh\n")
    with pytest.raises(ValueError, match="g.obj"):
        load_mesh(p)
    p = tmp_path / "b.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\x00")
    with pytest.raises(ValueError, match="b.ply"):
        load_mesh(p)
    with pytest.raises(ValueError, match="no such file"):
        load_mesh(tmp_path / "missing.obj")
    with pytest.raises(ValueError, match="unsupported"):
        load_mesh(tmp_path / "x.stl")


def test_save_is_atomic_and_validates(tmp_path, sphere):
    v, f = sphere
    path = tmp_path / "keep.ply"
    save_mesh(path, v, f)
    before = path.read_bytes()
    bad = v.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        save_mesh(path, bad, f)
    with pytest.raises(ValueError, match="out of range"):
        save_mesh(path, v, f + len(v))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.ply"]


def test_template_topology(sphere):
    v, f = sphere
    t = Template.from_faces(f, len(v))
    # Euler characteristic of a sphere: V - E + F = 2.
    assert t.num_vertices - len(t.edges) + t.num_faces == 2
    assert np.all(t.edges[:, 0] < t.edges[:, 1])
    assert t.adj_indptr[-1] == 2 * len(t.edges)
    # CSR neighbours match the faces, both directions.
    for i in (0, 17, len(v) - 1):
        expected = np.unique(f[np.any(f == i, axis=1)])
        np.testing.assert_array_equal(t.neighbours(i), expected[expected != i])
    assert t == Template.from_faces(f.copy(), len(v)) and hash(t) == hash(Template.from_faces(f.copy()))
    assert t != Template.from_faces(f[:, ::-1].copy(), len(v))
    with pytest.raises(ValueError, match="vertices"):
        t.check(np.zeros((len(v) + 1, 3)))
    with pytest.raises(ValueError, match="NaN"):
        t.check(np.full((len(v), 3), np.nan))
    with pytest.raises(ValueError, match="out of range"):
        Template.from_faces(f, len(v) - 5)


def test_a_header_claiming_a_billion_vertices_is_refused_at_once(tmp_path):
    """A hostile or broken header must not make the reader allocate what it claims (12 GB here)."""
    import resource

    head = ("ply\nformat {} 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    (tmp_path / "big.ply").write_bytes(head.format("binary_little_endian").encode() + b"\x00" * 16)
    (tmp_path / "text.ply").write_text(head.format("ascii") + "0 0 0\n1 0 0\n")
    for name in ("big.ply", "text.ply"):
        with pytest.raises(ValueError, match=name):
            load_mesh(tmp_path / name)
    # ru_maxrss is the peak of the whole test process (kB): far below the 12 GB the header declares.
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss < 4_000_000


def test_point_clouds_and_empty_files_are_named(tmp_path):
    import trimesh

    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(tmp_path / "cloud.ply")
    with pytest.raises(ValueError, match="cloud.ply: has 10 vertices and no faces \\(a point cloud\\)"):
        load_mesh(tmp_path / "cloud.ply")
    p = _write(tmp_path / "pts.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="3 vertices and no faces"):
        load_mesh(p)
    p = _write(tmp_path / "empty.obj", "")
    with pytest.raises(ValueError, match="empty.obj: .*an empty mesh"):
        load_mesh(p)


def test_check_manifold(sphere):
    from warpshape.mesh import check_manifold

    v, f = sphere
    check_manifold(f)
    check_manifold(f[10:])  # boundaries are fine: scans are open
    with pytest.raises(ValueError, match="not a manifold surface: 3 edge\\(s\\) lie in more than two faces"):
        check_manifold(np.concatenate([f, f[:1, ::-1]]))  # a face and its reverse: a fin
    fin = np.concatenate([f, [[f[0, 0], f[0, 1], len(v)]]])  # a third face on one edge
    with pytest.raises(ValueError, match=f"vertices {min(f[0, :2])}-{max(f[0, :2])}, in 3 faces"):
        check_manifold(fin)
    with pytest.raises(ValueError, match="repeat a vertex"):
        check_manifold(np.concatenate([f, [[1, 1, 2]]]))


def test_remeshed_and_subdivided_are_manifold_other_topologies(sphere):
    from warpshape.mesh import check_manifold
    from warpshape.synthetic import remeshed, subdivided

    v, f = sphere
    rv, rf = remeshed(v, f, seed=3, noise=0.0)
    check_manifold(rf)
    assert abs(len(rf) - len(f) // 2) <= 4 and len(rv) < len(v) and rv.dtype == np.float32
    # the same surface: every new vertex lies near the unit sphere, in a shuffled order
    assert np.abs(np.linalg.norm(rv, axis=1) - 1).max() < 0.05
    sv, sf = subdivided(v, f, num_vertices=2000, seed=1, noise=0.0)
    check_manifold(sf)
    assert len(sv) == 2000 and np.abs(np.linalg.norm(sv, axis=1) - 1).max() < 0.02
    again, _ = subdivided(v, f, num_vertices=2000, seed=1, noise=0.0)
    np.testing.assert_array_equal(sv, again)
