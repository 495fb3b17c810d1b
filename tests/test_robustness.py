"""Nothing lost, nothing crashes: run folders, checkpoint buffers, .npz data and one-line refusals.

The tools run in-process (``main(argv)``) on a 162-vertex ``.npz`` dataset, which trains an epoch in
about a second.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

from warpshape.cli import experiment as experiment_cli
from warpshape.cli import (eval as eval_cli, transfer as transfer_cli, interpolate as interpolate_cli,
                           retrieve as retrieve_cli)
from warpshape.files import atomic_write
from warpshape.mesh import save_mesh
from warpshape.checkpoint import load_model
from warpshape.cli import train as train_cli
from warpshape.train.rundir import LOCK_NAME, RunLock
from warpshape.train.trainer import Trainer, read_checkpoint


def write_npz(path, subdivisions=2, collapse=False):
    """4 subjects x 3 poses of a stretched, bent icosphere; ``collapse``: every vertex at the origin."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v0 = np.asarray(m.vertices)
    verts, subjects = [], []
    for s in range(4):
        for p in range(3):
            v = v0 * np.array([1.0 + 0.3 * s, 1.0, 1.0 - 0.1 * s])
            v[:, 1] += 0.3 * (p - 1) * v0[:, 0] ** 2
            verts.append(0 * v if collapse else v)
            subjects.append(s)
    np.savez(path, vertices=np.array(verts, np.float32), faces=np.asarray(m.faces), subjects=np.array(subjects))
    return path


@pytest.fixture(scope="module")
def npz(tmp_path_factory):
    return write_npz(tmp_path_factory.mktemp("data") / "tiny.npz")


def train_args(dataset, out, *more):
    return ["--dataset", str(dataset), "--test-fraction", "0.25", "--epochs", "1", "--batch-size", "4",
            "--quiet", "--no-cache", "--out", str(out), *more]


@pytest.fixture(scope="module")
def run(npz, tmp_path_factory):
    """A finished 1-epoch run (``--quiet --no-cache`` on an .npz: both used to be refused)."""
    out = tmp_path_factory.mktemp("runs") / "run"
    assert train_cli.main(train_args(npz, out)) == 0
    return out


@pytest.fixture()
def meshes(npz, tmp_path):
    data = np.load(npz)
    a, b = tmp_path / "A.obj", tmp_path / "B.obj"
    save_mesh(a, data["vertices"][0], data["faces"])
    save_mesh(b, data["vertices"][4], data["faces"])
    return a, b


def refused(main, argv, capsys, match):
    """``main(argv)`` exits with code 2 and one line on stderr containing ``match``."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    assert match in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def snapshot(folder):
    return {p.relative_to(folder).as_posix(): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------------------------------
# run folders
# --------------------------------------------------------------------------------------------------
def test_a_new_run_into_a_folder_holding_one_is_refused(npz, run, tmp_path, capsys):
    before = snapshot(run)
    refused(train_cli.main, train_args(npz, run), capsys, "already holds a run (checkpoint.pt, metrics.jsonl); "
            "pass --resume to continue it or --overwrite to replace it")
    # metrics.jsonl alone is a run too (a different dataset would have been appended to it before)
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "metrics.jsonl").write_text('{"epoch": 1}\n')
    refused(train_cli.main, train_args(npz, tmp_path / "m"), capsys, "already holds a run (metrics.jsonl)")
    refused(train_cli.main, train_args(npz, run, "--resume", "--overwrite"), capsys, "not allowed with")
    assert snapshot(run) == before
    assert (tmp_path / "m" / "metrics.jsonl").read_text() == '{"epoch": 1}\n'


def test_overwrite_replaces_the_run_and_nothing_else(npz, run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(run, out)
    (out / "tensorboard").mkdir(exist_ok=True)
    (out / "tensorboard" / "old-events").write_text("old")
    (out / ".checkpoint.pt.x1y2.tmp").write_bytes(b"half a checkpoint from a kill")
    (out / "notes.txt").write_text("mine")
    assert train_cli.main(train_args(npz, out, "--overwrite", "--epochs", "2")) == 0
    assert [json.loads(x)["epoch"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    assert not (out / "tensorboard" / "old-events").exists() and not (out / ".checkpoint.pt.x1y2.tmp").exists()
    assert (out / "notes.txt").read_text() == "mine" and not (out / LOCK_NAME).exists()


def test_resume_says_when_nothing_is_left_to_train(npz, run, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(run, out)
    before = snapshot(out)
    assert train_cli.main(train_args(npz, out, "--resume")) == 0
    assert "nothing to train: " in capsys.readouterr().out
    assert snapshot(out) == before
    refused(train_cli.main, train_args(npz, out, "--resume", "--shape-dim", "8"), capsys,
            "the model differs from the checkpoint's (shape_dim 16 there, 8 here)")
    refused(train_cli.main, train_args(npz, tmp_path / "empty", "--resume"), capsys, "holds no checkpoint.pt")
    assert snapshot(out) == before and not (tmp_path / "empty").exists()


def test_a_second_process_is_refused_and_a_killed_ones_lock_is_taken_over(npz, tmp_path, capsys):
    out = tmp_path / "run"
    code = ("import time; from warpshape.train.rundir import RunLock; "
            f"RunLock({str(out)!r}).acquire(); print('locked', flush=True); time.sleep(300)")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        refused(train_cli.main, train_args(npz, out), capsys, f"process {holder.pid} is training into this folder")
        assert [p.name for p in out.iterdir()] == [LOCK_NAME]
    finally:
        holder.kill()  # SIGKILL: the holder cleans nothing up
        holder.wait()
    assert (out / LOCK_NAME).read_text().split() == [str(holder.pid)]  # a stale lock, its PID gone
    assert train_cli.main(train_args(npz, out)) == 0
    assert (out / "checkpoint.pt").is_file() and not (out / LOCK_NAME).exists()


def test_the_lock_is_released_on_an_exception(npz, tmp_path, monkeypatch, capsys):
    def boom(self, *a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(Trainer, "fit", boom)
    with pytest.raises(RuntimeError, match="boom"):
        train_cli.main(train_args(npz, tmp_path / "run"))
    assert not (tmp_path / "run").exists()  # the lock made the folder, and took it back empty
    # In-process, a held lock refuses just as another process's does.
    with RunLock(tmp_path / "held"):
        refused(train_cli.main, train_args(npz, tmp_path / "held"), capsys, "is training into this folder")


def test_an_interrupt_says_whether_a_checkpoint_exists(npz, tmp_path, monkeypatch, capsys):
    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "train_epoch", interrupted)
    assert train_cli.main(train_args(npz, tmp_path / "run")) == 130
    assert capsys.readouterr().err.strip() == "warpshape-train: interrupted; no checkpoint was written"


# --------------------------------------------------------------------------------------------------
# one line, before any work
# --------------------------------------------------------------------------------------------------
def test_outputs_that_cannot_be_written_are_refused_up_front(npz, run, meshes, tmp_path, capsys, monkeypatch):
    a, b = meshes
    blocker = tmp_path / "file"
    blocker.write_text("x")
    refused(train_cli.main, train_args(npz, blocker), capsys, f"--out {blocker}: is a file, not a folder")
    refused(train_cli.main, train_args(npz, blocker / "run"), capsys, f"{blocker} is a file, not a folder")
    refused(experiment_cli.main, ["table1", "--dataset", str(npz), "--out", str(blocker / "x")], capsys,
            "is a file, not a folder")
    refused(transfer_cli.main, ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b),
                                 "-o", str(blocker / "out.obj")], capsys, "is a file, not a folder")
    # Tests run as root, who may write anywhere: os.access stands in for a read-only folder.
    import warpshape.checks

    monkeypatch.setattr(warpshape.checks.os, "access", lambda *args, **kw: False)
    refused(train_cli.main, train_args(npz, tmp_path / "ro" / "run"), capsys, "is not writable")
    refused(transfer_cli.main, ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b),
                                 "-o", str(tmp_path / "ro" / "out.obj")], capsys, "is not writable")
    assert blocker.read_text() == "x" and not (tmp_path / "ro").exists()


def test_no_command_overwrites_its_input(run, meshes, tmp_path, capsys):
    a, b = meshes
    before = b.read_bytes()
    refused(transfer_cli.main, ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b), "-o", str(b)],
            capsys, f"{b}: is also an input")
    refused(transfer_cli.main, ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b),
                                 "-o", str(tmp_path / "out.obj"), "--png", str(a)], capsys, "is also an input")
    refused(eval_cli.main, ["--checkpoint", str(run), "--json", str(run / "checkpoint.pt")], capsys,
            "is also an input")
    assert b.read_bytes() == before


def test_devices_this_machine_lacks(npz, run, meshes, tmp_path, capsys, monkeypatch):
    a, b = meshes
    transfer = ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b), "-o", str(tmp_path / "o.obj")]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for device in ("cuda", "cuda:7"):
        refused(train_cli.main, train_args(npz, tmp_path / "r", "--device", device), capsys, "CUDA is not available")
        refused(eval_cli.main, ["--checkpoint", str(run), "--device", device], capsys, "CUDA is not available")
        refused(transfer_cli.main, [*transfer, "--device", device], capsys, "CUDA is not available")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    for main, argv in ((train_cli.main, train_args(npz, tmp_path / "r")), (transfer_cli.main, transfer),
                       (eval_cli.main, ["--checkpoint", str(run)])):
        refused(main, [*argv, "--device", "cuda:7"], capsys, "--device cuda:7: this machine has 1 CUDA device (cuda:0)")
    refused(train_cli.main, train_args(npz, tmp_path / "r", "--device", "gpu"), capsys, "not a device name")
    assert not (tmp_path / "r").exists() and not (tmp_path / "o.obj").exists()


def test_data_that_cannot_make_a_model(tmp_path, capsys):
    refused(train_cli.main, ["--vertices", "3", "--out", str(tmp_path / "r")], capsys,
            "argument --vertices: must be >= 4 (the fewest a closed surface has), got 3")
    refused(train_cli.main, ["--vertices", "0", "--out", str(tmp_path / "r")], capsys, "got 0")
    flat = write_npz(tmp_path / "point.npz", collapse=True)
    refused(train_cli.main, train_args(flat, tmp_path / "r"), capsys, "has all its vertices at one point")
    tiny = write_npz(tmp_path / "ico.npz", subdivisions=0)  # 12 vertices: too few for one coarser level
    refused(train_cli.main, train_args(tiny, tmp_path / "r"), capsys, "(12 vertices): cannot build the model")
    assert not (tmp_path / "r").exists()


# --------------------------------------------------------------------------------------------------
# .npz data through every tool
# --------------------------------------------------------------------------------------------------
def test_npz_datasets_work_in_every_tool(npz, run, meshes, tmp_path, capsys, monkeypatch):
    a, _ = meshes
    assert eval_cli.main(["--checkpoint", str(run), "--json", str(tmp_path / "eval.json")]) == 0
    assert json.loads((tmp_path / "eval.json").read_text())["reconstruction_mm"]["mean"] > 0
    assert retrieve_cli.main(["--checkpoint", str(run), "--query", str(a), "--by", "pose", "--k", "2",
                          "--dataset", str(npz)]) == 0
    assert len([line for line in capsys.readouterr().out.splitlines() if "tiny.npz[" in line]) == 2
    monkeypatch.chdir(tmp_path)
    common = ["--dataset", str(npz), "--test-fraction", "0.25", "--epochs", "1", "--batch-size", "4",
              "--pairs", "4", "--val-pairs", "0", "--no-cache"]
    assert experiment_cli.main(["table1", *common]) == 0
    assert (tmp_path / "experiments" / "tiny.npz" / "no-arap" / "checkpoint.pt").is_file()
    # table2 reuses the full run; this data has no parameters to score retrieval by, which it says
    with RunLock(tmp_path / "experiments" / "tiny.npz" / "full"):
        refused(experiment_cli.main, ["table2", *common], capsys, "is training into this folder")
    refused(experiment_cli.main, ["table2", *common], capsys, "retrieval")


# --------------------------------------------------------------------------------------------------
# checkpoints are checked before a kernel sees them
# --------------------------------------------------------------------------------------------------
def test_edited_checkpoint_buffers_are_refused(run, meshes, tmp_path, capsys):
    a, b = meshes
    model = load_model(run)
    cols = model.shape_encoder.downs[0].shape[1]
    v0 = model.num_vertices

    def edit(change):
        c = torch.load(run / "checkpoint.pt", weights_only=True)
        change(c)
        path = tmp_path / "edited.pt"
        torch.save(c, path)
        return path

    def setitem(group, key, index, value):
        def change(c):
            c[group][key].view(-1)[index] = value if not callable(value) else value(c[group][key])
        return change

    cases = [
        (setitem("model", "shape_encoder.downs.0.a_indices", 0, 10**6),
         "shape_encoder.downs.0.a_indices: index 1000000 out of range"),
        (setitem("model", "shape_encoder.downs.0.a_indices", 0, cols),  # just past the end
         f"shape_encoder.downs.0.a_indices: index {cols} out of range [0, {cols})"),
        (setitem("model", "decoder.ups.0.a_indices", -1, -1), "decoder.ups.0.a_indices: index -1 out of range"),
        (setitem("model", "decoder.ups.0.a_indptr", 3, 0), "decoder.ups.0.a_indptr: decreases at row"),
        (setitem("model", "decoder.ups.0.a_indptr", -1, lambda t: t[-1] + 1), "decoder.ups.0.a_indptr: ends at"),
        # (the encoders share one spiral table: the first to be checked is named)
        (setitem("model", "pose_encoder.convs.0.spirals", 5, v0 + 1), "encoder.convs.0.spirals: index"),
        (setitem("model", "pose_encoder.convs.0.spirals", 5, lambda t: (t.view(-1)[5] + 1) % v0),
         "encoder.convs.0.spirals: differs from the one built from the model's mesh hierarchy"),
        (setitem("model", "decoder.ups.0.a_values", 0, float("nan")), "decoder.ups.0.a_values: contains NaN"),
        (setitem("model", "data_std", 0, 0.0), "data_std: must be > 0"),
        (lambda c: c["model"].__setitem__("decoder.head.bias", c["model"]["decoder.head.bias"][:-1]),
         "decoder.head.bias: has shape"),
        (lambda c: c["model"].pop("decoder.ups.0.a_indptr"), "missing decoder.ups.0.a_indptr"),
        (lambda c: c["model_export"]["hierarchy"]["up_indices1"].view(-1).__setitem__(0, 10**6),
         "model export hierarchy up_indices1: index 1000000 out of range"),
        (lambda c: c["model_export"]["hierarchy"]["kept1"].view(-1).__setitem__(0, 10**6),
         "model export hierarchy kept1: index"),
        (lambda c: c["model_export"]["faces"].view(-1).__setitem__(0, v0), "model export faces: face index"),
    ]
    for change, message in cases:
        path = edit(change)
        with pytest.raises(ValueError, match=None) as e:
            load_model(path)
        assert message in str(e.value), (message, str(e.value))
    path = edit(cases[1][0])
    refused(transfer_cli.main, ["--checkpoint", str(path), "--shape", str(a), "--pose", str(b),
                                 "-o", str(tmp_path / "o.obj")], capsys, "out of range")
    assert not (tmp_path / "o.obj").exists()


# --------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------
def test_written_files_follow_the_umask(run, tmp_path):
    mode = lambda p: stat.S_IMODE(p.stat().st_mode)  # noqa: E731
    expected = mode(run / "metrics.jsonl")  # written with open(): what the umask gives
    for name in ("checkpoint.pt", "curves.png"):
        assert mode(run / name) == expected, name
    old = os.umask(0o027)
    try:
        with atomic_write(tmp_path / "new.bin") as fh:
            fh.write(b"x")
        assert mode(tmp_path / "new.bin") == 0o640
        os.chmod(tmp_path / "new.bin", 0o604)
        with atomic_write(tmp_path / "new.bin") as fh:  # a file it replaces keeps its mode
            fh.write(b"y")
        assert mode(tmp_path / "new.bin") == 0o604
        save_mesh(tmp_path / "m.obj", np.eye(3), [[0, 1, 2]])
        assert mode(tmp_path / "m.obj") == 0o640
    finally:
        os.umask(old)


# --------------------------------------------------------------------------------------------------
# careless and hostile input: refused before any data is made, skipped, bounded or warned about
# --------------------------------------------------------------------------------------------------
@pytest.fixture()
def no_data(monkeypatch):
    """Makes the tools' data loading fail the test: a refusal must come before any data is made."""
    import warpshape.datasets
    import warpshape.datasets.smal

    def made(*args, **kwargs):
        raise AssertionError(f"data was made ({args}, {kwargs}) before the refusal")

    monkeypatch.setattr(warpshape.datasets, "load", made)
    monkeypatch.setattr(warpshape.datasets.smal, "_quadruped", made)


def test_careless_arguments_are_refused_before_any_data_is_made(npz, run, meshes, tmp_path, capsys, monkeypatch,
                                                                 no_data):
    a, b = meshes
    out = tmp_path / "r"
    transfer = ["--checkpoint", str(run), "--shape", str(a), "--pose", str(b), "-o", str(tmp_path / "o.obj")]
    cases = [
        (train_cli.main, train_args(npz, out, "--seed", "-1"), "argument --seed: must be >= 0, got -1"),
        (train_cli.main, ["--dataset-seed", "-3", "--out", str(out)], "argument --dataset-seed: must be >= 0, got -3"),
        (experiment_cli.main, ["table1", "--seed", "-1", "--out", str(out)], "argument --seed: must be >= 0"),
        (eval_cli.main, ["--checkpoint", str(run), "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
        (train_cli.main, train_args(npz, out, "--lr", "inf"), "argument --lr: must be a finite number > 0, got inf"),
        (train_cli.main, train_args(npz, out, "--lr", "nan"), "must be a finite number > 0, got nan"),
        (transfer_cli.main, [*transfer, "--scale", "0"], "argument --scale: must be a finite number > 0, got 0"),
        (transfer_cli.main, [*transfer, "--scale", "-0.001"], "must be a finite number > 0, got -0.001"),
        (interpolate_cli.main, ["--checkpoint", str(run), "--from", str(a), "--to", str(b), "--what", "pose",
                                 "--out", str(out), "--scale", "-1"], "argument --scale: must be a finite number > 0"),
        (train_cli.main, train_args(npz, out, "--num-shapes", "3", "--vertices", "900"),
         f"--num-shapes --vertices do not apply to --dataset {npz} (it takes --dataset-seed, --test-fraction, "
         "--scale, --no-cache; --num-shapes is an option of smal, humans, hands, faces and mano; --vertices is an "
         "option of smal)"),
        (train_cli.main, ["--scale", "0.5", "--out", str(out)], "--scale does not apply to --dataset smal"),
    ]
    for main, argv, message in cases:
        refused(main, argv, capsys, message)
    assert not out.exists() and not (tmp_path / "o.obj").exists()


def test_an_unusable_cache_folder_is_refused_in_one_line(npz, tmp_path, capsys, monkeypatch, no_data):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for cache in (blocker, blocker / "sub"):
        monkeypatch.setenv("WARPSHAPE_CACHE", str(cache))
        for main, argv in ((train_cli.main, train_args(npz, tmp_path / "r")),
                           (experiment_cli.main, ["table1", "--out", str(tmp_path / "e")])):
            refused(main, argv, capsys, f"WARPSHAPE_CACHE {cache}: cannot be used as the cache ({blocker} is a file, "
                    "not a folder); set WARPSHAPE_CACHE to a folder that can be written")
    monkeypatch.undo()
    from warpshape.cache import cache_dir

    monkeypatch.setenv("WARPSHAPE_CACHE", str(blocker))
    with pytest.raises(ValueError, match="is a file, not a folder"):  # the library says the same, in one line
        cache_dir("datasets")
    assert blocker.read_text() == "x" and not (tmp_path / "r").exists()


def test_a_global_batch_is_shared_equally_among_processes(npz, tmp_path, capsys, monkeypatch, no_data):
    monkeypatch.setenv("WORLD_SIZE", "3")  # as torchrun sets it; refused before the process group starts
    refused(train_cli.main, train_args(npz, tmp_path / "r", "--batch-size", "4"), capsys,
            "--batch-size 4 does not divide among 3 processes (each trains on an equal share of the global batch)")
    refused(train_cli.main, [*train_args(npz, tmp_path / "r")[:-6], "--quiet", "--out", str(tmp_path / "r")], capsys,
            "the quick preset's batch size 8 does not divide among 3 processes")
    assert not (tmp_path / "r").exists()


def test_each_rank_trains_on_an_equal_share_of_every_batch():
    """The last, smaller batch of an epoch too: DDP weighs every rank's gradient alike, so 4 meshes
    over 3 ranks would weigh one rank's 2 half as much as the others' 1."""
    from warpshape.datasets import load
    from warpshape.train.trainer import TrainConfig, build_model

    train = load("smal", split="train", quiet=True, num_shapes=6, num_poses=4, vertices=500, test_fraction=0.34)
    trainer = Trainer(build_model(train), train, None, TrainConfig(batch_size=6, val_pairs=0), "unused", quiet=True)
    assert len(train) == 16  # batches of 6, 6 and 4
    shares = []
    for rank in range(3):
        trainer.rank, trainer.world = rank, 3
        shares.append(list(trainer.batches(1)))
    for step in zip(*shares):
        assert len({len(s) for s in step}) == 1, [len(s) for s in step]
    assert [len(s) for s in shares[0]] == [2, 2, 1] and len(shares[0]) == trainer.steps_per_epoch
    whole = np.concatenate([np.concatenate(s) for s in shares])
    assert len(np.unique(whole, axis=0)) == 15  # every mesh of the epoch but one of the last batch's
    with pytest.raises(ValueError, match="does not divide evenly among 3 processes"):
        _trainer_of_world(train, 3, 4)


def _trainer_of_world(train, world, batch):
    """A Trainer built as under ``torchrun`` with ``world`` processes (without starting them)."""
    import torch.distributed as dist

    from warpshape.train.trainer import TrainConfig, build_model

    with pytest.MonkeyPatch.context() as m:
        m.setattr(dist, "is_initialized", lambda: True)
        m.setattr(dist, "get_rank", lambda: 0)
        m.setattr(dist, "get_world_size", lambda: world)
        return Trainer(build_model(train), train, None, TrainConfig(batch_size=batch, val_pairs=0), "unused",
                       device="cpu", quiet=True)


def test_meshes_orders_of_magnitude_from_the_training_size_are_warned_about(run, npz, tmp_path, capsys):
    data = np.load(npz)
    mm = [tmp_path / "A_mm.obj", tmp_path / "B_mm.obj"]
    for path, i in zip(mm, (0, 4)):
        save_mesh(path, data["vertices"][i] * 1000, data["faces"])  # the same meshes, in millimetres
    args = ["--checkpoint", str(run), "--shape", str(mm[0]), "--pose", str(mm[1])]
    capsys.readouterr()
    assert transfer_cli.main([*args, "-o", str(tmp_path / "giant.obj")]) == 0
    # a message of the command, not a Python warning a filter could hide
    assert re.search(r"warpshape-transfer: warning: .*A_mm\.obj \(and 1 more\): \d+x the size of the meshes the "
                     r"model was trained on .* pass --scale 0\.001 \(a file in millimetres\)", capsys.readouterr().err)
    assert transfer_cli.main([*args, "-o", str(tmp_path / "ok.obj"), "--scale", "0.001"]) == 0
    assert "warning" not in capsys.readouterr().err  # at the right scale: no warning
    retrieve_cli.main(["--checkpoint", str(run), "--query", str(mm[0]), "--by", "pose", "--k", "1",
                       "--dataset", str(npz)])
    assert "pass --scale 0.001" in capsys.readouterr().err
    # metres read as millimetres: the advice is metres, not millimetres again
    metres = tmp_path / "A.obj"
    save_mesh(metres, data["vertices"][0], data["faces"])
    assert transfer_cli.main(["--checkpoint", str(run), "--shape", str(metres), "--pose", str(metres),
                              "--scale", "0.001", "-o", str(tmp_path / "tiny.obj")]) == 0
    assert "pass --scale 1 (a file in metres)" in capsys.readouterr().err
    # 10,000x too small: no unit explains it
    small = tmp_path / "small.obj"
    save_mesh(small, data["vertices"][0] * 1e-4, data["faces"])
    assert transfer_cli.main(["--checkpoint", str(run), "--shape", str(small), "--pose", str(small),
                              "-o", str(tmp_path / "s.obj")]) == 0
    assert "no common unit explains that" in capsys.readouterr().err


def test_a_stray_far_triangle_does_not_change_a_meshs_size():
    from warpshape.units import mesh_size

    v = np.asarray(trimesh.creation.icosphere(subdivisions=3).vertices)
    stray = np.concatenate([v, [[30.0, 0, 0], [30.1, 0, 0], [30.0, 0.1, 0]]])
    assert abs(mesh_size(stray) / mesh_size(v) - 1) < 0.05
    rms = lambda x: np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean())  # noqa: E731
    assert rms(stray) / rms(v) > 1.5  # the plain RMS radius is thrown off


def test_an_option_whose_cost_explodes_is_bounded(npz, tmp_path, capsys, monkeypatch):
    import warpshape.resources
    from warpshape.datasets import load

    # A code larger than the meshes it encodes is refused before a weight is allocated.
    refused(train_cli.main, train_args(npz, tmp_path / "r", "--pose-dim", "100000"), capsys,
            "cannot build the model: pose_dim 100000 is larger than the 486 coordinates of the 162-vertex meshes")
    # What the code layers need in training is checked against the device's memory.
    monkeypatch.setattr(warpshape.resources, "memory_bytes", lambda device=None: 5_000_000)
    refused(train_cli.main, train_args(npz, tmp_path / "r", "--pose-dim", "400"), capsys,
            "would need 8.1 MB for its code layers alone (weights, gradients, AdamW state), more than this "
            "machine's memory (5.0 MB)")
    # A generated dataset is sized before it is made.
    with pytest.raises(ValueError, match=r"smal: 100000 shapes x 1000 poses of 2500 vertices would need 6.0 TB to "
                                         r"make, more than this machine's memory \(5.0 MB\)"):
        load("smal", num_shapes=100_000, num_poses=1000, quiet=True)
    assert not (tmp_path / "r").exists()


class _Payload:
    """Unpickling this object would run ``touch marker`` in a shell."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_unreadable_checkpoints_get_one_line_and_nothing_in_them_runs(run, tmp_path, capsys):
    marker = tmp_path / "payload-ran"
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    ckpt["history"].append(_Payload(marker))
    torch.save(ckpt, tmp_path / "hostile.pt")
    torch.save({"weights": np.zeros(3)}, tmp_path / "numpy.pt")
    whole = (run / "checkpoint.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(whole[: len(whole) // 2])
    (tmp_path / "notes.pt").write_text("these are my notes, not a checkpoint\n")
    cases = [
        ("hostile.pt", "not a readable checkpoint: it holds Python objects (posix.system) besides tensors and "
                       "plain values, which warpshape does not load (nothing in the file was run)"),
        ("numpy.pt", "it holds Python objects (numpy"),
        ("cut.pt", "not a readable checkpoint: truncated or damaged (its zip archive has no end"),
        ("notes.pt", "not a readable checkpoint: not a checkpoint file at all"),
    ]
    for name, message in cases:
        err = refused(eval_cli.main, ["--checkpoint", str(tmp_path / name)], capsys, message)
        assert "weights_only" not in err
    assert not marker.exists()


def test_a_full_disk_stops_with_one_line_and_the_last_checkpoint_resumes(npz, tmp_path, capsys, monkeypatch):
    import errno

    reference = tmp_path / "reference"
    assert train_cli.main(train_args(npz, reference, "--epochs", "2")) == 0
    out = tmp_path / "run"
    saves, save = [], torch.save

    def filling(obj, fh, *args, **kwargs):
        saves.append(obj["epoch"])
        if len(saves) == 2:
            fh.write(b"PK\x03\x04 the first blocks")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(out / "checkpoint.pt"))
        return save(obj, fh, *args, **kwargs)

    monkeypatch.setattr(torch, "save", filling)
    capsys.readouterr()
    assert train_cli.main(train_args(npz, out, "--epochs", "2")) == 1
    err = capsys.readouterr().err
    assert err.strip() == (f"warpshape-train: {out / 'checkpoint.pt'}: No space left on device; the checkpoint of "
                           f"epoch 1 is kept ({out / 'checkpoint.pt'})")
    monkeypatch.undo()
    assert read_checkpoint(out)["epoch"] == 1 and not list(out.glob(".*.tmp"))
    assert train_cli.main(train_args(npz, out, "--epochs", "2", "--resume")) == 0
    assert _losses(out) == _losses(reference)


def _losses(out):
    return [{k: r[k] for k in ("epoch", "loss", "loss_cross", "loss_self")}
            for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())]


# --------------------------------------------------------------------------------------------------
# preemption: a stop at a step boundary, and kill -9 at any moment
# --------------------------------------------------------------------------------------------------
def _signal_at(monkeypatch, signals: dict):
    """``Trainer.step`` sends this process ``signals[n]`` during the run's ``n``-th step (from 1)."""
    import signal

    step, count = Trainer.step, [0]

    def stepping(self, *args):
        out = step(self, *args)
        count[0] += 1
        for _ in range(signals.get(count[0], (None, 0))[1]):
            os.kill(os.getpid(), signals[count[0]][0])
        return out

    monkeypatch.setattr(Trainer, "step", stepping)
    return signal


def test_sigterm_and_ctrl_c_stop_at_the_next_step_and_resume_exactly(npz, tmp_path, capsys, monkeypatch):
    import signal

    more = ("--epochs", "2", "--batch-size", "2")  # 5 steps an epoch (9 meshes)
    reference = tmp_path / "reference"
    assert train_cli.main(train_args(npz, reference, *more)) == 0
    out = tmp_path / "run"
    ckpt = out / "checkpoint.pt"
    capsys.readouterr()
    with monkeypatch.context() as m:
        _signal_at(m, {3: (signal.SIGINT, 1)})
        assert train_cli.main(train_args(npz, out, *more)) == 130
    assert capsys.readouterr().err.strip() == (
        f"warpshape-train: stopped by SIGINT at epoch 1, step 3 of 5; the checkpoint at epoch 1, step 3 of 5 is kept "
        f"({ckpt}); --resume continues from there")
    with monkeypatch.context() as m:
        _signal_at(m, {4: (signal.SIGTERM, 1)})  # the 4th step of this run, the 7th of the training
        assert train_cli.main(train_args(npz, out, *more, "--resume")) == 143
    captured = capsys.readouterr()
    assert "resuming at epoch 1, step 3 of 5" in captured.out
    assert "stopped by SIGTERM at epoch 2, step 2 of 5" in captured.err
    assert read_checkpoint(ckpt)["position"]["step"] == 2
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers last as long as training
    with monkeypatch.context() as m:
        _signal_at(m, {1: (signal.SIGINT, 2)})  # a second Ctrl-C stops at once, writing nothing more
        assert train_cli.main(train_args(npz, out, *more, "--resume")) == 130
    assert capsys.readouterr().err.strip().endswith("interrupted; the checkpoint at epoch 2, step 2 of 5 is kept "
                                                    f"({ckpt})")
    assert train_cli.main(train_args(npz, out, *more, "--resume")) == 0
    assert _losses(out) == _losses(reference)


def test_kill_9_at_any_moment_loses_nothing_but_the_steps_since_the_checkpoint(npz, tmp_path):
    """A real ``kill -9`` of a training process as soon as its first checkpoint is on disk; the resumed
    run ends with the uninterrupted one's losses, bit for bit."""
    import signal
    import time

    more = ("--epochs", "6", "--batch-size", "2", "--checkpoint-every", "1")
    reference = tmp_path / "reference"
    assert train_cli.main(train_args(npz, reference, *more)) == 0
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "warpshape.train", *train_args(npz, out, *more)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "checkpoint.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        err = proc.communicate()[1]
    assert proc.returncode == -signal.SIGKILL, err  # killed, not finished: 23 more steps take a second or more
    assert train_cli.main(train_args(npz, out, *more, "--resume")) == 0
    assert _losses(out) == _losses(reference)


def test_sigint_to_the_experiment_parent_alone_stops_its_runs(npz, tmp_path):
    """A SIGINT sent to the parent only (not to its process group, as Ctrl-C would) stops the runs it
    started, also where the shell started it as a background job, with SIGINT ignored."""
    import signal
    import time

    out = tmp_path / "exp"
    cmd = [sys.executable, "-m", "warpshape.cli.experiment", "table1", "--dataset", str(npz), "--test-fraction",
           "0.25", "--epochs", "1000", "--batch-size", "4", "--jobs", "2", "--variant", "full", "--variant",
           "no-arap", "--device", "cpu", "--out", str(out)]
    ignore = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)  # noqa: E731  (as a shell's background job)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, preexec_fn=ignore,
                            start_new_session=True)  # its own group: the signal reaches the parent alone
    try:
        deadline = time.monotonic() + 240
        while not all((out / v / "metrics.jsonl").exists() for v in ("full", "no-arap")):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read().decode()
            time.sleep(0.5)
        workers = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "spawn_main"], capture_output=True,
                                 text=True).stdout.split()
        assert len(workers) == 2
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 130
        end = time.monotonic() + 10
        while any(os.path.exists(f"/proc/{w}") for w in workers) and time.monotonic() < end:
            time.sleep(0.2)
        assert not any(os.path.exists(f"/proc/{w}") for w in workers)
        assert "interrupted" in proc.stdout.read().decode()
        for v in ("full", "no-arap"):  # each run stopped with its last epoch's checkpoint, and no lock left
            assert read_checkpoint(out / v)["epoch"] >= 1 or not (out / v / "checkpoint.pt").exists()
            assert not (out / v / LOCK_NAME).exists()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
