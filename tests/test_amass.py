"""The paper's own data sets from files of their real structure that the tests write: an AMASS tree (both
releases' layouts) posed with SMPL+H / SMPL-X models, MANO right and mirrored left hands, a COMA-layout
folder of FLAME's size; the meshes made on demand, through the trainer and the evaluation."""

from __future__ import annotations

import json

import re

import numpy as np
import pytest
import torch

from warpshape.datasets import load
from warpshape.datasets.amass import selected_frames
from warpshape.datasets.body_model import BodyModel
from warpshape.datasets.lbs import rodrigues
from warpshape.datasets.parametric import ModelMeshes
from warpshape.synthetic import body_model_arrays, write_amass_sequence, write_body_model

V = 300  # a small body model of the real structure: the tree, keys and shapes but for the vertex count
SUBJECTS = {"CMU": "train", "ACCAD": "train", "HumanEva": "validation", "Transitions_mocap": "test"}


def _tree(root, layout="smplh", step=37):
    """Two subjects (male, female) per sub-dataset, two sequences each, plus the files that hold no motion."""
    written, i = {}, 0
    suffix = "_poses.npz" if layout == "smplh" else "_stageii.npz"
    for sub in SUBJECTS:
        for s, gender in enumerate(("male", "female")):
            betas = np.random.default_rng([len(sub), s]).standard_normal(16)
            for q in range(2):
                i += 1
                path = root / sub / f"{sub.lower()}_{s}" / f"{q:02d}{suffix}"
                written[path] = write_amass_sequence(path, 120 + step * i, gender, layout, seed=i, betas=betas)
            np.savez(root / sub / f"{sub.lower()}_{s}" / "shape.npz", betas=betas, gender=np.array(gender))
            if layout == "smplx":
                np.savez(root / sub / f"{sub.lower()}_{s}" / f"{sub}_stagei.npz", betas=betas)
    return written


@pytest.fixture(scope="module")
def amass(tmp_path_factory):
    d = tmp_path_factory.mktemp("amass")
    for k, g in enumerate(("male", "female", "neutral")):
        write_body_model(d / "smplh" / g / "model.npz", body_model_arrays("smplh", V, seed=10 + k))
        write_body_model(d / "smplx" / f"SMPLX_{g.upper()}.npz", body_model_arrays("smplx", V, seed=20 + k))
    return d, _tree(d / "smplh_release"), _tree(d / "smplx_release", "smplx")


def _opts(d, release="smplh", model="smplh", **kw):
    return {**dict(root=str(d / f"{release}_release"), body_model=str(d / model), frame_step=10, quiet=True), **kw}


def test_frames_subjects_and_parameters(amass):
    d, written, _ = amass
    assert list(selected_frames(1000)) == list(range(50, 950, 100))  # the paper's: every 100th, middle 90 %
    assert list(selected_frames(21, 10, 0.9)) == [1, 11]
    ds = load("amass", split="all", **_opts(d))
    assert ds.name == "amass" and ds.num_subjects == 8 and ds.num_vertices == V
    assert ds.subject_names[:2] == ("ACCAD/accad_0", "ACCAD/accad_1")
    assert isinstance(ds.vertices, ModelMeshes) and ds.vertices.shape == (len(ds), V, 3)
    assert ds.shape_params.shape == (len(ds), 17) and ds.pose_params.shape == (len(ds), 156)
    expected = 0
    for path, arrays in written.items():
        rel = path.relative_to(d / "smplh_release").as_posix()
        frames = selected_frames(len(arrays["poses"]), 10, 0.9)
        rows = [i for i, p in enumerate(ds.paths) if p.startswith(rel + "#")]
        assert [int(ds.paths[i].split("#")[1]) for i in rows] == list(frames)
        want = arrays["poses"][frames].astype(np.float32)
        want[:, :3] = 0  # global orientation removed
        np.testing.assert_array_equal(ds.pose_params[rows], want)
        np.testing.assert_array_equal(ds.shape_params[rows, :16], np.broadcast_to(arrays["betas"].astype(np.float32), (len(rows), 16)))
        assert set(ds.shape_params[rows, 16]) == {("female", "male", "neutral").index(str(arrays["gender"]))}
        assert len({int(ds.subjects[i]) for i in rows}) == 1
        expected += len(frames)
    assert len(ds) == expected


def test_meshes_are_the_gender_model_posed_without_orientation(amass):
    d, written, _ = amass
    ds = load("amass", split="all", **_opts(d))
    i = len(ds) // 3
    path, frame = ds.paths[i].split("#")
    arrays = written[d / "smplh_release" / path]
    model = BodyModel(d / "smplh" / str(arrays["gender"]) / "model.npz")
    pose = arrays["poses"][int(frame)][None].astype(np.float32).astype(np.float64)
    betas = arrays["betas"][None].astype(np.float32).astype(np.float64)
    with_root = model.pose(betas, pose)[0]
    pose[:, :3] = 0
    without = model.pose(betas, pose)[0]
    centred = lambda x: x - x.mean(axis=0)  # noqa: E731
    np.testing.assert_allclose(ds.vertices[i], centred(without), atol=1e-5)
    # the orientation removed is the root rotation: rotating the mesh by it gives the sequence's mesh
    R0 = rodrigues(arrays["poses"][int(frame), :3].astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(centred(without) @ R0.T, centred(with_root), atol=1e-5)
    assert np.abs(centred(with_root) - centred(without)).max() > 0.05
    # reading: one mesh, a slice, an index array, a mask; the same meshes on a training device
    np.testing.assert_array_equal(ds.vertices[[i, i + 1]], ds.vertices[i : i + 2])
    np.testing.assert_array_equal(np.asarray(ds.vertices[i : i + 1])[0], ds.vertices[i])
    mask = np.zeros(len(ds), bool)
    mask[[2, 5]] = True
    np.testing.assert_array_equal(ds.vertices[mask], ds.vertices[[2, 5]])
    np.testing.assert_array_equal(ds.vertices.on("cpu")[torch.tensor([i, 3])].numpy(), ds.vertices[[i, 3]])
    assert ds.vertices[i, 0].shape == (3,) and ds.vertices[2:4, 0].shape == (2, 3)


def test_generate_poses_each_shape_with_its_own_gender(amass):
    d, written, _ = amass
    ds = load("amass", split="all", **_opts(d))
    female = int(np.flatnonzero(ds.shape_params[:, 16] == 0)[0])
    male = int(np.flatnonzero(ds.shape_params[:, 16] == 1)[-1])
    out = ds.generate(ds.shape_params[[female, male]], ds.pose_params[[male, female]])
    for row, (s, p) in enumerate(((female, male), (male, female))):
        gender = ("female", "male")[int(ds.shape_params[s, 16])]
        ref = BodyModel(d / "smplh" / gender / "model.npz").pose(ds.shape_params[s : s + 1, :16], ds.pose_params[p : p + 1])[0]
        np.testing.assert_allclose(out[row], ref - ref.mean(axis=0), atol=1e-5)
    np.testing.assert_array_equal(ds.generate(ds.shape_params[:3], ds.pose_params[:3]), ds.vertices[:3])


def test_splits(amass):
    d, _, _ = amass
    parts = {s: load("amass", split=s, **_opts(d)) for s in ("train", "validation", "test", "all")}
    for split, ds in parts.items():
        subs = {p.split("/")[0] for p in ds.paths}
        assert subs == ({k for k, v in SUBJECTS.items() if v == split} if split != "all" else set(SUBJECTS)), split
        assert isinstance(ds.vertices, ModelMeshes)
    assert sum(len(parts[s]) for s in ("train", "validation", "test")) == len(parts["all"])
    by_subject = {s: load("amass", split=s, split_by="subjects", test_fraction=0.25, **_opts(d)) for s in ("train", "test")}
    names = [{ds.subject_names[i] for i in np.unique(ds.subjects)} for ds in by_subject.values()]
    assert not names[0] & names[1] and len(names[1]) == 2 and len(names[0]) == 6


def test_the_smplx_release_with_its_model(amass):
    d, _, written = amass
    ds = load("amass", split="test", **_opts(d, "smplx", "smplx"))
    assert ds.pose_params.shape[1] == 165 and "SMPL-X" in ds.description and ds.num_vertices == V
    assert all(p.endswith(("_stageii.npz#" + p.split("#")[1])) for p in ds.paths)
    path, frame = ds.paths[0].split("#")
    arrays = written[d / "smplx_release" / path]
    pose = arrays["poses"][int(frame)][None].astype(np.float32).astype(np.float64)
    pose[:, :3] = 0
    ref = BodyModel(d / "smplx" / f"SMPLX_{str(arrays['gender']).upper()}.npz").pose(
        arrays["betas"][None].astype(np.float32).astype(np.float64), pose)[0]
    np.testing.assert_allclose(ds.vertices[0], ref - ref.mean(axis=0), atol=1e-5)


def _posed(arrays, betas, pose, num_betas):
    """The reference mesh of a model file's arrays: its first ``num_betas`` shape directions only."""
    from warpshape.datasets.lbs import blend_and_skin
    from warpshape.synthetic import smpl_family_parents

    kind = {52: "smplh", 55: "smplx"}[arrays["kintree_table"].shape[1]]
    out = blend_and_skin(arrays["v_template"], arrays["shapedirs"][:, :, :num_betas], arrays["posedirs"],
                         arrays["J_regressor"], arrays["weights"], smpl_family_parents(kind),
                         np.asarray(betas, np.float64)[None, :num_betas], np.asarray(pose, np.float64)[None])[0]
    return out - out.mean(axis=0)


def test_smplx_release_with_a_v1_0_model_drops_the_betas_it_has_no_directions_for(amass, tmp_path, capsys):
    """A v1.0 SMPL-X file packs 10 shape and 10 expression directions: AMASS's 16 betas must not reach the
    expression ones."""
    d, _, written = amass
    files = {}
    for k, g in enumerate(("female", "male", "neutral")):
        files[g] = body_model_arrays("smplx", V, num_betas=20, seed=30 + k)
        write_body_model(tmp_path / "smplx10" / f"SMPLX_{g.upper()}.npz", files[g])
    ds = load("amass", split="test", cache=False, **_opts(d, "smplx", body_model=str(tmp_path / "smplx10")))
    assert re.search(r"warning: amass: .*16 betas.*10 shape directions.*betas 10-15 are dropped", capsys.readouterr().err)
    assert ds.shape_params.shape[1] == 11 and "betas 10-15 of the sequences dropped" in ds.description
    for i in (0, len(ds) - 1):
        path, frame = ds.paths[i].split("#")
        arrays = written[d / "smplx_release" / path]
        pose = arrays["poses"][int(frame)].astype(np.float32).astype(np.float64)
        pose[:3] = 0
        betas = arrays["betas"].astype(np.float32)
        np.testing.assert_allclose(ds.vertices[i], _posed(files[str(arrays["gender"])], betas, pose, 10), atol=1e-5)


def test_the_mano_sites_smplh_pickles(amass, tmp_path, capsys):
    """mano_v1_2/models/ ships SMPLH_female.pkl and SMPLH_male.pkl, with 10 shape directions."""
    d, written, _ = amass
    site = tmp_path / "mano_v1_2" / "models"
    files = {}
    for k, g in enumerate(("male", "female")):
        files[g] = body_model_arrays("smplh", V, num_betas=10, seed=10 + k)
        write_body_model(site / f"SMPLH_{g}.pkl", files[g])
    ds = load("amass", split="all", cache=False, **_opts(d, body_model=str(site)))
    assert re.search(r"warning: amass: .*16 betas.*10 shape directions.*betas 10-15 are dropped", capsys.readouterr().err)
    assert "female: SMPLH_female.pkl" in ds.description and "betas 10-15 of the sequences dropped" in ds.description
    path, frame = ds.paths[5].split("#")
    arrays = written[d / "smplh_release" / path]
    pose = arrays["poses"][int(frame)].astype(np.float32).astype(np.float64)
    pose[:3] = 0
    np.testing.assert_allclose(ds.vertices[5], _posed(files[str(arrays["gender"])], arrays["betas"].astype(np.float32),
                                                      pose, 10), atol=1e-5)


def test_linked_sub_datasets_are_followed(amass, tmp_path):
    """A sub-dataset folder may be a link (AMASS unpacked elsewhere); a link back up is not followed twice."""
    import shutil

    d, _, _ = amass
    real = d / "smplh_release"
    root = tmp_path / "root"
    shutil.copytree(real / "ACCAD", root / "ACCAD")
    (root / "CMU").symlink_to(real / "CMU", target_is_directory=True)
    (root / "ACCAD" / "accad_0" / "up").symlink_to(root, target_is_directory=True)  # a loop
    ds = load("amass", split="all", cache=False, **_opts(d, root=str(root)))
    full = load("amass", split="all", **_opts(d))
    keep = [i for i, p in enumerate(full.paths) if p.split("/")[0] in ("ACCAD", "CMU")]
    assert list(ds.paths) == [full.paths[i] for i in keep] and ds.num_subjects == 4
    np.testing.assert_array_equal(ds.pose_params, full.pose_params[keep])


def test_a_poses_member_of_a_newer_npy_format(amass, tmp_path):
    """A sequence whose poses.npy is of format 3.0 (NumPy writes it for non-latin-1 headers) reads alike."""
    import zipfile

    d, written, _ = amass
    path, arrays = next(iter(written.items()))
    target = tmp_path / "v3" / "CMU" / "01" / "01_poses.npz"
    target.parent.mkdir(parents=True)
    with zipfile.ZipFile(target, "w") as z:
        for key, value in arrays.items():
            with z.open(key + ".npy", "w") as fh:
                np.lib.format.write_array(fh, np.asarray(value), version=(3, 0) if key == "poses" else None)
    ds = load("amass", split="all", cache=False, **_opts(d, root=str(tmp_path / "v3")))
    want = arrays["poses"][selected_frames(len(arrays["poses"]), 10, 0.9)].astype(np.float32)
    want[:, :3] = 0
    assert len(want) > 5
    np.testing.assert_array_equal(ds.pose_params, want)


def test_a_wrong_body_model_is_refused_before_the_sequences_are_read(amass, tmp_path, monkeypatch):
    import warpshape.datasets.amass as amass_module

    d, _, _ = amass
    monkeypatch.setenv("WARPSHAPE_CACHE", str(tmp_path / "cache"))

    def scan(*args, **kwargs):
        raise AssertionError("the sequences were read")

    monkeypatch.setattr(amass_module, "_scan", scan)
    with pytest.raises(ValueError, match=r"_stageii\.npz: a SMPL-X sequence \(poses of 165 numbers a frame\), but the body model"):
        load("amass", split="all", **_opts(d, "smplx", "smplh"))
    assert not list((tmp_path / "cache").rglob("amass-*"))


def _train_main(capsys, *args):
    from warpshape.cli.train import main

    try:
        code = main(list(args))
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr()


def test_bad_input_is_one_line_and_exit_2(amass, tmp_path, capsys):
    d, _, _ = amass
    root, model = d / "smplh_release", d / "smplh"
    bad = tmp_path / "bad"
    (bad / "CMU" / "01").mkdir(parents=True)
    np.savez(bad / "CMU" / "01" / "01_poses.npz", betas=np.zeros(16), gender=np.array("male"), trans=np.zeros((5, 3)))
    empty = tmp_path / "empty"
    (empty / "CMU").mkdir(parents=True)
    only_male = tmp_path / "only_male"
    write_body_model(only_male / "male" / "model.npz", body_model_arrays("smplh", V, seed=10))
    mano = tmp_path / "MANO_RIGHT.pkl"
    arrays = body_model_arrays("mano", 100)
    del arrays["hands_components"]
    write_body_model(mano, arrays)
    with_model = tmp_path / "with_model"  # a body model's folder inside the root, not the one given
    write_amass_sequence(with_model / "CMU" / "01" / "01_poses.npz", 50, "male")
    write_body_model(with_model / "smplh" / "male" / "model.npz", body_model_arrays("smplh", V, seed=10))
    odd = tmp_path / "odd"  # a surface model type of no SMPL-family model
    arrays = write_amass_sequence(odd / "CMU" / "01" / "01_stageii.npz", 50, "male", "smplx")
    np.savez(odd / "CMU" / "01" / "01_stageii.npz", **{**arrays, "surface_model_type": np.array("smplxx")})
    train_only = tmp_path / "train_only"  # no test sub-dataset under the root
    write_amass_sequence(train_only / "CMU" / "01" / "01_poses.npz", 300, "male", seed=1)
    write_amass_sequence(train_only / "CMU" / "02" / "01_poses.npz", 300, "female", seed=2)
    out = tmp_path / "run"
    cases = [
        (["--dataset", "amass", "--amass-root", str(root), "--body-model", str(tmp_path / "nowhere")],
         "nowhere: no such file or folder; the body model", "mano.is.tue.mpg.de"),
        (["--dataset", "amass", "--amass-root", str(d / "smplx_release"), "--body-model", str(model)],
         "a SMPL-X sequence (poses of 165 numbers a frame), but the body model", "SMPL+H"),
        (["--dataset", "amass", "--amass-root", str(bad), "--body-model", str(model)], "01_poses.npz: no 'poses' array", ""),
        (["--dataset", "amass", "--amass-root", str(empty), "--body-model", str(model)], "empty: no AMASS sequences", ""),
        (["--dataset", "amass", "--amass-root", str(root), "--body-model", str(only_male)],
         "no female SMPL+H model (female/model.npz", "for the female sequences"),
        (["--dataset", "mano", "--mano-model", str(mano)], "MANO_RIGHT.pkl: no 'hands_components'", "mano.is.tue.mpg.de"),
        (["--dataset", "amass", "--amass-root", str(odd), "--body-model", str(d / "smplx")],
         "01_stageii.npz: surface_model_type 'smplxx' is none of smpl, smplh, smplx", ""),
        (["--dataset", "amass", "--amass-root", str(train_only), "--body-model", str(model)],
         "no sequence of AMASS's test sub-datasets", "--amass-split subjects"),
        (["--dataset", "smal", "--amass-root", str(root)], "--amass-root does not apply to --dataset smal (it takes ",
         "; --amass-root is an option of amass)"),
        (["--dataset", "amass", "--amass-root", str(with_model), "--body-model", str(model)],
         "model.npz: no 'poses' array", "a body-model file, not an AMASS sequence"),
        (["--dataset", "mano", "--mano-model", str(tmp_path / "MANO_RIGHT_missing.pkl")],
         "no such file; MANO (MANO_RIGHT.pkl, MANO_LEFT.pkl) is a registered download from mano.is.tue.mpg.de", ""),
    ]
    for args, message, also in cases:
        code, cap = _train_main(capsys, *args, "--quiet", "--out", str(out))
        assert code == 2, (args, cap.err)
        lines = cap.err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in cap.err, cap.err
        assert message in lines[0] and also in lines[0], (message, lines[0])
        assert not out.exists()  # refused before any work


def test_train_eval_and_retrieve_on_amass(amass, tmp_path, capsys, monkeypatch):
    from warpshape.cli.eval import main as eval_main
    from warpshape.cli.retrieve import main as retrieve_main
    from warpshape.checkpoint import read_checkpoint
    from warpshape.evaluation import pose_transfer_pairs
    from warpshape.mesh import save_mesh
    from warpshape.checkpoint import load_model

    d, _, _ = amass
    out = tmp_path / "run"
    monkeypatch.chdir(d)  # the data given by relative paths, as typed in a shell
    code, cap = _train_main(capsys, "--dataset", "amass", "--amass-root", "smplh_release", "--body-model", "smplh",
                            "--frame-step", "25", "--epochs", "1", "--batch-size", "8",
                            "--shape-dim", "4", "--pose-dim", "8", "--val-pairs", "8", "--quiet", "--out", str(out))
    assert code == 0, cap.err
    assert "AMASS" in cap.out and "epoch 1" in cap.out and "val pose transfer" in cap.out
    # monitored on AMASS's validation sub-datasets, not on its test ones
    validation = load("amass", split="validation", **_opts(d, frame_step=25))
    assert f"{len(validation)} held out (validation split)" in cap.out
    info = read_checkpoint(out)["dataset"]
    assert info["name"] == "amass" and info["options"]["root"] == str((d / "smplh_release").resolve())
    assert info["options"]["body_model"] == str((d / "smplh").resolve())
    monkeypatch.chdir(tmp_path)  # the checkpoint's data found from another folder
    code = eval_main(["--checkpoint", str(out), "--pairs", "8", "--json", str(tmp_path / "r.json")])
    report = json.loads((tmp_path / "r.json").read_text())
    test = load("amass", split="test", **_opts(d, frame_step=25))
    assert code == 0 and report["dataset"] == "amass" and report["split"] == "test" and report["meshes"] == len(test)
    # the pose-transfer error against the body model posed here, independently of generate()
    model = load_model(out)
    one_way = pose_transfer_pairs(test.subjects, 4, 0)
    pairs = np.concatenate([one_way, one_way[:, ::-1]])
    errors = []
    for a, b in pairs:
        gender = ("female", "male", "neutral")[int(test.shape_params[a, 16])]
        truth = BodyModel(d / "smplh" / gender / "model.npz").pose(test.shape_params[a : a + 1, :16],
                                                                   test.pose_params[b : b + 1])[0]
        with torch.no_grad():
            pred = model.transfer(torch.as_tensor(test.vertices[[a]]), torch.as_tensor(test.vertices[[b]]))[0].double().numpy()
        errors.append(1000 * np.linalg.norm((pred - pred.mean(0)) - (truth - truth.mean(0)), axis=1).mean())
    assert report["pose_transfer_mm"]["mean"] == pytest.approx(float(np.mean(errors)), abs=1e-3)
    assert report["pose_transfer_mm"]["mean"] > 1.0 and "retrieval" in report
    # warpshape-retrieve takes the data-file options too
    save_mesh(tmp_path / "query.obj", test.vertices[0], test.faces)
    capsys.readouterr()
    code = retrieve_main(["--checkpoint", str(out), "--query", str(tmp_path / "query.obj"), "--by", "shape", "--k", "3",
                          "--dataset", "amass", "--amass-root", str(d / "smplh_release"), "--body-model", str(d / "smplh"),
                          "--frame-step", "25"])
    lines = [line for line in capsys.readouterr().out.strip().splitlines() if not line.startswith("(the query")]
    assert code == 0 and len(lines) == 4 and lines[1].split()[-1].startswith("Transitions_mocap/")


def test_retrieval_measures_shape_on_the_betas_alone(amass):
    """The gender column picks the model for generate(); retrieval's E_beta must not count it."""
    from warpshape.evaluation import encode_all, evaluate, retrieval_errors
    from warpshape.model import ModelConfig
    from warpshape.train.trainer import build_model

    d, _, _ = amass
    ds = load("amass", split="all", **_opts(d, frame_step=40))
    assert ds.model_index_columns == 1 and ds.shape_coefficients.shape == (len(ds), 16)
    np.testing.assert_array_equal(ds.shape_coefficients, ds.shape_params[:, :16])
    assert set(ds.subset(np.arange(3)).shape_params[:, 16]) <= {0, 1} and ds.subset([0]).model_index_columns == 1
    model = build_model(ds, ModelConfig(shape_dim=4, pose_dim=8, min_coarse_vertices=30, hops=(1, 1, 1, 1)))
    report = evaluate(model, ds, num_pairs=4)
    beta, theta = encode_all(model, ds.vertices)
    for key, subjects in (("raw", None), ("raw_other_subjects", ds.subjects)):
        want = retrieval_errors(beta, theta, ds.shape_params[:, :16], ds.pose_params, subjects=subjects)
        for by in ("by_beta", "by_theta"):
            assert report["retrieval"][key][by] == pytest.approx(want[by], rel=1e-9), (key, by)


def test_normalisation_is_one_pass_on_the_training_device(amass, monkeypatch):
    """build_model's mean and scale of meshes made on demand: each mesh made once, where training runs,
    and the moments those of the dense array."""
    import warpshape.datasets.parametric as parametric
    from warpshape.model import ModelConfig
    from warpshape.train.trainer import build_model

    d, _, _ = amass
    monkeypatch.setattr(parametric, "CHUNK", 8)  # several chunks
    lazy = load("amass", split="train", **_opts(d, frame_step=40))
    dense = np.asarray(lazy.vertices).astype(np.float64)
    calls, make = [], ModelMeshes.make

    def counting(self, b, t, device=None):
        calls.append((len(b), None if device is None else torch.device(device).type))
        return make(self, b, t, device)

    monkeypatch.setattr(ModelMeshes, "make", counting)
    build_model(lazy, ModelConfig(shape_dim=4, pose_dim=8, min_coarse_vertices=30, hops=(1, 1, 1, 1)), device="cpu")
    assert sum(n for n, _ in calls) == len(lazy) > 16 and {dev for _, dev in calls} == {"cpu"}
    mean, rms = lazy.vertices.moments()
    np.testing.assert_allclose(mean, dense.mean(axis=0), rtol=0, atol=1e-12)
    assert rms == pytest.approx(float(np.sqrt(np.square(dense - dense.mean(axis=0)).mean())), rel=1e-10)


def test_trainer_on_meshes_made_per_batch_equals_it_on_their_array(amass, tmp_path):
    """The trainer's one change: the same meshes, made per batch or held as one array, train alike."""
    import copy
    import dataclasses

    from warpshape.model import ModelConfig
    from warpshape.train.trainer import TrainConfig, Trainer, build_model

    d, _, _ = amass
    lazy = load("amass", split="train", **_opts(d, frame_step=40))
    array = dataclasses.replace(lazy, vertices=np.asarray(lazy.vertices))
    model = build_model(array, ModelConfig(shape_dim=4, pose_dim=8, min_coarse_vertices=30, hops=(1, 1, 1, 1)))
    lazy_model = build_model(lazy, ModelConfig(shape_dim=4, pose_dim=8, min_coarse_vertices=30, hops=(1, 1, 1, 1)))
    np.testing.assert_allclose(lazy_model.data_mean.numpy(), model.data_mean.numpy(), atol=1e-6)
    np.testing.assert_allclose(float(lazy_model.data_std), float(model.data_std), rtol=1e-6)
    config = dict(epochs=1, batch_size=8, val_pairs=0, scale_augmentation="size")
    histories = []
    for data, m in ((array, model), (lazy, copy.deepcopy(model))):
        t = Trainer(m, data, None, TrainConfig(**config), tmp_path / str(len(histories)), quiet=True)
        histories.append([t.train_epoch()[k] for k in ("loss", "loss_cross", "loss_self")])
    np.testing.assert_allclose(histories[1], histories[0], rtol=1e-5)


def test_supervised_targets_are_made_on_the_training_device(amass, tmp_path):
    """The supervised variant's x3-shape-in-x2-pose meshes: made by the torch LBS where training runs, not
    posed through generate() on the CPU and copied, and equal to generate()'s to float32 rounding."""
    import dataclasses

    from warpshape.model import ModelConfig
    from warpshape.train.trainer import TrainConfig, Trainer, build_model

    d, _, _ = amass
    lazy = load("amass", split="train", **_opts(d, frame_step=40))

    def cpu_posing(shape_params, pose_params):
        raise AssertionError("the supervised targets were posed through generate()")

    guarded = dataclasses.replace(lazy, generator=cpu_posing)
    model = build_model(lazy, ModelConfig(shape_dim=4, pose_dim=8, min_coarse_vertices=30, hops=(1, 1, 1, 1)), device="cpu")
    trainer = Trainer(model, guarded, None, TrainConfig(epochs=1, batch_size=8, val_pairs=0, variant="supervised"),
                      tmp_path, device="cpu", quiet=True)
    idx = next(iter(trainer.batches(1)))
    truth = trainer.proxy(idx, None, None, None)
    assert truth.device.type == "cpu" and truth.dtype == torch.float32
    np.testing.assert_allclose(truth.numpy(), lazy.generate(lazy.shape_params[idx[:, 2]], lazy.pose_params[idx[:, 1]]),
                               atol=1e-6)
    assert np.isfinite(trainer.train_epoch()["loss"])


# --------------------------------------------------------------------------------------------------
# MANO
# --------------------------------------------------------------------------------------------------
FLIP = np.tile([1.0, -1.0, -1.0], 16)  # an axis-angle mirrored in x: (x, y, z) -> (x, -y, -z), per joint


def _mirrored(arrays, release_bug=False):
    """A left hand that is the exact mirror of the right (x negated), its pose PCA mirrored with it, with no
    pose correctives (they have no simple mirror); ``release_bug``: its x shape directions left unmirrored,
    as MANO_LEFT.pkl's are."""
    left = dict(arrays)
    flip = np.array([-1.0, 1.0, 1.0])
    left["v_template"] = arrays["v_template"] * flip
    left["shapedirs"] = arrays["shapedirs"] * (flip[:, None] if not release_bug else 1.0)
    left["posedirs"] = np.zeros_like(arrays["posedirs"])
    left["hands_components"] = arrays["hands_components"] * FLIP[3:]
    left["hands_mean"] = arrays["hands_mean"] * FLIP[3:]
    return left


@pytest.fixture
def hands(tmp_path):
    right = body_model_arrays("mano", 200, seed=3)
    right["posedirs"] = np.zeros_like(right["posedirs"])
    write_body_model(tmp_path / "MANO_RIGHT.pkl", right)
    return tmp_path, right


@pytest.mark.parametrize("release_bug", [False, True])
def test_mano_right_and_mirrored_left_hands(hands, release_bug):
    tmp_path, right = hands
    write_body_model(tmp_path / "MANO_LEFT.pkl", _mirrored(right, release_bug))
    ds = load("mano", split="all", model=str(tmp_path / "MANO_RIGHT.pkl"), left_model=str(tmp_path / "MANO_LEFT.pkl"),
              num_shapes=4, num_poses=6)
    assert len(ds) == 24 and ds.num_subjects == 4 and ds.pose_params.shape == (24, 48)
    assert list(ds.shape_params[::6, 10]) == [0, 1, 0, 1] and list(ds.families[::6]) == [0, 1, 0, 1]
    assert ds.model_index_columns == 1 and ds.shape_coefficients.shape == (24, 10)
    # even poses are the model's training poses: hands_mean + coeffs @ components; every pose is kept in
    # the right hand's frame, so a left hand's are the right model's training poses too
    hand = ds.pose_params[0::2, 3:].astype(np.float64)
    coeffs = (hand - right["hands_mean"]) @ np.linalg.inv(right["hands_components"])
    dist = np.abs(coeffs[:, None, :] - right["hands_coeffs"][None]).max(-1).min(-1)
    assert dist.max() < 1e-4 and np.all(ds.pose_params[:, :3] == 0)
    # a mirrored left hand of a shape, in any pose, is that shape's right hand in the same pose
    rng = np.random.default_rng(4)
    beta, pose = rng.standard_normal(10), np.zeros(48)
    pose[3:] = 0.5 * rng.standard_normal(45)
    r = ds.generate(np.append(beta, 0)[None], pose[None])
    np.testing.assert_allclose(ds.generate(np.append(beta, 1)[None], pose[None]), r, atol=1e-5)
    assert np.abs(r).max() > 0.05


def test_a_left_shape_in_a_right_hands_pose_is_its_right_hand_in_that_pose(hands):
    """Table 1's pairs across sides: generate(shape of a left hand, pose of a right hand)."""
    tmp_path, right = hands
    write_body_model(tmp_path / "MANO_LEFT.pkl", _mirrored(right, release_bug=True))
    ds = load("mano", split="all", model=str(tmp_path / "MANO_RIGHT.pkl"), left_model=str(tmp_path / "MANO_LEFT.pkl"),
              num_shapes=4, num_poses=6)
    left_rows, right_rows = np.flatnonzero(ds.families == 1), np.flatnonzero(ds.families == 0)
    a, b = left_rows[[0, 7]], right_rows[[3, 10]]
    as_right = ds.shape_params[a].copy()
    as_right[:, -1] = 0
    np.testing.assert_allclose(ds.generate(ds.shape_params[a], ds.pose_params[b]),
                               ds.generate(as_right, ds.pose_params[b]), atol=1e-5)
    # and a left hand of the data set is its shape's right hand in its (stored) pose
    np.testing.assert_allclose(ds.vertices[a], ds.generate(as_right, ds.pose_params[a]), atol=1e-5)
    # the meshes differ across the pairs: the comparison is of posed hands
    assert np.abs(ds.generate(ds.shape_params[a], ds.pose_params[b]) - ds.vertices[a]).max() > 1e-2


def test_rows_naming_a_model_that_is_not_given_are_refused(hands):
    tmp_path, _ = hands
    right = BodyModel(tmp_path / "MANO_RIGHT.pkl")
    meshes = ModelMeshes([right, None], np.zeros((2, 11), np.float32), np.zeros((2, 48), np.float32))
    with pytest.raises(ValueError, match="shape parameters name model 1, which is not given"):
        meshes.make(np.array([[0.0] * 10 + [0.0], [0.0] * 10 + [1.0]]), np.zeros((2, 48)))
    with pytest.raises(ValueError, match="shape parameters name model 1, which is not given"):
        ModelMeshes([right, None], np.ones((1, 11), np.float32), np.zeros((1, 48), np.float32))


# --------------------------------------------------------------------------------------------------
# COMA's layout at FLAME's size
# --------------------------------------------------------------------------------------------------
def _flame_like(holes=4, faces_removed=66):
    """5,023 vertices and 9,976 faces as FLAME: a closed mesh of 5,023 with four disc-shaped holes (eyes,
    mouth, neck), each grown face by face so that no vertex loses all its faces."""
    from warpshape.synthetic import closed_mesh

    v, f = closed_mesh(5023)
    touched = np.zeros(len(v), bool)
    removed = np.zeros(len(f), bool)
    edges = {}
    for i, tri in enumerate(f):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            edges.setdefault(frozenset((tri[a], tri[b])), []).append(i)
    seeds = np.linspace(0, len(f) - 1, holes).astype(int)
    for h, seed in enumerate(seeds):
        want = faces_removed // holes + (h < faces_removed % holes)
        while touched[f[seed]].any():
            seed += 1
        hole = [seed]
        removed[seed] = True
        touched[f[seed]] = True
        while len(hole) < want:
            for i in hole:
                grown = False
                for a, b in ((0, 1), (1, 2), (2, 0)):
                    for j in edges[frozenset((f[i][a], f[i][b]))]:
                        third = [x for x in f[j] if x not in (f[i][a], f[i][b])][0]
                        if not removed[j] and not touched[third]:
                            removed[j], touched[third] = True, True
                            hole.append(j)
                            grown = True
                            break
                    if grown:
                        break
                if grown:
                    break
            else:
                raise AssertionError("the hole cannot grow")
    return v * 0.1, f[~removed]  # FLAME is about 0.2 m across


def test_coma_layout_at_flame_size_builds_a_hierarchy_and_trains(tmp_path):
    from warpshape.mesh import save_mesh
    from warpshape.model import ModelConfig
    from warpshape.train.trainer import PRESET_MODELS, TrainConfig, Trainer, build_model

    v, f = _flame_like()
    assert (len(v), len(f)) == (5023, 9976)
    rng = np.random.default_rng(0)
    for s in ("FaceTalk_170725_00137_TA", "FaceTalk_170728_03272_TA", "FaceTalk_170731_00024_TA"):
        shape = v * rng.uniform(0.9, 1.1, 3)
        for e in ("bareteeth", "high_smile"):
            for k in range(3):
                bend = 0.02 * (k + 1) * np.sin(3 * shape[:, 1:2] / 0.1)
                save_mesh(tmp_path / "coma" / s / e / f"{e}.{k:06d}.ply", shape + bend * [1, 0, 0], f)
    train = load(str(tmp_path / "coma"), split="train", test_fraction=0.34)
    assert train.num_vertices == 5023 and train.expression_names == ("bareteeth", "high_smile")
    model = build_model(train, ModelConfig(**PRESET_MODELS["quick"], shape_dim=4, pose_dim=4))
    sizes = [lv.num_vertices for lv in model.hierarchy]
    assert sizes[0] == 5023 and len(sizes) >= 3 and sizes[-1] >= 100
    t = Trainer(model, train, None, TrainConfig(epochs=1, batch_size=4, val_pairs=0), tmp_path / "run", quiet=True)
    record = t.train_epoch()
    assert np.isfinite(record["loss"]) and record["steps"] == 3
