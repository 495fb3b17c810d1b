"""Shipped models: packed from a checkpoint, loaded by name in every command and in Python, with their
cards and held-out samples; meshes to try them on from warpshape-export; the model files in the wheel."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

import warpshape
from warpshape import checkpoint, export, models
from warpshape.cli import export as export_cli
from warpshape.cli import eval as eval_cli, transfer as transfer_cli
from warpshape.checkpoint import read_checkpoint
from warpshape.mesh import load_mesh
from warpshape.checkpoint import load_model

from test_robustness import npz, refused, run  # noqa: F401  (fixtures)

CARD = dict(summary="a test model", data="tiny spheres", preset="quick", epochs=1, seed=0, trained="today",
            commit="0000000", training_minutes=0.1, machine="idle", parameters=1, file_kib=1, licence="MIT",
            command="warpshape-train --dataset tiny.npz", eval={})


@pytest.fixture()
def shipped(run, tmp_path, monkeypatch):
    """The 1-epoch run packed as the shipped model ``tiny`` of a package folder of the test's own."""
    folder = tmp_path / "package"
    folder.mkdir()
    monkeypatch.setattr(checkpoint, "MODELS_DIR", folder)
    models.pack(run, folder / "tiny.pt", CARD, num_samples=3)
    return folder / "tiny.pt"


def test_a_packed_model_loads_by_name_with_float32_weights(shipped, run):
    assert models.names() == ["tiny"]
    model = warpshape.load_model("tiny")
    trained = read_checkpoint(run)["model"]
    learnt = {k for k, _ in model.named_parameters()}
    for k, v in model.state_dict().items():
        assert v.dtype == trained[k].dtype  # float32 restored, index buffers as they were
        if k in learnt:  # the weights: the trained ones rounded to float16
            assert torch.equal(v, trained[k].half().float()), k
        else:  # buffers as trained
            assert torch.equal(v, trained[k]), k
    raw = torch.load(shipped, weights_only=True)
    assert "optimizer" not in raw and raw["format"] == models.MODEL_FORMAT
    assert learnt and all(raw["model"][k].dtype == torch.float16 for k in learnt)


def test_the_card_and_the_samples_agree_with_the_shipped_weights(shipped):
    card = models.card("tiny")
    assert card["licence"] == "MIT" and card["command"].startswith("warpshape-train")
    s = models.samples("tiny")
    assert s["vertices"].shape[0] == 3 and len(set(s["subjects"])) == 1  # the tiny test split: one subject
    again = models.sample_errors(load_model("tiny"), s["vertices"], s["pairs"], s["truth"])
    assert again["reconstruction"] == pytest.approx(card["samples_mm"]["reconstruction"], rel=1e-6)


def test_a_path_that_exists_wins_over_a_name(shipped, run, tmp_path, monkeypatch):
    import shutil

    monkeypatch.chdir(tmp_path)
    shutil.copytree(run, tmp_path / "tiny")
    ckpt = read_checkpoint("tiny")
    assert ckpt["format"] != models.MODEL_FORMAT and "optimizer" in ckpt  # the folder's training checkpoint
    (tmp_path / "tiny" / "checkpoint.pt").unlink()  # a folder of the name, holding no run, still wins: said so
    with pytest.raises(ValueError, match=r"no such checkpoint; the folder tiny here is taken before the shipped"):
        read_checkpoint("tiny")


def test_an_unknown_name_is_one_line_listing_the_shipped_ones(shipped, capsys):
    refused(eval_cli.main, ["--checkpoint", "humanz"], capsys,
            "humanz: no such checkpoint, and no shipped model of that name (shipped: tiny; warpshape-models lists")
    with pytest.raises(ValueError, match=r"shipped: tiny"):
        load_model("humanz")


def test_a_shipped_model_is_not_resumed(shipped, npz, tmp_path, capsys):
    from warpshape.cli import train as train_cli

    out = tmp_path / "r"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(shipped.read_bytes())
    refused(train_cli.main, ["--dataset", str(npz), "--test-fraction", "0.25", "--quiet", "--no-cache", "--out",
                             str(out), "--resume"], capsys, "a shipped model (weights only, no optimiser state)")


def test_exported_meshes_are_read_back_in_the_template_topology(shipped, npz, tmp_path, capsys):
    out = tmp_path / "meshes"
    assert export_cli.main(["--checkpoint", "tiny", "--count", "2", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"wrote {out / 'tiny_0.obj'} (held-out mesh" in said
    model = load_model("tiny")
    samples = models.samples("tiny")
    rows = export.pick_meshes(samples["subjects"], 2, seed=0)
    for k in range(2):
        v, f = load_mesh(out / f"tiny_{k}.obj")
        np.testing.assert_array_equal(f, model.faces.numpy())
        np.testing.assert_allclose(v, samples["vertices"][rows[k]], atol=1e-6)
    # --seed picks other samples
    assert export_cli.main(["--checkpoint", "tiny", "--count", "1", "--seed", "5", "--out", str(tmp_path / "s5")]) == 0
    np.testing.assert_allclose(load_mesh(tmp_path / "s5" / "tiny_0.obj")[0],
                               samples["vertices"][export.pick_meshes(samples["subjects"], 1, seed=5)[0]], atol=1e-6)
    capsys.readouterr()
    assert transfer_cli.main(["--checkpoint", "tiny", "--shape", str(out / "tiny_0.obj"), "--pose",
                              str(out / "tiny_1.obj"), "-o", str(tmp_path / "posed.obj")]) == 0
    posed, faces = load_mesh(tmp_path / "posed.obj")
    assert posed.shape == (model.num_vertices, 3) and np.array_equal(faces, model.faces.numpy())
    # not replaced unless asked; more meshes than the samples come from the dataset
    refused(export_cli.main, ["--checkpoint", "tiny", "--count", "2", "--out", str(out)], capsys,
            "tiny_0.obj (and 1 more) exists; pass --overwrite")
    refused(export_cli.main, ["--checkpoint", "tiny", "--count", "9", "--out", str(out)], capsys,
            "holds 3 held-out meshes; pass --dataset")
    assert export_cli.main(["--dataset", str(npz), "--split", "all", "--count", "5", "--out", str(tmp_path / "all")]) == 0
    written = sorted((tmp_path / "all").glob("tiny_*.obj"))
    assert len(written) == 5
    subjects = [int(line.rsplit("subject ", 1)[1].rstrip(")")) for line in capsys.readouterr().out.splitlines()]
    assert len(set(subjects[:4])) == 4  # one mesh of each of the four subjects before a second of any


def test_pick_meshes_takes_every_subject_before_a_second_mesh_of_any():
    subjects = np.repeat([5, 7, 9], [4, 1, 2])
    rows = export.pick_meshes(subjects, 6, seed=3)
    assert len(set(rows)) == 6 and sorted(subjects[rows[:3]]) == [5, 7, 9]
    assert len(export.pick_meshes(subjects, 100)) == 7


@pytest.mark.parametrize("name", models.names())
def test_each_shipped_model_reproduces_its_card_on_its_samples(name):
    """Loaded by name on the CPU, no network and no training: the held-out errors on its shipped meshes
    equal its card's (within 2 %)."""
    model = load_model(name)
    card, s = models.card(name), models.samples(name)
    got = models.sample_errors(model, s["vertices"], s["pairs"], s["truth"])
    for key in ("reconstruction", "pose_transfer"):
        if card["samples_mm"][key] is not None:
            assert got[key] == pytest.approx(card["samples_mm"][key], rel=0.02), key
    assert model.num_vertices == s["vertices"].shape[1]


def test_the_shipped_models_are_the_documented_ones_and_small():
    shipped = models.names()
    assert {"smal", "humans"} <= set(shipped)
    total = sum(models.path_of(n).stat().st_size for n in shipped)
    assert total <= 30 * 2**20


def test_the_wheel_holds_the_shipped_models(tmp_path):
    """``pip wheel`` of the repository: the model files are package data, and load from the wheel's copy."""
    from pathlib import Path

    import shutil

    root = Path(__file__).resolve().parents[1]
    source = tmp_path / "source"  # a copy: building writes build/ and *.egg-info/ beside the sources
    shutil.copytree(root, source, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__",
                                                                 "runs", ".pytest_cache"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path), str(source)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    wheel = next(tmp_path.glob("warpshape-*.whl"))
    assert wheel.stat().st_size <= 40 * 2**20
    with zipfile.ZipFile(wheel) as z:
        inside = {n for n in z.namelist() if n.startswith("warpshape/models/") and n.endswith(".pt")}
        assert inside == {f"warpshape/models/{n}.pt" for n in models.names()}
        name = sorted(inside)[0]
        z.extract(name, tmp_path / "unpacked")
    ckpt = read_checkpoint(tmp_path / "unpacked" / name)
    assert ckpt["format"] == models.MODEL_FORMAT and ckpt["card"]["licence"]


def test_warpshape_models_lists_and_shows_the_cards(shipped, capsys):
    from warpshape.cli import models as cli

    assert cli.main([]) == 0
    assert capsys.readouterr().out == "tiny     quick preset, 1 epochs; held out: n/a; 1 KiB. a test model\n"
    assert cli.main(["tiny"]) == 0
    card = capsys.readouterr().out
    assert card.startswith("## tiny") and "| licence | MIT |" in card and "`warpshape-train --dataset tiny.npz`" in card
    assert cli.main(["--markdown"]) == 0 and capsys.readouterr().out.startswith("# Shipped models")
    refused(cli.main, ["humanz"], capsys, "humanz: no shipped model of that name (shipped: tiny)")
