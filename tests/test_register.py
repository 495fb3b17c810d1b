"""Registration of meshes of any topology onto a trained model's template, and the tools that use it.

A tiny quadruped model (500-vertex template) is trained in the module fixture: one epoch of the
trainer, for a real checkpoint, then a few hundred plain auto-encoding steps, which give a usable
decoder in seconds. Its own decoding of a held-out mesh is a mesh it can represent exactly, so the
registration of that mesh, remeshed, measures the registration rather than the tiny model; the
targets on held-out generator meshes with the trained presets are in benchmarks/bench_register.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from warpshape.cli import (transfer as transfer_cli, interpolate as interpolate_cli, retrieve as retrieve_cli,
                           register as register_cli)
from warpshape.datasets import load
from warpshape.mesh import load_mesh, save_mesh
from warpshape.model import ModelConfig
from warpshape.register import RegisterConfig, Registration, axis_angle_matrix, kabsch, register
from warpshape.synthetic import remeshed

TINY = dict(num_shapes=6, num_poses=4, vertices=500, test_fraction=0.2)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from warpshape.train.trainer import TrainConfig, Trainer, build_model

    out = tmp_path_factory.mktemp("run")
    train = load("smal", split="train", quiet=True, **TINY)
    val = load("smal", split="test", quiet=True, **TINY)
    cfg = ModelConfig(shape_dim=4, pose_dim=8, shape_channels=(8, 8), pose_channels=(8, 16),
                      decoder_channels=(16, 8), factors=(4, 4), hops=(1, 1), dilation=(1, 1))
    model = build_model(train, cfg)
    t = Trainer(model, train, val, TrainConfig(epochs=1, batch_size=8, val_pairs=4), out, device="cpu",
                dataset_info={"name": "smal", "options": TINY}, quiet=True)
    t.fit(log=lambda s: None)
    x = torch.as_tensor(train.vertices)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        idx = torch.randint(0, len(x), (16,), generator=g)
        loss = (model(x[idx]) - x[idx]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    t.save()
    model.eval()
    return out / "checkpoint.pt", model, val


@pytest.fixture(scope="module")
def decoded(trained):
    """The model's decoding of a held-out mesh (centred), and that mesh remeshed: half the faces, shuffled,
    1 mm noise."""
    _, model, val = trained
    with torch.no_grad():
        truth = model(torch.as_tensor(val.vertices[:1]))[0].double().numpy()
    truth -= truth.mean(0)
    v, f = remeshed(truth, val.faces, seed=0)
    return truth, v, f


@pytest.fixture(scope="module")
def registered(trained, decoded):
    _, model, _ = trained
    _, v, f = decoded
    return register(model, v, f)


def _angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def test_rotation_helpers():
    w = torch.tensor([[0.3, -0.2, 0.5], [0.0, 0.0, 0.0], [1e-6, 0.0, 0.0]], dtype=torch.float64)
    r = axis_angle_matrix(w)
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(r.numpy(), Rotation.from_rotvec(w.numpy()).as_matrix(), atol=1e-12)
    w.requires_grad_(True)
    assert torch.autograd.gradcheck(axis_angle_matrix, (w,))
    x = np.random.default_rng(0).normal(size=(20, 3))
    rot = Rotation.random(random_state=1).as_matrix()
    rk, tk = kabsch(x, x @ rot.T + [1.0, 2.0, 3.0])
    np.testing.assert_allclose(rk, rot, atol=1e-10)
    np.testing.assert_allclose(tk, [1.0, 2.0, 3.0], atol=1e-10)


def test_a_mesh_of_the_template_topology_is_its_own_registration(trained):
    """After a random rigid motion and scaling (declared as its unit), a mesh in the template's topology
    comes back as it is, every vertex its own correspondence; the similarity found takes it back to
    the model's frame."""
    from scipy.spatial.transform import Rotation

    _, model, val = trained
    x = val.vertices[2].astype(np.float64)
    rot = Rotation.random(random_state=3).as_matrix()
    s = 37.0  # the file's unit: 1/37 m
    moved = (s * x @ rot.T + [5.0, -2.0, 40.0]).astype(np.float32)
    reg = register(model, moved, val.faces, scale=1 / s)
    assert isinstance(reg, Registration) and reg.same_topology
    assert np.abs(reg.vertices - moved).max() / s * 1000 <= 1.0  # within 1 mm: it is the input
    corner = reg.faces[reg.correspondence_faces]  # (N, 3)
    assert np.all(corner[np.arange(len(x)), reg.correspondence_bary.argmax(1)] == np.arange(len(x)))
    assert np.all(reg.correspondence_bary.max(1) == 1.0) and np.all(reg.residuals_mm == 0)
    # The model's frame does not depend on how the mesh was moved: the unmoved mesh finds the same one.
    here = register(model, x, val.faces)
    np.testing.assert_allclose(reg.canonical, here.canonical, atol=1e-4)
    assert _angle_deg(reg.rotation @ rot @ here.rotation.T) < 0.1
    np.testing.assert_allclose(reg.canonical.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(reg.to_model(moved), reg.canonical, atol=1e-4)
    np.testing.assert_allclose(reg.to_input(reg.canonical), moved, rtol=1e-5, atol=1e-3)
    err = np.linalg.norm(reg.canonical - (x - x.mean(0)) @ kabsch(x, reg.canonical)[0].T, axis=1)
    assert err.max() * 1000 < 1.0  # the canonical mesh is the input, rigidly moved


def test_a_remeshed_mesh_registers(trained, decoded, registered):
    """The model's own decoding of a held-out mesh, remeshed to half its faces, shuffled, with 1 mm
    noise: the registration finds it within 5 mm (mean over vertices) beyond the distance the remeshing
    itself put between the truth and the input, several times closer than the mean shape placed by the
    rigid alignment alone, and lies on the input's surface."""
    _, model, _ = trained
    truth, v, f = decoded
    reg = registered
    assert not reg.same_topology and reg.vertices.shape == truth.shape and np.array_equal(reg.faces, model.faces.numpy())
    err = np.linalg.norm(reg.vertices - truth, axis=1).mean() * 1000
    rigid = register(model, v, f, config=RegisterConfig(fit_iterations=0, encode_depths=(), refine_iterations=0))
    with torch.no_grad():
        mean_shape = rigid.to_input(model.decode(*model.encode(model.template[None]))[0].numpy())
    start = np.linalg.norm(rigid.vertices - truth, axis=1).mean() * 1000
    # How far the truth's own vertices lie from the input's surface: what half the faces lost.
    from warpshape.surface import SurfaceBVH, surface_points

    bvh = SurfaceBVH(torch.as_tensor(v), f)
    t32 = torch.as_tensor(truth, dtype=torch.float32)
    lost = float((surface_points(bvh.points, bvh.faces, *bvh.closest(t32))[0] - t32).norm(dim=-1).mean()) * 1000
    print(f"registration error {err:.2f} mm, rigid start {start:.2f} mm, the truth to the input's surface {lost:.2f} mm")
    assert err <= 5.0 + lost, (err, lost)
    assert err < 0.25 * start, (err, start)
    assert mean_shape.shape == truth.shape
    # (the template side stays farther: simplification to half the faces cut the tiny decoder's sharp tips off)
    assert reg.residual_mm["mean"] <= 3.0 and reg.residual_mm["template_mean"] <= 10.0, reg.residual_mm
    assert reg.beta.shape == (4,) and reg.theta.shape == (8,)
    np.testing.assert_allclose(reg.to_model(reg.vertices), reg.canonical, atol=1e-4)


def test_meshes_as_simplifiers_and_scans_leave_them_register(trained, decoded, registered, tmp_path, capsys):
    """Fins (an edge in three faces), duplicate and degenerate faces and a loose piece, as simplifiers and
    scans leave them: registered as the clean mesh is, with a note of what was found and done."""
    ckpt, model, _ = trained
    truth, v, f = decoded
    far = v[f[0]].mean(0) + 0.01 * (v[f[0, 1]] - v[f[0, 0]])  # a fin: a third face on the edge of face 0
    piece = v[f[1]] + np.array([0.0, 0.0, 0.002])  # a loose sliver just off the surface
    vv = np.concatenate([v, far[None], piece])
    n = len(v)
    ff = np.concatenate([f, f[:2, ::-1], f[2:3], [[f[0, 0], f[0, 1], n]], [[n + 1, n + 2, n + 3]],
                         [[f[3, 0], f[3, 0], f[3, 1]]]])
    reg = register(model, vv, ff)
    assert reg.notes[:3] == ["removed 1 degenerate face and 3 duplicate faces",
                             "1 edge in more than two faces (kept: closest points need no manifold)",
                             "2 separate pieces (all fitted)"]
    err = np.linalg.norm(reg.vertices - truth, axis=1).mean() * 1000
    clean = np.linalg.norm(registered.vertices - truth, axis=1).mean() * 1000
    assert err <= 1.2 * clean + 1.0, (err, clean)
    save_mesh(tmp_path / "fins.ply", vv, ff)
    assert register_cli.main(["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "fins.ply"), "-o",
                              str(tmp_path / "r.ply")]) == 0
    assert "removed 1 degenerate face and 3 duplicate faces" in capsys.readouterr().out


def test_simplifier_output_registers(trained, decoded):
    """fast-simplification with its defaults, the input the registration once refused."""
    import fast_simplification

    _, model, _ = trained
    truth, _, _ = decoded
    vs, fs = fast_simplification.simplify(truth.astype(np.float32), model.faces.numpy().astype(np.int32), 0.5)
    reg = register(model, vs, fs)
    assert np.linalg.norm(reg.vertices - truth, axis=1).mean() * 1000 <= 10.0


def _nonsense(model):
    """A triangle, a sphere and a cube, each of the template's size: inputs no registration should pass."""
    import trimesh

    from warpshape.units import mesh_size

    size = float(mesh_size(model.template.numpy()))
    out = {}
    for name, m in (("triangle", trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)),
                    ("sphere", trimesh.creation.icosphere(subdivisions=3)),
                    ("cube", trimesh.creation.box().subdivide().subdivide())):
        v = np.asarray(m.vertices, dtype=np.float64)
        v -= v.mean(0)
        out[name] = (v * size / float(mesh_size(v)), np.asarray(m.faces))
    return out


def test_a_registration_says_when_it_failed(trained, decoded, registered, tmp_path, capsys, monkeypatch):
    """The trust measure: both directions, coverage, area and how far the refinement had to go. A real
    input passes it; a triangle, a sphere and a cube fail it, and the command writes nothing (exit 1, one
    line) unless told to keep what it found."""
    import warpshape.register as registration

    ckpt, model, _ = trained
    assert registered.failed is None, registered.trust
    t = registered.trust
    assert t["coverage_input"] >= 0.95 and t["coverage_template"] >= 0.95 and 0.7 <= t["area_ratio"] <= 1.4, t
    made = []  # the registrations the command makes, each checked as it is (one registration per input)
    real = registration.register
    monkeypatch.setattr(registration, "register", lambda *a, **k: made.append(real(*a, **k)) or made[-1])
    for name, (v, f) in _nonsense(model).items():
        save_mesh(tmp_path / f"{name}.ply", v, f)
        out = tmp_path / f"{name}.out.ply"
        capsys.readouterr()
        code = register_cli.main(["--checkpoint", str(ckpt), "--mesh", str(tmp_path / f"{name}.ply"), "-o",
                                  str(out), "--correspondence", str(tmp_path / f"{name}.npz")])
        (reg,) = made
        made.clear()
        assert reg.failed, (name, reg.trust)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 1 and len(err) == 1 and "the registration failed" in err[0] and "nothing written" in err[0]
        assert not out.exists() and not (tmp_path / f"{name}.npz").exists()
    # kept when asked, with the figures and the reason in the correspondence file
    assert register_cli.main(["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "sphere.ply"), "-o",
                              str(tmp_path / "kept.ply"), "--correspondence", str(tmp_path / "kept.npz"),
                              "--keep-failed"]) == 1
    c = np.load(tmp_path / "kept.npz")
    assert str(c["failed"]) and 0 <= float(c["trust_coverage_template"]) <= 1 and (tmp_path / "kept.ply").exists()
    # a transfer onto such a mesh is refused, not a deformed sphere
    _, good, gf = decoded
    save_mesh(tmp_path / "good.ply", good, gf)
    with pytest.raises(SystemExit) as e:
        transfer_cli.main(["--checkpoint", str(ckpt), "--shape", str(tmp_path / "sphere.ply"), "--pose",
                           str(tmp_path / "good.ply"), "-o", str(tmp_path / "t.ply")])
    assert e.value.code == 2 and "its registration onto the model's template failed" in capsys.readouterr().err


def test_the_correspondence_maps_the_template_onto_the_input(decoded, registered):
    """Each input vertex's template face and barycentric coordinates, evaluated on the registered
    template, land back on that input vertex, within its residual, which is small."""
    _, v, _ = decoded
    reg = registered
    fi, bary = reg.correspondence_faces, reg.correspondence_bary
    assert fi.shape == (len(v),) and bary.shape == (len(v), 3) and fi.min() >= 0 and fi.max() < len(reg.faces)
    assert np.all(bary >= -1e-5) and np.allclose(bary.sum(1), 1.0, atol=1e-5)
    points = (bary[..., None] * reg.vertices[reg.faces[fi]]).sum(1)
    d = np.linalg.norm(points - v, axis=1) * 1000
    np.testing.assert_allclose(d, reg.residuals_mm, atol=1e-2)
    assert np.median(d) <= 2.0 and reg.residual_mm["p90"] == pytest.approx(np.percentile(d, 90), abs=1e-2)


def test_refusals_name_the_problem(trained, decoded):
    _, model, val = trained
    truth, v, f = decoded
    cases = [
        ((np.zeros((0, 3)), f), "an empty mesh"),
        ((v, None), "no faces \\(a point cloud\\)"),
        ((np.where(np.arange(len(v))[:, None] == 3, np.nan, v), f), "NaN"),
        ((v * 1000, f), "times the size of the model's template.*--scale"),
        ((v, np.stack([f[:, 0], f[:, 0], f[:, 1]], 1)), "the input's faces have no area"),
        ((v, f + len(v)), "out of range"),
    ]
    for (verts, faces), message in cases:
        with pytest.raises(ValueError, match=message):
            register(model, verts, faces)
    assert register(model, v * 1000, f, scale=0.001, config=RegisterConfig(fit_iterations=5, refine_iterations=1))
    with pytest.raises(ValueError, match="scale"):
        register(model, v, f, scale=-1.0)
    with pytest.raises(ValueError, match="unit factor to metres from 1e-06 to 1e"):
        register(model, v, f, scale=1e300)
    # the advice follows the size: metres read as millimetres, and no unit at all
    with pytest.raises(ValueError, match=r"pass --scale 1 \(a file in metres\)"):
        register(model, v, f, scale=0.001)
    with pytest.raises(ValueError, match="no common unit explains that"):
        register(model, v * 1e-4, f)
    with pytest.raises(ValueError, match="keep"):
        RegisterConfig(keep=0)


# --------------------------------------------------------------------------------------------------
# the command-line tools
# --------------------------------------------------------------------------------------------------
def _refused(main, argv, capsys, match):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and match in err, err


def test_register_cli(trained, decoded, tmp_path, capsys):
    ckpt, model, _ = trained
    _, v, f = decoded
    save_mesh(tmp_path / "scan.ply", v * 100, f)  # centimetres
    out = tmp_path / "out" / "registered.obj"
    argv = ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "scan.ply"), "-o", str(out), "--scale", "0.01",
            "--correspondence", str(tmp_path / "c.npz"), "--png", str(tmp_path / "reg.png")]
    assert register_cli.main(argv) == 0
    said = capsys.readouterr().out
    assert "registered" in said and "residual mean" in said and "coverage" in said
    rv, rf = load_mesh(out)
    np.testing.assert_array_equal(rf, model.faces.numpy())
    c = np.load(tmp_path / "c.npz")
    assert c["faces"].shape == (len(v),) and c["bary"].shape == (len(v), 3) and c["residual_mm"].shape == (len(v),)
    # in the file's units: the correspondence lands near the scan's vertices (centimetres)
    points = (c["bary"][..., None] * rv[c["template_faces"][c["faces"]]]).sum(1)
    assert np.median(np.linalg.norm(points - v * 100, axis=1)) * 10 <= 2.0  # mm
    import matplotlib.image

    assert matplotlib.image.imread(tmp_path / "reg.png")[..., :3].std() > 0.05


def test_register_cli_refuses_bad_input_before_any_work(trained, decoded, tmp_path, capsys):
    ckpt, _, _ = trained
    _, v, f = decoded
    (tmp_path / "empty.obj").write_text("")
    import trimesh

    trimesh.PointCloud(v).export(tmp_path / "cloud.ply")
    bad = v.copy()
    bad[7, 1] = np.nan
    (tmp_path / "nan.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in bad)
                                      + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    save_mesh(tmp_path / "mm.ply", v * 1000, f)
    (tmp_path / "zero.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in v)
                                       + "".join(f"f {a} {b} {c}\n" for a, b, c in f))  # 0-based: an exporter bug
    cases = [("empty.obj", "an empty mesh"), ("cloud.ply", "no faces (a point cloud)"), ("nan.obj", "NaN"),
             ("mm.ply", "times the size of the model's template"),
             ("zero.obj", "the file was written with 0-based face indices")]
    for name, message in cases:
        out = tmp_path / f"{name}.out.ply"
        _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / name), "-o", str(out)],
                 capsys, message)
        assert not out.exists()
    _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "mm.ply"), "-o",
                                  str(tmp_path / "mm.ply")], capsys, "is also an input")
    _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "mm.ply"), "-o",
                                  str(tmp_path / "o.ply"), "--up", "w"], capsys, "expected an axis")
    _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "mm.ply"), "-o",
                                  str(tmp_path / "o.ply"), "--scale", "0"], capsys, "must be a finite number > 0")
    for extreme in ("1e300", "1e-300", "1e39"):
        _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "mm.ply"), "-o",
                                          str(tmp_path / "o.ply"), "--scale", extreme], capsys,
                 "a unit factor to metres lies between 1e-06 and 1e+06")
    for where in ("/proc/c.npz", "/sys/c.npz"):  # root passes the permission bits; no file can be made there
        _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "mm.ply"), "-o",
                                          str(tmp_path / "o.ply"), "--scale", "0.001", "--correspondence", where],
                 capsys, "takes no new file")
    _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "mm.ply"), "-o",
                                      str(tmp_path / "o.ply"), "--scale", "0.001", "--correspondence",
                                      str(tmp_path / "x.npz"), "--png", str(tmp_path / "x.npz")], capsys,
             "name the same file")
    _refused(register_cli.main, ["--checkpoint", str(ckpt), "--mesh", str(tmp_path / "mm.ply"), "-o",
                                      str(tmp_path / "o.ply"), "--seed", str(2**70)], capsys, "a seed is at most")
    assert not (tmp_path / "o.ply").exists() and not (tmp_path / "x.npz").exists()


def test_transfer_onto_a_foreign_mesh_keeps_its_own_vertices_and_faces(trained, decoded, tmp_path, capsys):
    """The shape source in another topology: the result is that mesh, with its own vertex count and faces
    (moved as its registration moved), in its own units; pose sources of any topology are registered."""
    ckpt, model, val = trained
    _, v, f = decoded
    save_mesh(tmp_path / "shape.ply", v * 100, f)  # centimetres
    save_mesh(tmp_path / "pose.obj", val.vertices[3], val.faces)
    # the model's own decoding of another held-out mesh, remeshed: a pose source this small test model can
    # register (its raw held-out meshes lie beyond its decoder, and the trust measure says so)
    with torch.no_grad():
        other = model(torch.as_tensor(val.vertices[2:3]))[0].double().numpy()
    pv, pf = remeshed(other - other.mean(0), val.faces, seed=5)
    save_mesh(tmp_path / "pose_other.ply", pv * 100, pf)
    out = tmp_path / "out.ply"
    argv = ["--checkpoint", str(ckpt), "--shape", str(tmp_path / "shape.ply"), "--pose", str(tmp_path / "pose.obj"),
            str(tmp_path / "pose_other.ply"), "-o", str(out), "--scale", "0.01"]
    assert transfer_cli.main(argv) == 0
    for k in range(2):
        rv, rf = load_mesh(tmp_path / f"out_{k:04d}.ply")
        assert rv.shape == v.shape
        np.testing.assert_array_equal(rf, f)
        # moved, in centimetres, and still a quadruped of the input's size
        moved = np.linalg.norm(rv - v * 100, axis=1)
        assert 0.1 < np.median(moved) and np.ptp(rv, axis=0).max() < 2 * np.ptp(v * 100, axis=0).max()
    capsys.readouterr()
    # The template-topology result is what the carried displacement follows: carrying the registered
    # mesh's own pose changes the input by no more than the model's auto-encoding error.
    from warpshape.applications import transfer
    from warpshape.inputs import read_model_mesh
    from warpshape.register import carry_displacement

    canonical, reg = read_model_mesh(tmp_path / "shape.ply", model, 0.01)
    same = carry_displacement(reg, v * 100, reg.canonical)
    np.testing.assert_allclose(same, v * 100, atol=1e-4)
    auto = transfer(model, canonical, canonical[None])[0]
    carried = carry_displacement(reg, v * 100, auto)
    auto_err = np.linalg.norm(auto - canonical, axis=1)  # metres, per template vertex
    moved = np.linalg.norm(carried - v * 100, axis=1) / 100
    assert moved.max() <= auto_err.max() + 1e-6 and moved.mean() > 0.1 * auto_err.mean()


def test_retrieve_and_interpolate_take_foreign_meshes(trained, decoded, tmp_path, capsys):
    ckpt, _, val = trained
    _, v, f = decoded
    save_mesh(tmp_path / "q.ply", v, f)
    (tmp_path / "gallery").mkdir()
    for i in range(2):
        save_mesh(tmp_path / "gallery" / f"g{i}.obj", val.vertices[i + 1], val.faces)
    assert retrieve_cli.main(["--checkpoint", str(ckpt), "--query", str(tmp_path / "q.ply"), "--by", "shape",
                          "--folder", str(tmp_path / "gallery"), "--k", "2"]) == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 3
    assert interpolate_cli.main(["--checkpoint", str(ckpt), "--from", str(tmp_path / "q.ply"), "--to",
                             str(tmp_path / "gallery" / "g0.obj"), "--what", "pose", "--steps", "3",
                             "--out", str(tmp_path / "interp")]) == 0
    steps = sorted((tmp_path / "interp").iterdir())
    assert len(steps) == 3 and load_mesh(steps[0])[0].shape == val.vertices[0].shape
