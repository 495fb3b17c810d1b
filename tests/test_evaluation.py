"""Evaluation metrics on hand-made cases, and the user-facing CLIs on a tiny trained model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from warpshape.datasets import load
from warpshape.evaluation import (
    axis_angle_to_quaternion,
    evaluate,
    pca_project,
    pmd,
    pose_transfer_errors,
    pose_transfer_pairs,
    pose_distance_features,
    retrieval_errors,
    retrieval_references,
    same_subject_pairs,
)
from warpshape.mesh import save_mesh
from warpshape.model import ModelConfig, ShapePoseAutoencoder

TINY = dict(num_shapes=6, num_poses=4, vertices=500, test_fraction=0.34)


@pytest.fixture(scope="module")
def held_out():
    return load("smal", split="test", quiet=True, **TINY)


class Oracle(torch.nn.Module):
    """Looks meshes up in the dataset and answers with the generator's truth, plus a fixed offset."""

    def __init__(self, ds, offset=(0.0, 0.0, 0.0)):
        super().__init__()
        self.ds = ds
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.offset = torch.tensor(offset, dtype=torch.float32)

    def _index(self, x):
        flat = torch.as_tensor(self.ds.vertices).reshape(len(self.ds), -1)
        return torch.cdist(x.reshape(len(x), -1), flat).argmin(dim=1).numpy()

    def transfer(self, xa, xb):
        a, b = self._index(xa), self._index(xb)
        truth = self.ds.generate(self.ds.shape_params[a], self.ds.pose_params[b])
        return torch.as_tensor(truth) + self.offset


def test_pose_transfer_error_identity_and_offset(held_out):
    pairs = pose_transfer_pairs(held_out.subjects, 10, seed=3)
    assert np.all(held_out.subjects[pairs[:, 0]] != held_out.subjects[pairs[:, 1]])
    np.testing.assert_array_equal(pairs, pose_transfer_pairs(held_out.subjects, 10, seed=3))
    zero = pose_transfer_errors(Oracle(held_out), held_out, pairs)
    assert np.abs(zero).max() < 1e-3  # float32 round-off only, in mm
    # A rigid offset is removed by centring (the protocol compares centred meshes, no alignment) ...
    shifted = pose_transfer_errors(Oracle(held_out, (0.003, 0.0, 0.004)), held_out, pairs)
    assert np.abs(shifted).max() < 1e-3


@pytest.mark.parametrize("plus", ["alternate", "three fifths"])
def test_pose_transfer_error_known_value(held_out, plus):
    v = held_out.num_vertices
    # P vertices move by +5 mm along x, the other V - P by -5 mm: the mean displacement is 5 u mm with
    # u = (2 P - V) / V. Centring subtracts it, leaving 5 (1 - u) on P vertices and 5 (1 + u) on the
    # rest: a mean of 5 (1 - u^2) mm (alternating signs: u = 0 for even V, 1 / V for odd V).
    p = (v + 1) // 2 if plus == "alternate" else (3 * v) // 5
    positive = torch.arange(v) % 2 == 0 if plus == "alternate" else torch.arange(v) < p

    class Bumped(Oracle):
        def transfer(self, xa, xb):  # ... but a per-vertex displacement is not removed by centring
            out = super().transfer(xa, xb)
            sign = torch.where(positive, 1.0, -1.0)[None, :, None]
            return out + 0.005 * sign * torch.tensor([1.0, 0.0, 0.0])

    pairs = pose_transfer_pairs(held_out.subjects, 6, seed=1)
    err = pose_transfer_errors(Bumped(held_out), held_out, pairs)
    u = (2 * p - v) / v
    # float32 round-off leaves a relative error of about 1e-6 here; 5 sqrt(1 - u^2) would be 2 % off in
    # the "three fifths" case (u = 0.2), 2000 times the tolerance.
    np.testing.assert_allclose(err, 5.0 * (1 - u**2), rtol=1e-5)


def test_pmd_by_hand():
    truth = np.random.default_rng(0).standard_normal((2, 50, 3))
    assert np.allclose(pmd(truth + np.array([1.0, -2.0, 0.5]), truth), 0)  # bounding-box centred
    pred = truth.copy()
    inner = np.argsort(np.abs(truth[0, :, 1]))[0]  # not on the bounding box in y
    pred[0, inner, 1] += 0.1
    np.testing.assert_allclose(pmd(pred, truth), [0.01 / 150, 0.0], atol=1e-15)


def test_retrieval_on_known_codes():
    rng = np.random.default_rng(0)
    shapes = rng.standard_normal((4, 3))
    poses = rng.standard_normal((5, 6)) * 0.3
    s_idx, p_idx = np.meshgrid(np.arange(4), np.arange(5), indexing="ij")
    s_idx, p_idx = s_idx.ravel(), p_idx.ravel()
    shape_params, pose_params = shapes[s_idx], poses[p_idx]
    # Perfectly disentangled codes: by beta the same shape is found, by theta the same pose.
    r = retrieval_errors(shape_params, pose_params, shape_params, pose_params)
    assert r["by_beta"]["E_beta"] == 0 and r["by_theta"]["E_theta"] == 0
    assert r["by_beta"]["E_theta"] > 0.1 and r["by_theta"]["E_beta"] > 0.1
    # Restricted to other subjects, retrieval by beta cannot find the same shape.
    r2 = retrieval_errors(shape_params, pose_params, shape_params, pose_params, subjects=s_idx)
    assert r2["by_beta"]["E_beta"] > 0 and r2["by_theta"]["E_theta"] == 0
    # Swapped codes swap the answers.
    r3 = retrieval_errors(pose_params, shape_params, shape_params, pose_params)
    assert r3["by_theta"]["E_beta"] == 0 and r3["by_beta"]["E_theta"] == 0


def test_retrieval_references_against_brute_force():
    rng = np.random.default_rng(3)
    s_idx = np.repeat(np.arange(5), [2, 3, 4, 5, 6])  # unequal subjects: pair and query means differ
    shape_params = rng.standard_normal((5, 3))[s_idx]
    pose_params = 0.3 * rng.standard_normal((20, 6))
    q = pose_distance_features(pose_params)
    for subjects in (None, s_idx):
        refs = retrieval_references(shape_params, pose_params, subjects)
        allowed = ~np.eye(20, dtype=bool) if subjects is None else s_idx[:, None] != s_idx[None, :]
        for key, x in (("E_beta", shape_params), ("E_theta", q)):
            per_query = [np.mean([np.linalg.norm(x[i] - x[j]) for j in range(20) if allowed[i, j]]) for i in range(20)]
            assert refs["chance"]["by_beta"][key] == pytest.approx(np.mean(per_query), rel=1e-12)
            assert refs["chance"]["by_theta"][key] == refs["chance"]["by_beta"][key]
        gt = refs["ground_truth"]
        # Retrieving by the ground truth finds the exact pose, and (unless barred) the exact shape.
        assert gt["by_theta"]["E_theta"] < refs["chance"]["by_theta"]["E_theta"]
        assert gt["by_beta"]["E_beta"] == (0 if subjects is None else pytest.approx(
            np.mean([min(np.linalg.norm(shape_params[i] - shape_params[j]) for j in range(20) if allowed[i, j])
                     for i in range(20)])))
    with pytest.raises(ValueError, match="no other mesh"):
        retrieval_references(shape_params[:4], pose_params[:4], np.zeros(4))


def test_pca_dims_and_quaternions():
    x = np.random.default_rng(1).standard_normal((30, 2)) @ np.random.default_rng(2).standard_normal((2, 8))
    p = pca_project(x, 5)
    assert p.shape == (30, 5)
    d = lambda a: np.linalg.norm(a[:, None] - a[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(p), d(x), atol=1e-9)  # rank-2 data: distances are kept
    assert pca_project(x, 20).shape == (30, 8)
    q = axis_angle_to_quaternion(np.array([[0, 0, 0], [np.pi / 2, 0, 0], [0, 0, -1.5 * np.pi]]))
    np.testing.assert_allclose(q[0], [1, 0, 0, 0])
    np.testing.assert_allclose(q[1], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    assert q[2, 0] >= 0 and np.isclose(np.linalg.norm(q[2]), 1)


def test_same_subject_pairs(held_out):
    pairs = same_subject_pairs(held_out.subjects, 20)
    assert np.all(held_out.subjects[pairs[:, 0]] == held_out.subjects[pairs[:, 1]])
    assert np.all(pairs[:, 0] != pairs[:, 1])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from warpshape.train.trainer import TrainConfig, Trainer

    out = tmp_path_factory.mktemp("run")
    train = load("smal", split="train", quiet=True, **TINY)
    val = load("smal", split="test", quiet=True, **TINY)
    torch.manual_seed(0)
    cfg = ModelConfig(shape_dim=4, pose_dim=8, shape_channels=(4, 8, 8), pose_channels=(8, 8, 16),
                      decoder_channels=(16, 8, 8), factors=(4, 4, 4), hops=(2, 1, 1), dilation=(1, 1, 1))
    model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, cfg)
    t = Trainer(model, train, val, TrainConfig(epochs=1, batch_size=8, val_pairs=8), out, device="cpu",
                dataset_info={"name": "smal", "options": TINY}, quiet=True)
    t.fit(log=lambda s: None)
    return out / "checkpoint.pt", model.eval(), val


def test_evaluate_report(trained):
    _, model, val = trained
    report = evaluate(model, val, num_pairs=8)
    for key in ("pose_transfer_mm", "pmd", "reconstruction_mm", "cross_reconstruction_mm", "retrieval"):
        assert key in report, key
    assert report["pose_transfer_mm"]["pairs"] == 8
    assert report["pose_transfer_mm"]["median"] <= report["pose_transfer_mm"]["p90"]
    assert report["retrieval"]["pca_dims"] == [4, 8]
    plain = val.subset(np.arange(len(val)))
    plain.generator = None
    report = evaluate(model, plain, num_pairs=8)
    assert "pose_transfer_mm" not in report and "generate" in report["skipped"]["pose_transfer_mm"]
    assert "cross_reconstruction_mm" in report


@pytest.fixture
def cli(capsys):
    """``cli(tool, *args)``: ``warpshape.cli.<tool>.main(args)`` in this process (a fresh Python costs
    more than most of these runs), reported as ``subprocess.run`` would: returncode, stdout, stderr."""
    import importlib
    import types

    def run(tool, *args):
        main = importlib.import_module(f"warpshape.cli.{tool}").main
        capsys.readouterr()
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code
        out = capsys.readouterr()
        if isinstance(code, str):  # sys.exit("message"): printed, exit status 1
            return types.SimpleNamespace(returncode=1, stdout=out.out, stderr=out.err + code + "\n")
        return types.SimpleNamespace(returncode=code or 0, stdout=out.out, stderr=out.err)

    return run


def test_cli_eval_transfer_interpolate_retrieve(trained, tmp_path, cli):
    ckpt, model, val = trained
    faces = val.faces
    for i in range(3):
        save_mesh(tmp_path / "in" / f"m{i}.obj", val.vertices[i], faces)
    save_mesh(tmp_path / "motion" / "a.ply", val.vertices[4], faces)
    save_mesh(tmp_path / "motion" / "b.ply", val.vertices[5], faces)

    r = cli("eval", "--checkpoint", str(ckpt), "--json", str(tmp_path / "r.json"), "--pairs", "8")
    assert r.returncode == 0, r.stderr
    assert "pose transfer (mm)" in r.stdout
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["pose_transfer_mm"]["mean"] > 0

    r = cli("transfer", "--checkpoint", str(ckpt), "--shape", str(tmp_path / "in" / "m0.obj"),
             "--pose", str(tmp_path / "in" / "m1.obj"), "-o", str(tmp_path / "out.obj"))
    assert r.returncode == 0, r.stderr
    from warpshape.mesh import load_mesh

    v, f = load_mesh(tmp_path / "out.obj")
    with torch.no_grad():
        x = torch.as_tensor(val.vertices[[0, 1]])
        expect = model.transfer(x[:1], x[1:])[0]
    np.testing.assert_allclose(v, (expect - expect.mean(0)).numpy(), atol=1e-5)
    np.testing.assert_array_equal(f, faces)

    r = cli("transfer", "--checkpoint", str(ckpt), "--shape", str(tmp_path / "in" / "m0.obj"),
             "--pose", str(tmp_path / "motion"), "-o", str(tmp_path / "seq" / "out.obj"),
             "--png", str(tmp_path / "png" / "transfer.png"))
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "seq").iterdir()) == ["out_0000.obj", "out_0001.obj"]

    r = cli("interpolate", "--checkpoint", str(ckpt), "--from", str(tmp_path / "in" / "m0.obj"),
             "--to", str(tmp_path / "in" / "m2.obj"), "--what", "pose", "--steps", "4", "--out", str(tmp_path / "interp"),
             "--png", str(tmp_path / "png" / "interp.png"))
    assert r.returncode == 0, r.stderr
    steps = sorted((tmp_path / "interp").iterdir())
    assert len(steps) == 4
    with torch.no_grad():
        auto = model(torch.as_tensor(val.vertices[:1]))[0]
    np.testing.assert_allclose(load_mesh(steps[0])[0], (auto - auto.mean(0)).numpy(), atol=1e-5)

    r = cli("retrieve", "--checkpoint", str(ckpt), "--query", str(tmp_path / "in" / "m0.obj"),
             "--by", "shape", "--k", "3")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    # the query is in the test split: it is left out, not its own first answer
    assert lines[0].startswith("(the query itself, ") and lines[0].endswith(", is left out)")
    rows = lines[2:]
    assert len(rows) == 3 and "subject" in rows[0] and lines[0][len("(the query itself, "):-len(", is left out)")] \
        not in [row.split(None, 2)[2] for row in rows]
    assert float(rows[0].split()[1]) > 0

    r = cli("retrieve", "--checkpoint", str(ckpt), "--query", str(tmp_path / "in" / "m0.obj"),
             "--by", "pose", "--folder", str(tmp_path / "motion"), "--k", "5", "--png", str(tmp_path / "png" / "ret.png"))
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == 4  # header, two meshes, the PNG line
    import matplotlib.image

    for name in ("transfer.png", "interp.png", "ret.png"):
        img = matplotlib.image.imread(tmp_path / "png" / name)
        assert img[..., :3].std() > 0.05, name


def test_cli_topology_and_argument_errors(trained, tmp_path, cli):
    ckpt, _, val = trained
    import trimesh

    other = trimesh.creation.icosphere(subdivisions=2)
    # Another topology is registered first (tests/test_register.py); one in other units is refused.
    save_mesh(tmp_path / "other.obj", 1000 * other.vertices, other.faces)
    save_mesh(tmp_path / "ok.obj", val.vertices[0], val.faces)
    cases = [
        (["--shape", str(tmp_path / "other.obj"), "--pose", str(tmp_path / "ok.obj")],
         "times the size of the model's template (robust radius 1e+03 against"),
        (["--shape", str(tmp_path / "ok.obj"), "--pose", str(tmp_path / "nothing")], "no such file or folder"),
        (["--shape", str(tmp_path / "ok.obj"), "--pose", str(tmp_path / "ok.obj"), "-o", str(tmp_path / "x.txt")], "output must end"),
    ]
    for extra, message in cases:
        args = ["--checkpoint", str(ckpt), *extra]
        if "-o" not in extra:
            args += ["-o", str(tmp_path / "o.obj")]
        r = cli("transfer", *args)
        assert r.returncode == 2 and message in r.stderr, (extra, r.stderr)
        assert "Traceback" not in r.stderr
    r = cli("eval", "--checkpoint", str(tmp_path / "missing.pt"))
    assert r.returncode == 2 and "no such checkpoint" in r.stderr and "shipped:" in r.stderr
    r = cli("eval")  # argparse's own errors are one line too
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "warpshape-eval: error: the following arguments are required: --checkpoint"]


def _nearest_other_dense(codes, exclude=None):
    """The obvious version: every pairwise squared distance at once, ``(N, N, D)``."""
    d = ((codes[:, None, :] - codes[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    if exclude is not None:
        d = np.where(exclude, np.inf, d)
    return d.argmin(axis=1)


@pytest.mark.parametrize("n, dim", [(1, 3), (2, 1), (37, 5), (300, 112)])
def test_nearest_other_matches_the_dense_version(monkeypatch, n, dim):
    from warpshape import evaluation

    rng = np.random.default_rng(n)
    codes = rng.standard_normal((n, dim))
    codes[n // 2 :: 3] = codes[: len(codes[n // 2 :: 3])]  # exact duplicates: ties resolve alike
    codes = np.round(codes, 1)  # and many equal distances
    subjects = rng.integers(0, 4, n)
    for chunk in (1, 7 * dim, evaluation.NEAREST_CHUNK_ELEMENTS):  # one row, several rows, all rows
        monkeypatch.setattr(evaluation, "NEAREST_CHUNK_ELEMENTS", chunk)
        for exclude in (None, subjects[:, None] == subjects[None, :]):
            got = evaluation.nearest_other(codes, exclude)
            assert got.dtype == np.int64 and got.shape == (n,)
            np.testing.assert_array_equal(got, _nearest_other_dense(codes, exclude))
        # the same bar given as labels, applied chunk by chunk (no N x N mask)
        np.testing.assert_array_equal(evaluation.nearest_other(codes, groups=subjects),
                                      _nearest_other_dense(codes, subjects[:, None] == subjects[None, :]))
    with pytest.raises(ValueError, match="exclude"):
        evaluation.nearest_other(codes, np.zeros((n + 1, n + 1), dtype=bool))


@pytest.mark.parametrize("n, components", [(60, 5), (12, 8)])  # ARPACK's path, and the dense one
def test_pca_reconstruction_errors_against_a_dense_svd(n, components):
    """The linear baseline of Table 3: the error of projecting onto the training meshes' mean and
    leading principal directions, equal to NumPy's full SVD; zero for meshes in that affine space."""
    from warpshape.evaluation import pca_reconstruction_errors

    rng = np.random.default_rng(0)
    train, test = rng.standard_normal((n, 40, 3)), rng.standard_normal((7, 40, 3))
    X = train.reshape(n, -1)
    mean = X.mean(0)
    basis = np.linalg.svd(X - mean, full_matrices=False)[2][:components]
    fit = (test.reshape(7, -1) - mean) @ basis.T @ basis + mean
    want = 1000 * np.linalg.norm((fit - test.reshape(7, -1)).reshape(7, 40, 3), axis=-1).mean(-1)
    got = pca_reconstruction_errors(train, test, components)
    np.testing.assert_allclose(got, want, rtol=1e-8)
    inside = (mean + rng.standard_normal((3, components)) @ basis).reshape(3, 40, 3)
    assert pca_reconstruction_errors(train, inside, components).max() < 1e-8
    with pytest.raises(ValueError, match=f"more than {n} training meshes"):
        pca_reconstruction_errors(train, test, n)
    with pytest.raises(ValueError, match="one topology"):
        pca_reconstruction_errors(train, test[:, :20], components)
