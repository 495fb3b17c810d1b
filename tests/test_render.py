"""Pictures: PNGs are written, not blank, sized by their layout; bad input is refused; the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

matplotlib = pytest.importorskip("matplotlib")
trimesh = pytest.importorskip("trimesh")

from warpshape import render  # noqa: E402
from warpshape.cli import render as render_cli  # noqa: E402
from warpshape.mesh import save_mesh  # noqa: E402


@pytest.fixture(scope="module")
def ball():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    return np.asarray(m.vertices, dtype=np.float32), np.asarray(m.faces, dtype=np.int64)


def _poses(v, n, seed=0):
    """``n`` squashed, stretched copies of ``v``: distinct meshes of one topology."""
    rng = np.random.default_rng(seed)
    return np.stack([v * rng.uniform(0.6, 1.4, size=3).astype(np.float32) for _ in range(n)])


def _image(path):
    import matplotlib.image as mpimg

    assert path.is_file() and path.stat().st_size > 1000
    return mpimg.imread(path)[..., :3]


def _not_blank(img):
    """The picture has content: pixels vary, and a fair share differ from the panel/background grey."""
    assert img.std() > 0.03
    background = np.array(render.PANEL_COLOR)
    drawn = np.abs(img - background).max(axis=-1) > 0.08
    white = (img > 0.98).all(axis=-1)
    assert (drawn & ~white).mean() > 0.02


def test_render_mesh_draws_shaded_faces(ball):
    v, f = ball
    drawn = render.render_mesh(v, f)
    fig = drawn.ax.figure
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3] / 255.0
    _not_blank(img)
    # Lambert shading: the lit and the unlit side of a sphere differ clearly.
    mesh_pixels = img[np.abs(img - np.array(render.PANEL_COLOR)).max(axis=-1) > 0.1]
    assert np.ptp(mesh_pixels.mean(axis=-1)) > 0.3
    assert drawn.mappable is None


def test_vertex_values_give_a_colorbar_mappable(ball):
    v, f = ball
    drawn = render.render_mesh(v, f, vertex_values=1000 * np.abs(v[:, 0]), view="smal")
    assert drawn.mappable is not None
    assert drawn.mappable.norm.vmin == 0.0


def test_view_basis_is_orthonormal_and_quadruped_faces_right():
    b = render.View().basis()
    np.testing.assert_allclose(b @ b.T, np.eye(3), atol=1e-12)
    side = render.View(azimuth=0, elevation=0).basis()
    np.testing.assert_allclose(side[0], [1, 0, 0], atol=1e-12)  # forward (+x) to the screen's right
    np.testing.assert_allclose(side[1], [0, 1, 0], atol=1e-12)  # up (+y) up the screen
    with pytest.raises(ValueError, match="perpendicular"):
        render.View(up="y", forward="-y").basis()
    with pytest.raises(ValueError, match="axis"):
        render.View(up="w").basis()


def test_pose_transfer_grid_size_scales_with_rows_and_cols(tmp_path, ball):
    v, f = ball
    small = render.pose_transfer_grid(_poses(v, 1), _poses(v, 2), _poses(v, 2)[None], f, tmp_path / "a" / "g1.png")
    big_poses = _poses(v, 3, seed=1)
    big = render.pose_transfer_grid(_poses(v, 3), big_poses, np.stack([big_poses] * 3), f, tmp_path / "g2.png",
                                    ground_truth=np.stack([big_poses * 1.01] * 3), title="grid")
    a, b = _image(small), _image(big)
    _not_blank(a)
    _not_blank(b)
    assert b.shape[0] > a.shape[0] * 1.4 and b.shape[1] > a.shape[1] * 1.2


def test_interpolation_and_retrieval_write_pngs(tmp_path, ball):
    v, f = ball
    strip = render.interpolation_strip(_poses(v, 5), f, tmp_path / "strip.png", label="shape")
    two = render.interpolation_strip(np.stack([_poses(v, 5), _poses(v, 5, 2)]), f, tmp_path / "two.png",
                                     label=["shape", "pose"])
    rows = render.retrieval_rows(_poses(v, 2), np.stack([_poses(v, 3), _poses(v, 3, 3)]), f,
                                 tmp_path / "ret.png", distances=np.ones((2, 3)))
    for p in (strip, two, rows):
        _not_blank(_image(p))
    assert _image(two).shape[0] > 1.6 * _image(strip).shape[0]
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary files


def test_training_curves(tmp_path):
    lines = [{"epoch": e, "loss": 1 / e, "loss_cross": 0.9 / e, "loss_self": 1.1 / e, "seconds": 2.0,
              "arap_share": 0.1, **({"val_pose_transfer_mm": 50 / e} if e % 2 else {})} for e in range(1, 6)]
    metrics = tmp_path / "run" / "metrics.jsonl"
    metrics.parent.mkdir()
    metrics.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    with_val = _image(render.training_curves(metrics, tmp_path / "c.png"))
    metrics.write_text("\n".join(json.dumps({k: x[k] for k in x if k != "val_pose_transfer_mm"}) for x in lines))
    without = _image(render.training_curves(metrics, tmp_path / "c2.png"))
    assert with_val.std() > 0.03 and without.std() > 0.03
    assert with_val.shape[1] > without.shape[1]  # a second panel for the held-out error
    metrics.write_text("{not json\n")
    with pytest.raises(ValueError, match="JSON"):
        render.training_curves(metrics, tmp_path / "c3.png")


def test_bad_input_raises(tmp_path, ball):
    v, f = ball
    p = tmp_path / "x.png"
    with pytest.raises(ValueError, match="out of range"):
        render.render_mesh(v, f + len(v))
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        render.render_mesh(bad, f)
    with pytest.raises(ValueError, match="vertex_values"):
        render.render_mesh(v, f, vertex_values=np.zeros(len(v) - 1))
    with pytest.raises(ValueError, match="results"):
        render.pose_transfer_grid(_poses(v, 2), _poses(v, 3), _poses(v, 3)[None], f, p)
    with pytest.raises(ValueError, match="pose_sources"):
        render.pose_transfer_grid(_poses(v, 1), _poses(v, 2)[:, :-1], _poses(v, 2)[None], f, p)
    with pytest.raises(ValueError, match="shape_titles"):
        render.pose_transfer_grid(_poses(v, 1), _poses(v, 2), _poses(v, 2)[None], f, p, shape_titles=["a", "b"])
    with pytest.raises(ValueError, match="distances"):
        render.retrieval_rows(_poses(v, 1), _poses(v, 2)[None], f, p, distances=np.ones((1, 3)))
    with pytest.raises(ValueError, match="preset"):
        render.interpolation_strip(_poses(v, 2), f, p, view="fish")
    assert not p.exists()


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "warpshape.cli.render", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def _main(capsys, *args):
    """``warpshape-render ARGS`` in this process (a fresh Python costs more than a picture), reported as
    :func:`_cli` reports the program: returncode, stdout, stderr."""
    import types

    capsys.readouterr()
    try:
        code = render_cli.main([str(a) for a in args])
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return types.SimpleNamespace(returncode=code or 0, stdout=out.out, stderr=out.err)


def test_cli_mesh_row_and_curves(tmp_path, ball, capsys):
    v, f = ball
    files = []
    for i, m in enumerate(_poses(v, 2)):
        files.append(tmp_path / f"m{i}.{('obj', 'ply')[i]}")
        save_mesh(files[-1], m, f)
    out = tmp_path / "pics" / "row.png"
    r = _main(capsys, *files, "-o", out, "--azimuth", "10", "--up", "z", "--forward", "x")
    assert r.returncode == 0, r.stderr
    _not_blank(_image(out))
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text(json.dumps({"epoch": 1, "loss": 0.2, "loss_cross": 0.1, "loss_self": 0.3, "seconds": 1}))
    r = _main(capsys, "--curves", metrics, "-o", tmp_path / "curves.png")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "curves.png").stat().st_size > 1000


@pytest.mark.parametrize("args", [
    [],  # no -o
    ["-o", "x.png"],  # nothing to draw
    ["missing.obj", "-o", "x.png"],
    ["--curves", "missing.jsonl", "-o", "x.png"],
    ["--checkpoint", "missing.pt", "-o", "x.png"],
    ["--checkpoint", "missing.pt", "--grid", "0", "-o", "x.png"],
    ["a.obj", "--curves", "m.jsonl", "-o", "x.png"],
    ["--curves", "m.jsonl", "-o", "x.jpg"],
    ["--curves", "m.jsonl", "--view", "fish", "-o", "x.png"],
])
def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, monkeypatch, capsys, args):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        render_cli.main(args)
    assert exit_.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warpshape-render: error:"), lines


def test_cli_bad_argument_in_a_subprocess_has_no_traceback(tmp_path):
    r = _cli("--curves", tmp_path / "missing.jsonl", "-o", tmp_path / "x.png")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "no such metrics file" in r.stderr, r.stderr


def test_scale_each_fills_panels(tmp_path, ball):
    v, f = ball
    sizes = np.stack([v * 0.1, v * 3.0])
    shared = _image(render.mesh_row([(m, f) for m in sizes], tmp_path / "s.png"))
    each = _image(render.mesh_row([(m, f) for m in sizes], tmp_path / "e.png", scale="each"))
    grey = lambda img: (np.abs(img - np.array(render.PANEL_COLOR)).max(axis=-1) > 0.1).mean()  # noqa: E731
    assert grey(each) > grey(shared) * 1.2  # the small sphere now fills its panel too
    with pytest.raises(ValueError, match="scale"):
        render.mesh_row([(v, f)], tmp_path / "x.png", scale="big")


def test_dataset_views_stand_each_dataset_upright(tmp_path):
    """A body 1.8 m tall along +z (anny's up axis) is drawn taller than wide with the humans view that
    dataset_view gives anny's data, and lying down with the quadruped's +y-up view."""
    box = trimesh.creation.box(extents=(0.4, 0.3, 1.8))
    v, f = np.asarray(box.vertices, dtype=np.float32), np.asarray(box.faces, dtype=np.int64)

    def extent(view):
        img = _image(render.mesh_row([(v, f)], tmp_path / "b.png", view=view))
        drawn = np.abs(img - np.array(render.PANEL_COLOR)).max(axis=-1) > 0.25  # the box, not its shadow
        rows, cols = np.flatnonzero(drawn.any(axis=1)), np.flatnonzero(drawn.any(axis=0))
        return np.ptp(rows), np.ptp(cols)

    tall, wide = extent(render.dataset_view("humans"))
    assert tall > 2 * wide
    tall, wide = extent(render.dataset_view("smal-quadruped"))
    assert wide > 1.5 * tall
    assert render.dataset_view("smal-quadruped") == render.VIEWS["smal"] == render.dataset_view("SMAL")
    assert render.dataset_view("faces") == render.VIEWS["faces"]
    assert render.dataset_view("/data/my_scans") == render.View() == render.dataset_view(None)


TINY = dict(num_shapes=6, num_poses=4, vertices=500, test_fraction=0.34)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A one-epoch run on a tiny quadruped set; the grid its trainer drew at the end is kept."""
    from warpshape.render import model_grid
    from warpshape.cli.train import main as train

    out = tmp_path_factory.mktemp("run")
    drawn = []

    def keep(*args, **kwargs):
        drawn.append((args, kwargs))
        return original(*args, **kwargs)

    original = model_grid.pose_transfer_grid
    with pytest.MonkeyPatch.context() as m:
        m.setattr(model_grid, "pose_transfer_grid", keep)
        assert train(["--dataset", "smal", "--num-shapes", "6", "--num-poses", "4", "--vertices", "500",
                      "--test-fraction", "0.34", "--batch-size", "8", "--epochs", "1", "--quiet",
                      "--shape-dim", "4", "--pose-dim", "8", "--out", str(out)]) == 0
    assert (out / "curves.png").is_file() and (out / "pose_transfer.png").is_file()
    return out, drawn


def _cell_errors(args, kwargs):
    """Per-cell mean error (mm) of what a call of ``pose_transfer_grid`` was given."""
    results, truth = np.asarray(args[2]), np.asarray(kwargs["ground_truth"])
    return 1000.0 * np.linalg.norm(results - truth, axis=-1).mean(-1)


def _eval_errors(checkpoint, rows, cols):
    """``warpshape-eval``'s pose-transfer errors (mm) for the test-split pairs (rows x cols)."""
    from warpshape.datasets import load
    from warpshape.evaluation import pose_transfer_errors
    from warpshape.checkpoint import load_model

    ds = load("smal", split="test", quiet=True, **TINY)
    pairs = np.array([(r, c) for r in rows for c in cols])
    return pose_transfer_errors(load_model(checkpoint), ds, pairs).reshape(len(rows), len(cols))


def test_cli_pose_transfer_grid_from_a_checkpoint(tmp_path, run, capsys):
    out = tmp_path / "grid.png"
    r = _main(capsys, "--checkpoint", run[0], "--grid", "2", "-o", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == f"wrote {out}"  # as every other command says it
    img = _image(out)
    _not_blank(img)
    # 3 x 3 panels (margins included) and a colour bar: the true meshes exist for this dataset.
    assert img.shape[0] > 3 * render.PANEL_INCHES * render.DPI * 0.9


def test_grid_captions_are_the_errors_warpshape_eval_reports(tmp_path, run, monkeypatch, capsys):
    """Both grids (the trainer's and ``warpshape-render --checkpoint``'s) compare centred predictions
    with centred truth: every cell's error is ``pose_transfer_errors`` of its pair."""
    from warpshape.datasets import load
    from warpshape.render import model_grid

    folder, drawn = run
    test = load("smal", split="test", quiet=True, **TINY)
    rows, cols = render.grid_indices(test, 4)
    assert len(drawn) == 1  # the trainer's grid, on the held-out split, seen as the dataset is
    assert drawn[0][1]["view"] == render.dataset_view("smal")
    np.testing.assert_allclose(_cell_errors(*drawn[0]), _eval_errors(folder / "checkpoint.pt", rows, cols),
                               rtol=1e-6)

    seen = []
    monkeypatch.setattr(model_grid, "pose_transfer_grid", lambda *a, **k: seen.append((a, k)) or tmp_path / "g.png")
    # three shape rows: two test subjects, one topped up from the training split
    assert render_cli.main(["--checkpoint", str(folder), "--grid", "3", "-o", str(tmp_path / "g.png")]) == 0
    assert "1 shape row(s) come from the train split" in capsys.readouterr().err
    (args, kwargs), = seen
    rows, cols = render.grid_indices(test, 3)
    assert len(rows) == 2 and kwargs["shape_titles"][2].endswith("(train)")
    errors = _cell_errors(args, kwargs)
    np.testing.assert_allclose(errors[:2], _eval_errors(folder / "checkpoint.pt", rows, cols), rtol=1e-6)
    truth = np.asarray(kwargs["ground_truth"])
    assert np.abs(truth.mean(axis=-2)).max() < 1e-6 and np.abs(np.asarray(args[2]).mean(axis=-2)).max() < 1e-6


def test_cli_interpolation_strip_from_a_checkpoint(tmp_path, run, monkeypatch, capsys):
    """``--strip S``: Fig. 6 between two held-out subjects: the shape row ends in the second subject's
    shape in the first one's pose, the pose row in the reverse, and both start at the first mesh's
    reconstruction."""
    from warpshape.datasets import load
    from warpshape.evaluation import centred
    from warpshape.checkpoint import load_model
    from warpshape.render import figures

    seen = []
    original = figures.interpolation_strip
    monkeypatch.setattr(figures, "interpolation_strip", lambda *a, **k: seen.append((a, k)) or original(*a, **k))
    out = tmp_path / "strip.png"
    assert render_cli.main(["--checkpoint", str(run[0]), "--strip", "4", "-o", str(out)]) == 0
    _not_blank(_image(out))
    (args, kwargs), = seen
    rows = np.asarray(args[0])
    assert rows.shape[:2] == (2, 4) and kwargs["view"] == render.dataset_view("smal")
    test = load("smal", split="test", quiet=True, **TINY)
    a, b = (torch.as_tensor(test.vertices[i][None]) for i in render.strip_indices(test))
    model = load_model(run[0] / "checkpoint.pt")
    with torch.no_grad():
        np.testing.assert_allclose(rows[:, 0], centred(model(a)).expand(2, -1, -1).numpy(), atol=1e-5)
        np.testing.assert_allclose(rows[0, -1], centred(model.transfer(b, a))[0].numpy(), atol=1e-5)
        np.testing.assert_allclose(rows[1, -1], centred(model.transfer(a, b))[0].numpy(), atol=1e-5)
    r = _main(capsys, "--strip", "1", "--checkpoint", run[0], "-o", tmp_path / "x.png")
    assert r.returncode == 2 and "--strip must be between 2 and 12" in r.stderr
    r = _main(capsys, "a.obj", "--strip", "3", "-o", tmp_path / "x.png")
    assert r.returncode == 2 and "give --checkpoint" in r.stderr


class _Oracle(torch.nn.Module):
    """Answers with the generator's truth for the nearest stored meshes, moved by a rigid offset."""

    def __init__(self, ds, offset):
        super().__init__()
        self.ds, self.w = ds, torch.nn.Parameter(torch.zeros(1))
        self.offset = torch.tensor(offset, dtype=torch.float32)

    def _index(self, x):
        return torch.cdist(x.reshape(len(x), -1), torch.as_tensor(self.ds.vertices).reshape(len(self.ds), -1)).argmin(1)

    def transfer(self, xa, xb):
        a, b = self._index(xa).numpy(), self._index(xb).numpy()
        return torch.as_tensor(self.ds.generate(self.ds.shape_params[a], self.ds.pose_params[b])) + self.offset


def test_transfer_cells_centre_predictions_as_the_truth():
    from warpshape.datasets import load

    test = load("smal", split="test", quiet=True, **TINY)
    rows, cols = render.grid_indices(test, 4)
    oracle = _Oracle(test, (1.0, -0.5, 0.25))  # an un-centred but otherwise perfect model
    oracle.train()
    cells = render.transfer_cells(oracle, [(test, i) for i in rows], test, cols, batch_size=3)
    assert oracle.training  # its mode is restored
    assert cells.results.shape == cells.truth.shape == (len(rows), len(cols), test.num_vertices, 3)
    np.testing.assert_array_equal(cells.shapes, test.vertices[rows])
    np.testing.assert_array_equal(cells.poses, test.vertices[cols])
    # centred both, a rigid offset is no error (un-centred, it would be 1146 mm everywhere)
    assert 1000 * np.linalg.norm(cells.results - cells.truth, axis=-1).max() < 1e-3
    assert render.transfer_cells(oracle, [(test, rows[0])], test, cols, truth=False).truth is None
    plain = test.subset(np.arange(len(test)))
    plain.generator = None
    assert render.transfer_cells(oracle, [(test, rows[0])], plain, cols).truth is None
    assert rows == sorted(rows) and cols[0] == 0 and cols[-1] == len(test) - 1
    with pytest.raises(ValueError, match="at least one"):
        render.transfer_cells(oracle, [], test, cols)


def test_cli_refuses_to_write_over_its_input_or_under_a_file(tmp_path, capsys):
    """The output is checked before any work: never one of the inputs, never under a file."""
    metrics = tmp_path / "m.png"  # an input that happens to be named like the output
    metrics.write_text('{"epoch": 1, "loss": 1.0}\n')
    before = metrics.read_bytes()
    for out, why in ((metrics, "is also an input"), (metrics / "x.png", "is a file")):
        with pytest.raises(SystemExit) as exit_:
            render_cli.main(["--curves", str(metrics), "-o", str(out)])
        assert exit_.value.code == 2 and why in capsys.readouterr().err
    assert metrics.read_bytes() == before


def test_strip_indices_pick_the_second_subjects_mesh_least_like_its_first():
    """Two subjects whose meshes all start at the same rest pose: the strip ends at the one mesh of the
    second subject that moved (a neutral-to-neutral strip would show no change of pose)."""
    class Meshes:
        def __init__(self, subjects, vertices):
            self.subjects, self.vertices = subjects, vertices

        def __len__(self):
            return len(self.vertices)

    rng = np.random.default_rng(0)
    rest = rng.normal(size=(30, 3))
    vertices = np.stack([rest, rest + 0.01, rest, rest * 1.1, rest * 1.1 + 0.2, rest * 1.1, rest * 1.1])
    vertices[5, :10] += 0.5  # subject 7's third mesh: a part moved
    ds = Meshes(np.array([3, 3, 3, 7, 7, 7, 7]), vertices)
    # mesh 4 is mesh 3 moved as a whole, which centring removes; mesh 5 changed its pose
    assert render.strip_indices(ds) == (0, 5)
    with pytest.raises(ValueError, match="one subject"):
        render.strip_indices(Meshes(np.zeros(3, int), vertices[:3]))


def test_strip_row_labels_are_wrapped_to_fit_short_rows(tmp_path, ball, monkeypatch):
    """A long row label runs up a row as short as a long animal's panels: it is drawn in lines of at most
    a dozen characters, and a label that already has its own line breaks is kept as written."""
    from matplotlib.axes import Axes

    drawn = []
    original = Axes.text
    monkeypatch.setattr(Axes, "text", lambda self, x, y, s, *a, **k: drawn.append(s) or original(self, x, y, s, *a, **k))
    v, f = ball
    flat = _poses(v, 4) * np.array([3.0, 0.3, 1.0])  # wide and low: short panels
    render.interpolation_strip(np.stack([flat, flat]), f, tmp_path / "s.png",
                               label=["shape code (pose kept)", "pose\ncode (shape kept)"])
    render.interpolation_strip(flat[None], f, tmp_path / "one.png", label="shape interpolation")
    assert "shape code\n(pose kept)" in drawn
    assert "shape\ninterpolation" in drawn  # words are not cut
    assert "pose\ncode (shape kept)" in drawn


@pytest.mark.parametrize("residual_mm", [0.0, 12.5])
def test_the_registration_pictures_colour_bar_is_inside_the_picture(tmp_path, ball, monkeypatch, residual_mm):
    """The colour bar's label and tick labels lie within the figure (a label longer than the bar is broken
    into lines), and an exact registration gets a readable scale instead of one of micrometres."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from warpshape.render import layout

    v, f = ball
    seen = []
    original = layout.save_png

    def check(fig, path):
        renderer = FigureCanvasAgg(fig).get_renderer()
        fig.draw(renderer)
        bar = fig.axes[-1]
        lo, hi = bar.get_ylim()
        drawn = [t for t, y in zip(bar.get_yticklabels(), bar.get_yticks()) if lo <= y <= hi]  # the rest are not drawn
        texts = [bar.yaxis.label, bar.yaxis.get_offset_text(), *drawn]
        for text in texts:
            if text.get_text():
                box = text.get_window_extent(renderer)
                assert 0 <= box.x0 and box.x1 <= fig.bbox.width and 0 <= box.y0 and box.y1 <= fig.bbox.height, \
                    (text.get_text(), box, fig.bbox)
        seen.append((bar.yaxis.label.get_text(), bar.yaxis.get_offset_text().get_text()))
        return original(fig, path)

    monkeypatch.setattr(layout, "save_png", check)
    residuals = np.full(len(v), residual_mm, dtype=np.float32)
    render.registration_figure(v, f, v, f, residuals, tmp_path / "reg.png")
    (label, offset), = seen
    assert " ".join(label.split()) == "distance to the registration (mm)" and offset == ""
