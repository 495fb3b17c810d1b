"""Careless input is refused before it costs anything, in one line, with nothing written or lost; or
it is handled as the user means. One test per finding of a probe of careless and hostile inputs (the
hostile model files are in test_model_files.py)."""

from __future__ import annotations

import stat

import numpy as np
import pytest

from warpshape.cli import transfer as transfer_cli, interpolate as interpolate_cli, retrieve as retrieve_cli
from warpshape.datasets import load
from warpshape.synthetic import write_amass_sequence
from warpshape.cli import train as train_cli

from test_robustness import meshes, npz, refused, run, snapshot, train_args  # noqa: F401  (fixtures)


def test_an_interpolation_of_too_many_steps_is_refused(run, meshes, tmp_path, capsys):
    a, b = meshes
    refused(interpolate_cli.main, ["--checkpoint", str(run), "--from", str(a), "--to", str(b), "--what", "pose",
                                        "--steps", "100000", "--out", str(tmp_path / "i")], capsys, "must be <= 1000")
    assert not (tmp_path / "i").exists()


def test_string_typed_arrays_in_an_npz_are_named(tmp_path, capsys):
    np.savez(tmp_path / "words.npz", vertices=np.array([[["a", "b", "c"]] * 3]), faces=np.array([[0, 1, 2]]),
             subjects=np.array([0]))
    refused(train_cli.main, train_args(tmp_path / "words.npz", tmp_path / "r"), capsys,
            "words.npz: 'vertices' holds <U1 values, not numbers")
    v = np.random.default_rng(0).random((4, 3, 3))
    np.savez(tmp_path / "faces.npz", vertices=v, faces=np.array([["0", "1", "2"]]), subjects=np.array([0, 0, 1, 1]))
    refused(train_cli.main, train_args(tmp_path / "faces.npz", tmp_path / "r"), capsys, "face indices must be integers")
    assert not (tmp_path / "r").exists()


def test_two_outputs_of_one_command_on_one_path(run, meshes, tmp_path, capsys):
    a, b = meshes
    x = tmp_path / "x.obj"
    refused(transfer_cli.main, ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b), "-o", str(x),
                                     "--png", str(x)], capsys, f"-o {x} and --png {x} name the same file")
    out = tmp_path / "interp"
    refused(interpolate_cli.main, ["--checkpoint", str(run), "--from", str(a), "--to", str(b), "--what",
                                        "shape", "--steps", "4", "--out", str(out), "--png",
                                        str(out / "step_002.obj")], capsys, "name the same file")
    assert not x.exists() and not out.exists()


def test_a_read_only_file_in_the_run_folder_is_refused_before_resuming(npz, tmp_path, capsys):
    out = tmp_path / "run"
    assert train_cli.main(train_args(npz, out)) == 0
    metrics = out / "metrics.jsonl"
    metrics.chmod(stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
    before = snapshot(out)
    refused(train_cli.main, train_args(npz, out, "--resume", "--epochs", "2"), capsys,
            f"--resume: {metrics}: is read-only")
    assert snapshot(out) == before  # not an epoch trained, the checkpoint not replaced


def test_resuming_a_finished_run_draws_the_pictures_an_interrupt_left_undrawn(npz, tmp_path, capsys):
    out = tmp_path / "run"
    half = ("--test-fraction", "0.5")  # two held-out subjects: a pose-transfer grid is drawn
    assert train_cli.main(train_args(npz, out, *half)) == 0
    said = capsys.readouterr().out
    assert f"pictures {out / 'curves.png'}, {out / 'pose_transfer.png'}" in said  # the last line names them
    for name in ("curves.png", "pose_transfer.png"):
        (out / name).unlink()  # as a second Ctrl-C while they were drawn leaves them
    assert train_cli.main(train_args(npz, out, *half, "--resume")) == 0
    said = capsys.readouterr().out
    assert "nothing to train" in said and "drew the pictures it had left undrawn" in said
    assert (out / "curves.png").stat().st_size > 0 and (out / "pose_transfer.png").stat().st_size > 0
    assert train_cli.main(train_args(npz, out, *half, "--resume")) == 0  # drawn: nothing more to do
    assert "drew" not in capsys.readouterr().out


def test_a_huge_seed_is_refused_as_a_seed(npz, tmp_path, capsys):
    refused(train_cli.main, train_args(npz, tmp_path / "r", "--seed", str(10**30)), capsys,
            "--seed: a seed is at most 4294967295")
    refused(train_cli.main, train_args(npz, tmp_path / "r", "--dataset-seed", str(2**64)), capsys, "a seed is at most")


def test_extreme_scales_are_refused_up_front(run, meshes, tmp_path, capsys):
    a, b = meshes
    for scale in ("1e300", "1e-300", "1e39"):
        refused(transfer_cli.main, ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b), "-o",
                                         str(tmp_path / "o.obj"), "--scale", scale], capsys,
                "a unit factor to metres lies between 1e-06 and 1e+06")
    assert not (tmp_path / "o.obj").exists()


def test_amass_files_as_they_come_wrong(tmp_path):
    root = tmp_path / "amass"
    seq = root / "CMU" / "01" / "01_poses.npz"
    seq.parent.mkdir(parents=True)
    seq.write_bytes(np.random.default_rng(1).bytes(2048))
    from warpshape.datasets.amass import read_sequence

    with pytest.raises(ValueError, match=r"01_poses\.npz: not an \.npz archive") as e:
        read_sequence(seq)
    assert "allow_pickle" not in str(e.value)
    arrays = write_amass_sequence(seq, 40, "male")
    np.savez(seq, **{**arrays, "poses": arrays["poses"].astype(str)})
    with pytest.raises(ValueError, match=r"01_poses\.npz: 'poses' holds <U\d+ values, not numbers"):
        read_sequence(seq)
    # per-frame betas that agree: the sequence's one row, not "betas 16-639 dropped"
    np.savez(seq, **{**arrays, "betas": np.tile(arrays["betas"][:16], (40, 1))})
    np.testing.assert_array_equal(read_sequence(seq)["betas"], arrays["betas"][:16])
    varying = np.tile(arrays["betas"][:16], (40, 1))
    varying[5, 0] += 1
    np.savez(seq, **{**arrays, "betas": varying})
    with pytest.raises(ValueError, match=r"01_poses\.npz: 'betas': per-frame betas of shape \(40, 16\) that differ"):
        read_sequence(seq)


def test_messages_about_the_input_are_not_python_warnings(tmp_path, sphere, capsys):
    """PYTHONWARNINGS=ignore (or a notebook's filters) must not hide what the user must know."""
    import warnings

    v, f = sphere
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "single.npz", vertices=v[None] * (1 + 0.1 * rng.random((3, 1, 3))), faces=f,
             subjects=np.array([1, 1, 2]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load(tmp_path / "single.npz", split="all")
    assert "warning: " in (err := capsys.readouterr().err) and "subject '2' has a single mesh" in err
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a Python warning would raise here
        load(tmp_path / "single.npz", split="all")
    assert "subject '2' has a single mesh" in capsys.readouterr().err


def test_the_logged_lr_is_the_one_its_epoch_ended_with(npz, tmp_path):
    """Each epoch logs the learning rate of its last step, not the schedule's next one (which, at the end
    of a cosine cycle, is its restart at the full rate)."""
    import json

    out = tmp_path / "run"
    assert train_cli.main(train_args(npz, out, "--epochs", "2", "--lr", "0.001")) == 0
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert records[0]["lr"] > records[1]["lr"]  # the cosine falls over the run
    assert records[1]["lr"] < 0.5e-3  # the last epoch ends near the bottom of its cycle


def test_a_gallery_of_only_the_query_is_one_line(run, meshes, tmp_path, capsys):
    import shutil

    a, _ = meshes
    (tmp_path / "gallery").mkdir()
    shutil.copy(a, tmp_path / "gallery" / "A.obj")
    refused(retrieve_cli.main, ["--checkpoint", str(run), "--query", str(a), "--by", "pose", "--folder",
                                     str(tmp_path / "gallery")], capsys, "the gallery holds only the query itself")
