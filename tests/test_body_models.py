"""The SMPL-family reader and its one LBS, checked against the field's reference implementation (smplx)
on test-written files of the real structure (SMPL+H at 6,890 vertices, MANO at 778), in both forms
(.npz, .pkl with and without chumpy objects), and against a per-vertex 4 x 4 reference."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from warpshape.datasets.body_model import BodyModel, gender_of, read_model_file
from warpshape.synthetic import body_model_arrays, smpl_family_parents, write_body_model

from reference_models import fake_chumpy, naive_skinning

smplx = pytest.importorskip("smplx")


@pytest.fixture(scope="module")
def smplh_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("smplh")
    arrays = body_model_arrays("smplh", seed=1)
    write_body_model(d / "male" / "model.npz", arrays)
    write_body_model(d / "SMPLH_MALE.pkl", arrays)
    return d, arrays


@pytest.fixture(scope="module")
def mano_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("mano")
    arrays = body_model_arrays("mano", seed=2)
    write_body_model(d / "MANO_RIGHT.pkl", arrays)
    return d, arrays


def _smplx_smplh(path, ext, betas, pose):
    ref = smplx.SMPLH(str(path), ext=ext, use_pca=False, flat_hand_mean=True, num_betas=16, batch_size=len(pose))
    assert ref.num_betas == 10  # this smplx keeps 10 of SMPL+H's 16 shape coefficients
    p = torch.as_tensor(pose, dtype=torch.float32)
    with torch.no_grad():
        out = ref(betas=torch.as_tensor(betas[:, :10], dtype=torch.float32), global_orient=p[:, :3],
                  body_pose=p[:, 3:66], left_hand_pose=p[:, 66:111], right_hand_pose=p[:, 111:])
    return out.vertices.numpy().astype(np.float64)


@pytest.mark.parametrize("form", ["npz", "pkl"])
def test_smplh_agrees_with_smplx(smplh_files, form):
    d, arrays = smplh_files
    path = d / "male" / "model.npz" if form == "npz" else d / "SMPLH_MALE.pkl"
    model = BodyModel(path)
    assert (model.kind, model.gender, model.num_joints, model.num_betas, model.num_vertices) == ("smplh", "male", 52, 16, 6890)
    rng = np.random.default_rng(3)
    betas = np.zeros((3, 16))
    betas[:, :10] = 2 * rng.standard_normal((3, 10))
    pose = 0.6 * rng.standard_normal((3, 156))
    ref = _smplx_smplh(path, form, betas, pose)
    assert np.abs(ref - ref.mean(axis=1, keepdims=True)).max() > 0.1  # the comparison is of real bodies
    np.testing.assert_allclose(model.pose(betas, pose), ref, atol=1e-5)  # NumPy, float64
    mine = model.pose(torch.as_tensor(betas, dtype=torch.float32), torch.as_tensor(pose, dtype=torch.float32))
    assert mine.dtype == torch.float32
    np.testing.assert_allclose(mine.numpy(), ref, atol=1e-5)  # torch, float32: the training path
    # the correctives count: without them the two would part by more than the tolerance
    no_correctives = BodyModel(path)
    no_correctives.posedirs = None
    assert np.abs(no_correctives.pose(betas, pose) - ref).max() > 1e-3


def test_all_sixteen_shape_coefficients_against_the_reference(smplh_files):
    d, arrays = smplh_files
    model = BodyModel(d / "male" / "model.npz")
    rng = np.random.default_rng(4)
    betas, pose = 2 * rng.standard_normal(16), 0.6 * rng.standard_normal(156)
    np.testing.assert_allclose(model.pose(betas[None], pose[None])[0, ::97],
                               naive_skinning(arrays, smpl_family_parents("smplh"), betas, pose, slice(None, None, 97)),
                               atol=1e-10)  # every 97th vertex is plenty for a reference
    ten = betas.copy()
    ten[10:] = 0
    assert np.abs(model.pose(betas[None], pose[None]) - model.pose(ten[None], pose[None])).max() > 1e-3


def test_mano_agrees_with_smplx(mano_files):
    d, arrays = mano_files
    model = BodyModel(d / "MANO_RIGHT.pkl")
    assert (model.kind, model.num_joints, model.num_vertices) == ("mano", 16, 778)
    assert model.hands_components.shape == (45, 45) and model.hands_coeffs.shape[1] == 45
    rng = np.random.default_rng(5)
    betas, pose = 2 * rng.standard_normal((4, 10)), 0.6 * rng.standard_normal((4, 48))
    ref = smplx.MANO(str(d / "MANO_RIGHT.pkl"), use_pca=False, flat_hand_mean=True, batch_size=4)
    p = torch.as_tensor(pose, dtype=torch.float32)
    with torch.no_grad():
        out = ref(betas=torch.as_tensor(betas, dtype=torch.float32), global_orient=p[:, :3], hand_pose=p[:, 3:])
    np.testing.assert_allclose(model.pose(betas, pose), out.vertices.numpy(), atol=1e-5)


def test_pickles_with_chumpy_objects_read_without_chumpy(tmp_path, monkeypatch):
    arrays = body_model_arrays("mano", num_vertices=200, seed=6)
    Ch = fake_chumpy(monkeypatch)
    write_body_model(tmp_path / "MANO_RIGHT.pkl", arrays, chumpy=Ch)
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    monkeypatch.delitem(sys.modules, "chumpy")
    d = read_model_file(tmp_path / "MANO_RIGHT.pkl")
    assert "chumpy" not in sys.modules
    for k in ("v_template", "shapedirs", "posedirs", "weights", "J_regressor", "hands_components"):
        np.testing.assert_array_equal(d[k], arrays[k])
    # the npz form of the same model poses identically
    write_body_model(tmp_path / "model.npz", arrays)
    rng = np.random.default_rng(7)
    b, t = rng.standard_normal((2, 10)), 0.5 * rng.standard_normal((2, 48))
    np.testing.assert_array_equal(BodyModel(tmp_path / "MANO_RIGHT.pkl").pose(b, t), BodyModel(tmp_path / "model.npz").pose(b, t))


def test_npz_members_that_need_unpickling_are_skipped(tmp_path):
    arrays = body_model_arrays("smplh", num_vertices=120, seed=8)
    info = np.empty((), dtype=object)
    info[()] = {"not": "arrays"}  # as SMPL+H's pose_training_info
    np.savez(tmp_path / "model.npz", pose_training_info=info, **arrays)
    d = read_model_file(tmp_path / "model.npz")
    assert "pose_training_info" not in d and "posedirs" in d


def test_reader_errors_name_the_file_and_the_registration_site(tmp_path):
    with pytest.raises(ValueError, match=r"missing\.npz: no such file; the SMPL\+H model is a registered download from mano\.is\.tue\.mpg\.de"):
        read_model_file(tmp_path / "missing.npz", "smplh")
    with pytest.raises(ValueError, match="smpl-x.is.tue.mpg.de"):
        read_model_file(tmp_path / "SMPLX_MALE.npz", "smplx")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz: cannot read"):
        read_model_file(tmp_path / "bad.npz")
    arrays = body_model_arrays("mano", num_vertices=100)
    del arrays["weights"]
    np.savez(tmp_path / "partial.npz", **arrays)
    with pytest.raises(ValueError, match=r"partial.npz: not a body model, missing \['weights'\]"):
        BodyModel(tmp_path / "partial.npz")


def test_gender_from_the_names_files_ship_under():
    assert gender_of("smplh/female/model.npz") == "female"
    assert gender_of("SMPLH_MALE.pkl") == "male"
    assert gender_of("SMPLX_NEUTRAL.npz") == "neutral"
    assert gender_of("basicModel_f_lbs_10_207_0_v1.0.0.pkl") == "female"
    assert gender_of("MANO_RIGHT.pkl") is None


def test_a_kintree_parent_that_names_no_joint_is_refused(tmp_path):
    arrays = body_model_arrays("mano", num_vertices=100)
    arrays["kintree_table"] = arrays["kintree_table"].copy()
    arrays["kintree_table"][0, 5] = 99  # names no joint: it must not become a second root
    np.savez(tmp_path / "broken.npz", **arrays)
    with pytest.raises(ValueError, match=r"broken\.npz: kintree_table names parent 99 for joint 5, which is no joint"):
        BodyModel(tmp_path / "broken.npz")


def test_blend_shapes_in_either_layout_and_transposed_ones_refused(tmp_path):
    V, J = 100, 16
    arrays = body_model_arrays("mano", num_vertices=V, seed=3)
    P, B = 9 * (J - 1), arrays["shapedirs"].shape[2]
    np.savez(tmp_path / "three.npz", **arrays)
    flat = dict(arrays, posedirs=arrays["posedirs"].reshape(V * 3, P), shapedirs=arrays["shapedirs"].reshape(V * 3, B))
    np.savez(tmp_path / "flat.npz", **flat)
    rng = np.random.default_rng(0)
    b, t = rng.standard_normal((2, B)), 0.5 * rng.standard_normal((2, 3 * J))
    np.testing.assert_array_equal(BodyModel(tmp_path / "flat.npz").pose(b, t), BodyModel(tmp_path / "three.npz").pose(b, t))
    for key, width in (("posedirs", P), ("shapedirs", "K")):
        bad = dict(flat, **{key: flat[key].T.copy()})  # (P, V*3): the same numbers, another layout
        np.savez(tmp_path / f"{key}.npz", **bad)
        with pytest.raises(ValueError, match=rf"{key}\.npz: {key} has shape \({flat[key].shape[1]}, {3 * V}\); expected \({V}, 3, {width}\) or \({3 * V}, {width}\)"):
            BodyModel(tmp_path / f"{key}.npz")


@pytest.mark.parametrize("total, shape, expression", [(20, 10, 10), (400, 300, 100)])
def test_smplx_keeps_its_expression_directions_apart(tmp_path, total, shape, expression):
    """SMPL-X files pack shape and expression directions in one shapedirs: v1.0 10 + 10, v1.1 300 + 100."""
    arrays = body_model_arrays("smplx", num_vertices=120, num_betas=total, seed=9)
    np.savez(tmp_path / "SMPLX_MALE.npz", **arrays)
    model = BodyModel(tmp_path / "SMPLX_MALE.npz")
    assert model.kind == "smplx" and model.num_betas == shape
    np.testing.assert_array_equal(model.shapedirs, arrays["shapedirs"][:, :, :shape])
    np.testing.assert_array_equal(model.expressiondirs, arrays["shapedirs"][:, :, shape : shape + expression])
    with pytest.raises(ValueError, match=rf"{shape + 6} shape coefficients, but SMPL-X \(male\) has {shape} shape directions"):
        model.pose(np.zeros((1, shape + 6)), np.zeros((1, 165)))


@pytest.mark.parametrize("total", [20, 400])
def test_smplx_agrees_with_smplx(tmp_path, monkeypatch, total):
    """SMPL-X (the tree with jaw and eyes, shape and expression directions packed in one shapedirs) against
    smplx's SMPLX at the neutral expression, for both file layouts."""
    import smplx.body_models

    V = 400  # smplx picks its extra keypoints at SMPL-X's vertex ids: folded into this smaller mesh (the
    # vertices compared do not depend on them)
    monkeypatch.setitem(smplx.body_models.VERTEX_IDS, "smplx",
                        {k: v % V for k, v in smplx.body_models.VERTEX_IDS["smplx"].items()})
    arrays = body_model_arrays("smplx", num_vertices=V, num_betas=total, seed=12)
    np.savez(tmp_path / "SMPLX_FEMALE.npz", **arrays)
    model = BodyModel(tmp_path / "SMPLX_FEMALE.npz")
    ref = smplx.SMPLX(str(tmp_path / "SMPLX_FEMALE.npz"), ext="npz", use_pca=False, flat_hand_mean=True,
                      num_betas=model.num_betas, num_expression_coeffs=10, batch_size=3)
    assert ref.num_betas == model.num_betas and ref.expr_dirs.shape[-1] == 10
    np.testing.assert_allclose(ref.expr_dirs.numpy(), model.expressiondirs[:, :, :10], atol=1e-7)
    rng = np.random.default_rng(13)
    betas, pose = 2 * rng.standard_normal((3, model.num_betas)), 0.5 * rng.standard_normal((3, 165))
    p = torch.as_tensor(pose, dtype=torch.float32)
    with torch.no_grad():
        out = ref(betas=torch.as_tensor(betas, dtype=torch.float32), global_orient=p[:, :3], body_pose=p[:, 3:66],
                  jaw_pose=p[:, 66:69], leye_pose=p[:, 69:72], reye_pose=p[:, 72:75], left_hand_pose=p[:, 75:120],
                  right_hand_pose=p[:, 120:], expression=torch.zeros(3, 10))
    ref_v = out.vertices.numpy().astype(np.float64)
    assert np.abs(ref_v - ref_v.mean(axis=1, keepdims=True)).max() > 0.1
    np.testing.assert_allclose(model.pose(betas, pose), ref_v, atol=1e-5)


def test_mano_pose_pca_agrees_with_smplx(mano_files):
    """MANO's own pose convention (hands_mean + coefficients @ hands_components), as the mano dataset draws
    its poses, against smplx's MANO with use_pca and the hand mean."""
    from warpshape.datasets.mano import pca_pose, read_mano

    d, arrays = mano_files
    model = read_mano(d / "MANO_RIGHT.pkl")
    rng = np.random.default_rng(14)
    betas, coeffs = rng.standard_normal((4, 10)), rng.standard_normal((4, 12))
    ref = smplx.MANO(str(d / "MANO_RIGHT.pkl"), use_pca=True, num_pca_comps=12, flat_hand_mean=False, batch_size=4)
    with torch.no_grad():
        out = ref(betas=torch.as_tensor(betas, dtype=torch.float32), global_orient=torch.zeros(4, 3),
                  hand_pose=torch.as_tensor(coeffs, dtype=torch.float32))
    np.testing.assert_allclose(model.pose(betas, pca_pose(model, coeffs)), out.vertices.numpy(), atol=1e-5)
