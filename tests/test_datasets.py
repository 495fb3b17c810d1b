"""Datasets: the quadruped stand-in for SMAL, the real-SMAL pickle path, user folders / .npz, splits,
caching and the triplet sampler. Sizes are small (a few shapes and poses, ~600 vertices)."""

from __future__ import annotations

import argparse
import os
import pickle
import sys

import re

import numpy as np
import pytest

from warpshape.datasets import (
    MeshDataset,
    TripletSampler,
    add_dataset_arguments,
    dataset_options,
    held_out_subjects,
    load,
    sample_triplets,
)
from warpshape.datasets import quadruped as Q
from warpshape.datasets.base import cache_path
from warpshape.mesh import save_mesh

from reference_models import fake_chumpy, naive_skinning

SMALL = dict(num_shapes=10, num_poses=4, vertices=600)


@pytest.fixture(scope="module")
def quad():
    return load("smal", split="all", **SMALL)


def edge_lengths(vertices, edges):
    return np.linalg.norm(vertices[..., edges[:, 0], :] - vertices[..., edges[:, 1], :], axis=-1)


# --------------------------------------------------------------------------------------------------
# the quadruped
# --------------------------------------------------------------------------------------------------
def test_quadruped_dataset_fields(quad):
    n = SMALL["num_shapes"] * SMALL["num_poses"]
    assert isinstance(quad, MeshDataset) and len(quad) == n
    assert quad.vertices.dtype == np.float32 and quad.vertices.shape[0] == n and quad.vertices.shape[2] == 3
    assert quad.faces.dtype == np.int64 and quad.faces.shape[1] == 3
    assert quad.subjects.dtype == np.int64 and quad.subjects.shape == (n,)
    assert np.abs(quad.vertices.mean(axis=1)).max() < 1e-6  # centred per mesh
    assert quad.shape_params.shape == (n, len(Q.SHAPE_PARAMS)) and quad.shape_params.dtype == np.float32
    assert quad.pose_params.shape == (n, 3 * Q.NUM_JOINTS) and quad.pose_params.dtype == np.float32
    assert quad.name == "smal-quadruped" and "not SMAL" in quad.description
    assert quad.family_names == ("cat", "dog", "horse", "cow", "hippo")
    # a subject is one shape in several poses
    for s in np.unique(quad.subjects):
        rows = quad.shape_params[quad.subjects == s]
        assert (rows == rows[0]).all() and len(rows) == SMALL["num_poses"]
    # sizes of real animals (metres): a cat is well under a metre long, a horse well over
    length = np.ptp(quad.vertices[..., 0], axis=1)
    assert 0.3 < length.min() and length.max() < 5.0


def test_model_is_smal_like():
    assert 28 <= Q.NUM_JOINTS <= 40
    legs = [n for n in Q.JOINT_NAMES if n.startswith(("f_", "h_"))]
    assert len(legs) == 16  # four legs, four joints each
    for part in ("spine", "neck", "head", "jaw", "tail", "ear"):
        assert any(n.startswith(part) for n in Q.JOINT_NAMES)
    assert len(Q.SHAPE_PARAMS) >= 10 and len(Q.FAMILIES) >= 5
    lo, hi = Q.joint_limits()
    assert lo.shape == hi.shape == (Q.NUM_JOINTS, 3) and np.all(lo <= hi)


def test_template_is_closed_manifold_single_component(quad):
    import trimesh

    m = trimesh.Trimesh(Q.Quadruped(SMALL["vertices"]).rest_vertices, quad.faces, process=False)
    assert m.is_watertight and m.is_winding_consistent
    assert len(m.split(only_watertight=False)) == 1
    assert m.euler_number == 2 and m.volume > 0  # a sphere-like closed surface, outward facing
    assert abs(len(m.vertices) - SMALL["vertices"]) <= 0.05 * SMALL["vertices"]
    # no sliver triangles left by the simplification
    assert np.percentile(np.degrees(m.face_angles.min(axis=1)), 5) > 8.0


def test_generate_rebuilds_stored_meshes_exactly(quad):
    idx = np.array([0, 5, 17, len(quad) - 1])
    again = quad.generate(quad.shape_params[idx], quad.pose_params[idx])
    assert again.dtype == np.float32 and again.shape == (4, quad.num_vertices, 3)
    np.testing.assert_array_equal(again, quad.vertices[idx])
    # and mixing: subject A's shape in subject B's pose is a new mesh, not a stored one
    mixed = quad.generate(quad.shape_params[:1], quad.pose_params[-1:])
    assert not np.allclose(mixed, quad.vertices[:1]) and not np.allclose(mixed, quad.vertices[-1:])


def test_shapes_differ_non_isometrically_poses_nearly_isometric(quad):
    edges = quad.template.edges
    # poses of one subject: edge lengths relative to the subject's rest pose
    rest = quad.generate(quad.shape_params, np.zeros_like(quad.pose_params))
    pose_change = np.abs(np.log(edge_lengths(quad.vertices, edges) / edge_lengths(rest, edges)))
    assert np.median(pose_change) < 0.05  # half of all edges change by less than 5 %
    assert np.percentile(pose_change, 90) < 0.15
    # shapes of subjects of different families, after removing the overall scale
    first = np.unique(quad.subjects, return_index=True)[1]
    lengths, fam = edge_lengths(rest[first], edges), quad.families[first]
    ratios = []
    for a in range(len(first)):
        for b in range(a + 1, len(first)):
            if fam[a] != fam[b]:
                r = np.log(lengths[b] / lengths[a])
                ratios.append(np.abs(r - np.median(r)))
    ratios = np.array(ratios)
    assert np.median(ratios) > 0.08 and np.percentile(ratios, 90) > 0.25
    assert np.median(np.median(ratios, axis=1)) > 2.0 * np.median(pose_change)


def test_poses_follow_the_recipe_and_limits(quad):
    theta = quad.pose_params.reshape(len(quad), Q.NUM_JOINTS, 3)
    lo, hi = Q.joint_limits()
    assert np.all(theta[:, 0] == 0)  # root orientation 0, as 3D-CODED
    assert np.all(theta >= lo.astype(np.float32) - 1e-6) and np.all(theta <= hi.astype(np.float32) + 1e-6)
    free = theta[:, 1:][(hi[1:] - lo[1:] > 1.0)[None].repeat(len(quad), 0)]
    assert 0.15 < free.std() < 0.25  # 0.2 N(0, 1) where the limits do not bind


def test_families_are_distinct(quad):
    means = Q.family_means()
    assert len(np.unique(means.round(3), axis=0)) == len(Q.FAMILIES)
    betas = quad.shape_params[np.unique(quad.subjects, return_index=True)[1]]
    fam = quad.families[np.unique(quad.subjects, return_index=True)[1]]
    nearest = np.argmin(((betas[:, None] - means[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(nearest, fam)


# --------------------------------------------------------------------------------------------------
# splits, determinism, caching
# --------------------------------------------------------------------------------------------------
def test_splits_share_no_subject(quad):
    train = load("smal", split="train", **SMALL)
    test = load("smal", split="test", **SMALL)
    assert set(train.subjects).isdisjoint(test.subjects)
    assert set(train.subjects) | set(test.subjects) == set(quad.subjects)
    assert len(train) + len(test) == len(quad)
    assert test.num_subjects == 1 and train.split == "train" and test.split == "test"
    ids = np.arange(100)
    assert len(held_out_subjects(ids, 0.1, seed=0)) == 10  # the paper's 9:1
    np.testing.assert_array_equal(held_out_subjects(ids, 0.1, 3), held_out_subjects(ids, 0.1, 3))
    assert not np.array_equal(held_out_subjects(ids, 0.1, 0), held_out_subjects(ids, 0.1, 1))
    with pytest.raises(ValueError, match="split"):
        load("smal", split="val", **SMALL)


def test_deterministic_for_a_seed(quad):
    again = load("smal", split="all", cache=False, **SMALL)
    np.testing.assert_array_equal(again.vertices, quad.vertices)
    np.testing.assert_array_equal(again.pose_params, quad.pose_params)
    other = load("smal", split="all", seed=1, cache=False, **SMALL)
    assert not np.allclose(other.shape_params, quad.shape_params)


def test_cache_round_trip_and_corrupt_entry_rebuilt(quad, monkeypatch):
    key = (1, SMALL["num_shapes"], SMALL["num_poses"], SMALL["vertices"], 0, 0.2)
    path = cache_path("smal-quadruped", key)
    assert path.is_file() and path.parent == __import__("warpshape.cache").cache.cache_dir("datasets")
    # a cached dataset is read, not rebuilt
    def no_build(*a, **k):
        raise AssertionError("rebuilt although cached")

    with monkeypatch.context() as m:
        m.setattr(Q, "build_template", no_build)
        cached = load("smal", split="all", **SMALL)
    np.testing.assert_array_equal(cached.vertices, quad.vertices)
    np.testing.assert_array_equal(cached.generate(cached.shape_params[:2], cached.pose_params[:2]), quad.vertices[:2])
    # a truncated entry (e.g. a copy cut short) is deleted and rebuilt
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    rebuilt = load("smal", split="all", **SMALL)
    np.testing.assert_array_equal(rebuilt.vertices, quad.vertices)
    assert path.stat().st_size == len(data)
    # a writer killed mid-way leaves only a temporary file, which is never read
    stray = path.parent / f".{path.name}.xyz.tmp"
    stray.write_bytes(b"half")
    assert load("smal", split="all", **SMALL).vertices.shape == quad.vertices.shape
    stray.unlink()
    # every option is part of the key
    assert cache_path("smal-quadruped", key[:3] + (700,) + key[4:]) != path


def test_paper_preset_and_options():
    from warpshape.datasets.smal import PRESETS

    assert PRESETS["paper"]["num_shapes"] == 100 and PRESETS["paper"]["num_poses"] == 160
    with pytest.raises(ValueError, match="preset"):
        load("smal", preset="huge")
    with pytest.raises(ValueError, match=r"smal: option colour does not apply to this dataset \(it takes preset, "):
        load("smal", colour="red")
    with pytest.raises(ValueError, match="not a dataset name"):
        load("no-such-dataset")


# --------------------------------------------------------------------------------------------------
# real SMAL, from a test-written pickle of the same structure
# --------------------------------------------------------------------------------------------------
@pytest.fixture
def fake_smal(tmp_path, monkeypatch, capsule):
    import scipy.sparse as sp

    v, f = capsule  # along z, from -1.4 to 1.4
    rng = np.random.default_rng(0)
    num_joints, num_betas = 4, 5
    joint_z = np.array([-0.9, -0.3, 0.3, 0.9])
    weights = np.exp(-((v[:, 2:3] - joint_z[None]) ** 2) / 0.1)
    weights /= weights.sum(1, keepdims=True)
    reg = np.exp(-((v[:, 2][None] - joint_z[:, None]) ** 2) / 0.02)
    reg /= reg.sum(1, keepdims=True)
    model = dict(
        v_template=v, f=f.astype(np.uint32), weights=weights,
        kintree_table=np.array([[2**32 - 1, 0, 1, 2], [0, 1, 2, 3]], dtype=np.int64),
        J_regressor=sp.csc_matrix(reg), shapedirs=0.05 * rng.standard_normal((len(v), 3, num_betas)),
        posedirs=0.01 * rng.standard_normal((len(v), 3, 9 * (num_joints - 1))),
        bs_type="lrotmin", bs_style="lbs",
    )
    Ch = fake_chumpy(monkeypatch)
    for k in ("v_template", "shapedirs", "posedirs", "weights"):
        model[k] = Ch(model[k])
    model_path = tmp_path / "smal_CVPR2017.pkl"
    model_path.write_bytes(pickle.dumps(model, protocol=2))
    means = [np.full(num_betas, float(i)) for i in range(5)]
    data = dict(cluster_means=means, cluster_cov=[1e-6 * np.eye(num_betas)] * 5, toys_betas=np.zeros((3, num_betas)))
    (tmp_path / "smal_CVPR2017_data.pkl").write_bytes(pickle.dumps(data, protocol=2))
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    monkeypatch.delitem(sys.modules, "chumpy")
    plain = {k: (np.asarray(x.x) if isinstance(x, Ch) else x) for k, x in model.items()}
    plain["J_regressor"] = reg
    return model_path, plain, np.stack(means)


def _naive_lbs(m, beta, pose):
    """The fake SMAL posed by the naive reference (its chain of four joints), centred."""
    out = naive_skinning(m, [-1, 0, 1, 2], beta, pose)
    return out - out.mean(0)


def test_smal_pickle_without_chumpy(fake_smal):
    path, plain, means = fake_smal
    assert "chumpy" not in sys.modules
    ds = load("smal", split="all", num_shapes=5, num_poses=3, smal_model=str(path))
    assert ds.name == "smal" and "SMAL" in ds.description and "not SMAL" not in ds.description
    assert ds.vertices.shape == (15, len(plain["v_template"]), 3) and ds.vertices.dtype == np.float32
    np.testing.assert_array_equal(ds.faces, plain["f"].astype(np.int64))
    # shapes from the family clusters (tiny covariance: the means), families in turn
    np.testing.assert_allclose(ds.shape_params[::3], means, atol=0.01)
    np.testing.assert_array_equal(ds.families[::3], np.arange(5))
    pose = ds.pose_params.reshape(15, 4, 3)
    assert np.all(pose[:, 0] == 0) and 0.1 < pose[:, 1:].std() < 0.3
    # exact rebuild, and against the naive reference
    np.testing.assert_array_equal(ds.generate(ds.shape_params[4:6], ds.pose_params[4:6]), ds.vertices[4:6])
    ref = _naive_lbs(plain, ds.shape_params[7].astype(np.float64), ds.pose_params[7].astype(np.float64))
    np.testing.assert_allclose(ds.vertices[7], ref, atol=1e-5)
    rest = ds.generate(np.zeros((1, 5)), np.zeros((1, 12)))[0]
    np.testing.assert_allclose(rest, plain["v_template"] - plain["v_template"].mean(0), atol=1e-6)


def test_smal_model_from_environment_and_errors(fake_smal, monkeypatch, tmp_path):
    path, _, _ = fake_smal
    monkeypatch.setenv("WARPSHAPE_SMAL_MODEL", str(path))
    assert load("smal", split="all", num_shapes=5, num_poses=2).name == "smal"
    monkeypatch.delenv("WARPSHAPE_SMAL_MODEL")
    with pytest.raises(ValueError, match="smal.is.tue.mpg.de"):
        load("smal", smal_model=str(tmp_path / "missing.pkl"))
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"v_template": os.system}))
    with pytest.raises(ValueError, match="refusing"):
        load("smal", smal_model=str(evil))


# --------------------------------------------------------------------------------------------------
# the user's own data
# --------------------------------------------------------------------------------------------------
def _write_folder(root, sphere, subjects=("anna", "bob", "carl"), expressions=("smile", "frown"), per=2):
    v, f = sphere
    rng = np.random.default_rng(1)
    for s in subjects:
        for e in expressions:
            for k in range(per):
                save_mesh(root / s / e / f"{k:03d}.ply", v * (1 + 0.1 * rng.random(3)), f)


def _listing(root):
    return sorted((p.relative_to(root).as_posix(), p.stat().st_mtime_ns) for p in root.rglob("*"))


def test_folder_coma_layout(tmp_path, sphere):
    root = tmp_path / "coma"
    _write_folder(root, sphere)
    before = _listing(root)
    ds = load(root, split="all")
    assert len(ds) == 12 and ds.subject_names == ("anna", "bob", "carl")
    np.testing.assert_array_equal(ds.subjects, np.repeat([0, 1, 2], 4))
    assert ds.expression_names == ("frown", "smile")  # sorted folder names
    np.testing.assert_array_equal(ds.expressions, np.tile([0, 0, 1, 1], 3))
    assert ds.paths[0].endswith("anna/frown/000.ply") and list(ds.paths) == sorted(ds.paths)
    assert np.abs(ds.vertices.mean(axis=1)).max() < 1e-6 and ds.vertices.dtype == np.float32
    assert not ds.parametric and ds.shape_params is None
    with pytest.raises(ValueError, match="not a parametric"):
        ds.generate(np.zeros((1, 1)), np.zeros((1, 1)))
    assert _listing(root) == before  # nothing written next to the data
    # the cache follows the files: a changed mesh is re-read
    v, f = sphere
    os.utime(root / "bob" / "smile" / "001.ply", ns=(1, 1))
    save_mesh(root / "bob" / "smile" / "001.ply", 2 * v, f)
    again = load(root, split="all")
    assert not np.allclose(again.vertices[7], ds.vertices[7])
    mm = load(root, split="all", scale=0.001)
    np.testing.assert_allclose(mm.vertices, again.vertices * 0.001, rtol=1e-5, atol=1e-9)
    train, test = load(root), load(root, split="test")
    assert set(train.subjects).isdisjoint(test.subjects) and len(train) + len(test) == 12


def test_folder_bad_input(tmp_path, sphere, capsule, capsys):
    v, f = sphere
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no mesh files"):
        load(empty)

    def fresh(name):
        root = tmp_path / name
        _write_folder(root, sphere, expressions=("e",))
        return root

    root = fresh("count")
    save_mesh(root / "bob" / "e" / "009.ply", *capsule)
    with pytest.raises(ValueError, match=r"009\.ply.*vertices"):
        load(root)
    root = fresh("faces")
    save_mesh(root / "bob" / "e" / "009.ply", v, f[:, [0, 2, 1]])
    with pytest.raises(ValueError, match=r"009\.ply.*faces differ"):
        load(root)
    root = fresh("nan")
    lines = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    lines[3] = "v nan 0 0"
    (root / "bob" / "e" / "009.obj").write_text("\n".join(lines))
    with pytest.raises(ValueError, match=r"009\.obj.*NaN"):
        load(root)
    root = fresh("garbage")
    (root / "bob" / "e" / "009.off").write_bytes(b"\x00\x01 this is not a mesh")
    with pytest.raises(ValueError, match=r"009\.off"):
        load(root)
    root = fresh("loose")
    save_mesh(root / "loose.ply", v, f)
    with pytest.raises(ValueError, match=r"loose\.ply.*per-subject"):
        load(root)
    root = fresh("single")
    save_mesh(root / "dora" / "e" / "000.ply", v, f)
    ds = load(root, split="all")
    assert re.search(r"warning: .*'dora'.*dora/e/000\.ply", capsys.readouterr().err)
    assert "dora" not in {ds.subject_names[s] for s in ds.subjects} and len(ds) == 6


def test_hidden_files_in_a_folder_are_skipped_with_a_warning(tmp_path, sphere, capsule, capsys):
    """macOS copies leave ``._name.ply`` beside every file; a dot-folder may hold stray valid meshes.
    Neither is read (one would stop the load, the other be trained on); one warning counts them."""
    root = tmp_path / "coma"
    _write_folder(root, sphere)
    expected = load(root, split="all", cache=False)
    (root / "anna" / "smile" / "._000.ply").write_bytes(b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X        ")
    save_mesh(root / "bob" / ".ipynb_checkpoints" / "000.ply", *sphere)  # a valid mesh of the same topology
    save_mesh(root / ".trash" / "zed" / "e" / "000.ply", *capsule)  # another topology
    ds = load(root, split="all", cache=False)
    assert re.search(r"warning: .*skipped 3 hidden files \(a name starting with '\.'\), not read as meshes: ",
                     capsys.readouterr().err)
    assert ds.paths == expected.paths and ds.subject_names == ("anna", "bob", "carl")
    np.testing.assert_array_equal(ds.vertices, expected.vertices)


def test_npz(tmp_path, sphere, capsys):
    v, f = sphere
    rng = np.random.default_rng(0)
    verts = v[None] * (1 + 0.1 * rng.random((8, 1, 3))) + 5.0
    path = tmp_path / "mine.npz"
    np.savez(path, vertices=verts, faces=f, subjects=np.array([3, 3, 3, 7, 7, 9, 9, 9]),
             shape_params=rng.random((8, 2)), expressions=np.arange(8) % 2)
    ds = load(path, split="all")
    assert len(ds) == 8 and ds.num_subjects == 3 and ds.subject_names == ("3", "7", "9")
    np.testing.assert_array_equal(ds.subjects, [0, 0, 0, 1, 1, 2, 2, 2])
    np.testing.assert_allclose(ds.vertices, verts - verts.mean(1, keepdims=True), atol=1e-5)
    assert ds.shape_params.shape == (8, 2) and ds.expressions.dtype == np.int64

    def bad(name, **arrays):
        p = tmp_path / name
        np.savez(p, **arrays)
        return p

    with pytest.raises(ValueError, match=r"nokey\.npz.*'subjects'"):
        load(bad("nokey.npz", vertices=verts, faces=f))
    nan = verts.copy()
    nan[2, 5, 1] = np.inf
    with pytest.raises(ValueError, match=r"nan\.npz.*mesh 2.*NaN or inf"):
        load(bad("nan.npz", vertices=nan, faces=f, subjects=np.zeros(8, int)))
    with pytest.raises(ValueError, match=r"faces\.npz"):
        load(bad("faces.npz", vertices=verts, faces=f + len(v), subjects=np.zeros(8, int)))
    with pytest.raises(ValueError, match=r"subj\.npz.*'subjects'"):
        load(bad("subj.npz", vertices=verts, faces=f, subjects=np.zeros(5, int)))
    ds = load(bad("single.npz", vertices=verts, faces=f, subjects=np.array([1, 1, 1, 2, 2, 3, 3, 4])), split="all")
    assert re.search("warning: .*subject '4'.*mesh 7", capsys.readouterr().err)
    assert len(ds) == 7
    with pytest.raises(ValueError, match="no such file"):
        load(tmp_path / "missing.npz")


def test_npz_takes_every_source_option_and_names_bad_files(tmp_path, sphere):
    v, f = sphere
    verts = v[None] * (1 + 0.1 * np.arange(4)[:, None, None])
    np.savez(tmp_path / "ok.npz", vertices=verts, faces=f, subjects=np.array([0, 0, 1, 1]))
    ds = load(tmp_path / "ok.npz", split="all", quiet=True, cache=False)  # the CLIs pass both
    assert len(ds) == 4
    (tmp_path / "noise.npz").write_bytes(np.random.default_rng(0).bytes(1000))
    with pytest.raises(ValueError, match=r"noise\.npz: not a valid \.npz file \(it is not a zip archive"):
        load(tmp_path / "noise.npz")
    np.save(tmp_path / "one.npy", verts)
    os.replace(tmp_path / "one.npy", tmp_path / "one.npz")
    with pytest.raises(ValueError, match="it is a single .npy array"):
        load(tmp_path / "one.npz")
    np.savez(tmp_path / "objects.npz", vertices=np.array([verts, None], dtype=object), faces=f, subjects=[0, 1])
    with pytest.raises(ValueError, match=r"holds object \(pickled\) arrays"):
        load(tmp_path / "objects.npz")
    flat = verts.copy()
    flat[2] = 0.5
    np.savez(tmp_path / "point.npz", vertices=flat, faces=f, subjects=np.array([0, 0, 1, 1]))
    with pytest.raises(ValueError, match=r"point\.npz: mesh 2 has all its vertices at one point"):
        load(tmp_path / "point.npz")
    with pytest.raises(ValueError, match="scale must be a finite number > 0"):
        load(tmp_path / "ok.npz", scale=0)


# --------------------------------------------------------------------------------------------------
# triplets
# --------------------------------------------------------------------------------------------------
def test_triplet_sampler_properties():
    rng = np.random.default_rng(0)
    subjects = rng.permutation(np.repeat(np.arange(7), [2, 3, 5, 8, 2, 4, 6]))
    sampler = TripletSampler(subjects, seed=3)
    t = sampler.triplets(epoch=0)
    assert t.shape == (len(subjects), 3) and t.dtype == np.int64
    np.testing.assert_array_equal(t[:, 0], np.arange(len(subjects)))
    assert np.all(subjects[t[:, 1]] == subjects[t[:, 0]]) and np.all(t[:, 1] != t[:, 0])
    assert np.all(subjects[t[:, 2]] != subjects[t[:, 0]])
    np.testing.assert_array_equal(t, TripletSampler(subjects, seed=3).triplets(0))  # deterministic
    assert not np.array_equal(t, sampler.triplets(1))  # re-drawn every epoch
    assert not np.array_equal(t, TripletSampler(subjects, seed=4).triplets(0))
    np.testing.assert_array_equal(sample_triplets(subjects, 0, seed=3), t)
    # i2 covers every other mesh of the subject, i3 every mesh of the other subjects
    many = np.concatenate([sampler.triplets(e) for e in range(300)])
    for i in (0, 1):
        same = set(np.flatnonzero(subjects == subjects[i])) - {i}
        assert set(many[many[:, 0] == i, 1]) == same
        assert set(many[many[:, 0] == i, 2]) == set(np.flatnonzero(subjects != subjects[i]))
    batches = list(sampler.batches(0, batch_size=8))
    assert sum(len(b) for b in batches) == len(subjects)
    np.testing.assert_array_equal(np.sort(np.concatenate(batches)[:, 0]), np.arange(len(subjects)))
    assert all(len(b) == 8 for b in sampler.batches(0, 8, drop_last=True))


def test_triplet_sampler_draws_for_a_million_meshes_and_checks_input():
    # a dataset's size at which a per-mesh Python loop would show (its speed: benchmarks, not here)
    subjects = np.repeat(np.arange(20_000), 50)
    t = TripletSampler(subjects).triplets(0)
    np.testing.assert_array_equal(t[:, 0], np.arange(len(subjects)))
    assert np.all(subjects[t[:, 1]] == subjects) and np.all(t[:, 1] != t[:, 0])
    assert np.all(subjects[t[:, 2]] != subjects)
    with pytest.raises(ValueError, match="subject 5 has a single mesh"):
        TripletSampler(np.array([0, 0, 5, 1, 1]))
    with pytest.raises(ValueError, match="at least 2 subjects"):
        TripletSampler(np.zeros(4, int))


# --------------------------------------------------------------------------------------------------
# glue
# --------------------------------------------------------------------------------------------------
def test_cli_options_reach_load():
    parser = argparse.ArgumentParser()
    add_dataset_arguments(parser)
    args = parser.parse_args(["--num-shapes", "10", "--num-poses", "4", "--vertices", "600"])
    assert args.dataset == "smal"
    opts = dataset_options(args)
    assert opts == dict(num_shapes=10, num_poses=4, vertices=600)
    ds = load(args.dataset, "all", **opts)
    assert len(ds) == 40
    args = parser.parse_args(["--dataset", "x.npz", "--no-cache", "--dataset-seed", "3", "--smal-model", "m.pkl"])
    assert dataset_options(args) == dict(cache=False, seed=3, smal_model="m.pkl")
    args = parser.parse_args(["--pose-std", "0.3", "--num-shapes", "4", "--num-poses", "3", "--vertices", "600"])
    wide = load(args.dataset, "all", cache=False, **dataset_options(args))
    narrow = load("smal", "all", cache=False, num_shapes=4, num_poses=3, vertices=600)
    assert wide.options["pose_std"] == 0.3
    # the same draws scaled: the joint angles are 1.5 times the default's where the limits leave them
    ratio = np.abs(wide.pose_params).sum() / np.abs(narrow.pose_params).sum()
    assert 1.2 < ratio <= 1.5 + 1e-9
    for bad in ("0", "-0.1", "nan", "inf"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--pose-std", bad])


@pytest.mark.parametrize("bad", [0.0, -0.2, float("nan"), float("inf"), "wide", "0.3", None, True, np.True_])
def test_smal_rejects_a_pose_std_that_is_not_a_positive_angle(bad):
    with pytest.raises(ValueError, match="pose_std"):
        load("smal", "all", num_shapes=2, num_poses=2, vertices=600, pose_std=bad, cache=False)


def test_data_preset_and_training_preset_are_both_reachable():
    from warpshape.cli.experiment import build_parser as experiment_parser
    from warpshape.cli.train import build_parser as train_parser

    for parser, first in ((train_parser(), []), (experiment_parser(), ["table1"])):
        args = parser.parse_args([*first, "--preset", "paper", "--data-preset", "small"])
        assert args.preset == "paper" and dataset_options(args) == dict(preset="small")
        assert dataset_options(parser.parse_args([*first, "--preset", "quick"])) == {}


@pytest.mark.parametrize("vertices", [0, 3])
def test_smal_refuses_too_few_vertices_from_python(vertices):
    """The library says what was asked, not what the decimator inside it would complain about."""
    from warpshape.datasets import load

    with pytest.raises(ValueError, match=f"vertices must be >= 4.*got {vertices}"):
        load("smal", num_shapes=4, num_poses=2, vertices=vertices, cache=False)
