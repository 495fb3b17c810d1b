"""warpshape-experiment: the tables are written, finished runs are not trained again, folds cover classes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from warpshape.datasets import load
from warpshape.evaluation import pca_reconstruction_errors
from warpshape.cli.experiment import main
from warpshape.mesh import save_mesh

TINY = ["--num-shapes", "6", "--num-poses", "4", "--vertices", "500", "--test-fraction", "0.34",
        "--epochs", "1", "--batch-size", "8", "--pairs", "8", "--val-pairs", "4"]
NO_EPOCHS = [a for k, a in enumerate(TINY) if "--epochs" not in TINY[max(k - 1, 0) : k + 1]]  # the preset's


@pytest.fixture(scope="module")
def table1_folder(tmp_path_factory):
    """A folder where ``table1`` ran once with the default --out (``experiments/smal``), at one thread:
    the tables below read it, and the --jobs test compares its own runs with it bit for bit."""
    import torch

    folder = tmp_path_factory.mktemp("table1")
    saved = torch.get_num_threads()
    torch.set_num_threads(1)  # so --jobs 2 gives each process 1 // 2 -> 1 thread, like this run
    try:
        with pytest.MonkeyPatch.context() as m:
            m.chdir(folder)
            assert main(["table1", "--dataset", "smal", *TINY]) == 0
    finally:
        torch.set_num_threads(saved)
    return folder


def test_table1_then_table2_reuse_runs(table1_folder, capsys, monkeypatch):
    # Default --out: table2 must find table1's full run by itself, as the README says.
    monkeypatch.chdir(table1_folder)
    out = table1_folder / "experiments" / "smal"
    table = (out / "table1.md").read_text()
    for variant, paper in (("full", "19.43"), ("no-arap", "20.27"), ("no-self-consistency", "23.83"),
                           ("supervised", "15.44")):
        row = next(line for line in table.splitlines() if line.startswith(f"| {variant} |"))
        assert row.endswith(f"| {paper} |")
        assert float(row.split("|")[2]) > 0
    results = json.loads((out / "table1.json").read_text())["results"]
    assert set(results) == {"full", "no-arap", "no-self-consistency", "supervised"}
    stamp = (out / "full" / "checkpoint.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["table2", "--dataset", "smal", *TINY]) == 0
    log = capsys.readouterr().out
    assert "already trained" in log and "epoch 1 " not in log
    assert (out / "full" / "checkpoint.pt").stat().st_mtime_ns == stamp  # not trained again
    t2 = (out / "table2.md").read_text()
    assert "without PCA" in t2 and "with PCA (5, 15)" in t2 and "paper (AMASS)" in t2
    assert "ground-truth parameters as codes" in t2 and "chance" in t2
    refs = json.loads((out / "table2.json").read_text())["references"]
    assert refs["ground_truth"]["by_theta"]["E_theta"] < refs["chance"]["by_theta"]["E_theta"]
    # Without --epochs the preset's schedule is asked for: a run of another length does not stand for it
    # (nor is it extended with a restarted cosine); it is refused in one line, and left as it is.
    from warpshape.train.trainer import PRESETS

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["table2", "--dataset", "smal", *NO_EPOCHS])
    assert e.value.code == 2
    assert f"epochs: 1 there, {PRESETS['quick']['epochs']} here" in capsys.readouterr().err
    assert (out / "full" / "checkpoint.pt").stat().st_mtime_ns == stamp


def test_table1_variant_picks_the_variants_it_trains(tmp_path, capsys):
    # Another seed of the two closest variants: only those are trained and tabulated.
    out = tmp_path / "t1"
    args = ["table1", "--dataset", "smal", *TINY, "--seed", "1", "--out", str(out)]
    assert main([*args, "--variant", "no-arap", "--variant", "full", "--variant", "full"]) == 0
    results = json.loads((out / "table1.json").read_text())["results"]
    assert list(results) == ["full", "no-arap"]  # Table 1's order, each once
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["full", "no-arap"]
    table = (out / "table1.md").read_text()
    assert "seed 1" in table and "| no-self-consistency |" not in table and "| supervised |" not in table
    capsys.readouterr()
    for bad, says in ((["table2", "--variant", "no-arap"], "--variant applies to table1 and extrapolation"),
                      (["extrapolation", "--variant", "full", "--variant", "no-arap"], "give --variant once")):
        with pytest.raises(SystemExit) as e:
            main([*bad, "--dataset", "smal", *TINY, "--out", str(tmp_path / "bad")])
        assert e.value.code == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_extrapolation_on_a_coma_layout_folder(tmp_path, capsys):
    """Leave-one-expression-out on a COMA-style folder; with ``--jobs 2`` the folds train side by side,
    each process taking its fold of the data, to the same models bit for bit (one thread everywhere)."""
    import torch

    # A COMA-style folder root/<subject>/<expression>/*.ply with two expression classes.
    ds = load("smal", split="all", quiet=True, num_shapes=4, num_poses=6, vertices=500)
    root = tmp_path / "coma"
    for i, (v, s) in enumerate(zip(ds.vertices, ds.subjects)):
        expression = "open" if i % 6 < 3 else "closed"
        save_mesh(root / f"s{s}" / expression / f"{i:03d}.ply", v, ds.faces)
    out, both = tmp_path / "x", tmp_path / "both"
    args = ["extrapolation", "--dataset", str(root), "--epochs", "1", "--batch-size", "4"]
    saved = torch.get_num_threads()
    torch.set_num_threads(1)  # so --jobs 2 gives each process 1 // 2 -> 1 thread, like this process
    try:
        assert main([*args, "--out", str(out)]) == 0
        capsys.readouterr()
        assert main([*args, "--out", str(both), "--jobs", "2"]) == 0
        assert "== training 2 folds: 2 at a time" in capsys.readouterr().out
    finally:
        torch.set_num_threads(saved)
    report = json.loads((out / "extrapolation.json").read_text())
    assert set(report["folds"]) == {"open", "closed"}
    assert all(f["meshes"] == 12 and f["mean_mm"] > 0 for f in report["folds"].values())
    assert np.isclose(report["average_mm"], np.mean([f["mean_mm"] for f in report["folds"].values()]))
    # The linear baselines of 8 and 16 components (4 + 4 dimensions), each fitted to its fold's 12
    # training meshes: PCA-8 exists and is the projection's error; 12 meshes have no 16 components.
    train = ds.subset(np.flatnonzero(np.arange(len(ds)) % 6 >= 3))  # the "open" fold's training meshes
    held = ds.subset(np.flatnonzero(np.arange(len(ds)) % 6 < 3))
    fold = report["folds"]["open"]["pca_mean_mm"]
    assert fold["16"] is None and report["pca_average_mm"]["16"] is None
    assert np.isclose(fold["8"], pca_reconstruction_errors(train.vertices, held.vertices, 8).mean())
    assert np.isclose(report["pca_average_mm"]["8"], np.mean([f["pca_mean_mm"]["8"] for f in report["folds"].values()]))
    text = (out / "extrapolation.md").read_text()
    assert "| **average** |" in text and "PCA-8 (mm)" in text and "n/a" in text
    from warpshape.checkpoint import read_checkpoint

    # data with expression classes train with a tenth of the release's noise (train.config.default_noise)
    assert read_checkpoint(out / "fold_00")["train_config"]["noise"] == 0.001
    for fold in ("fold_00", "fold_01"):
        one, two = _checkpoint_tensors(out / fold / "checkpoint.pt"), _checkpoint_tensors(both / fold / "checkpoint.pt")
        assert one.keys() == two.keys() and all(torch.equal(one[k], two[k]) for k in one), fold
    assert json.loads((both / "extrapolation.json").read_text())["folds"] == report["folds"]


def test_bad_arguments(tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["table1", "--dataset", "nonsense", "--out", str(tmp_path)])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["extrapolation", "--dataset", "smal", *TINY, "--out", str(tmp_path)])
    assert e.value.code == 2


def _checkpoint_tensors(path):
    import torch

    return torch.load(path, weights_only=True)["model"]


def test_table1_jobs_trains_variants_side_by_side_with_the_same_result(table1_folder, tmp_path, capsys):
    """``--jobs 2`` runs the variants in two processes; at one thread each the runs are the ones that
    ``--jobs 1`` trains at one thread, bit for bit."""
    import torch

    one_folder = table1_folder / "experiments" / "smal"  # --jobs 1, at one thread
    saved = torch.get_num_threads()
    torch.set_num_threads(1)  # so --jobs 2 gives each process 1 // 2 -> 1 thread, like this process
    try:
        capsys.readouterr()
        assert main(["table1", "--dataset", "smal", *TINY, "--jobs", "2", "--out", str(tmp_path / "two")]) == 0
        log = capsys.readouterr().out  # this process's lines only: the workers write to the file descriptor
    finally:
        torch.set_num_threads(saved)
    for variant in ("full", "no-arap", "no-self-consistency", "supervised"):
        assert f"{variant}: already trained" in log, variant  # trained by the workers, not again here
    one = json.loads((one_folder / "table1.json").read_text())["results"]
    two = json.loads((tmp_path / "two" / "table1.json").read_text())["results"]
    assert set(two) == {"full", "no-arap", "no-self-consistency", "supervised"}
    for variant in one:
        assert one[variant]["pose_transfer_mm"] == two[variant]["pose_transfer_mm"], variant
        a = _checkpoint_tensors(one_folder / variant / "checkpoint.pt")
        b = _checkpoint_tensors(tmp_path / "two" / variant / "checkpoint.pt")
        assert all(torch.equal(a[k], b[k]) for k in a), variant
    # The preset's schedule on runs of another length: refused before any process starts, in one line.
    stamps = {v: (tmp_path / "two" / v / "checkpoint.pt").stat().st_mtime_ns for v in one}
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["table1", "--dataset", "smal", *NO_EPOCHS, "--jobs", "2", "--out", str(tmp_path / "two")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "epochs: 1 there" in err and "--epochs 1 takes that run as it is" in err and len(err.splitlines()) == 1
    assert stamps == {v: (tmp_path / "two" / v / "checkpoint.pt").stat().st_mtime_ns for v in one}


def test_table1_jobs_finishes_the_others_when_one_fails(tmp_path, capsys):
    from warpshape.train.rundir import RunLock

    out = tmp_path / "x"
    # Three runs, two at a time: supervised waits for a free slot, which no-arap's failure gives first.
    variants = ["--variant", "full", "--variant", "no-arap", "--variant", "supervised"]
    with RunLock(out / "no-arap"), pytest.raises(SystemExit):  # "another process" trains no-arap
        main(["table1", "--dataset", "smal", *TINY, *variants, "--jobs", "2", "--out", str(out)])
    assert "no-arap" in capsys.readouterr().err
    for variant in ("full", "supervised"):
        assert (out / variant / "checkpoint.pt").is_file(), variant
    assert not (out / "no-arap" / "checkpoint.pt").exists()


def _interrupt_table1_jobs(tmp_path, stop) -> tuple[int, str]:
    """Start ``table1 --jobs 2`` in a session of its own, call ``stop(pid)`` once a run trains, and wait
    until no process of the session is left; returns the exit code and the output."""
    import os
    import signal
    import subprocess
    import sys
    import time

    args = [a for a in TINY if a not in ("--epochs", "1")]
    cmd = [sys.executable, "-m", "warpshape.cli.experiment", "table1", "--dataset", "smal", *args,
           "--epochs", "200", "--jobs", "2", "--out", str(tmp_path / "x")]
    # A shell starts background jobs with SIGINT ignored, and Python keeps it so; a terminal does not.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        for line in proc.stdout:  # until a run is training
            if line.startswith("[") and " epoch " in line:
                break
        stop(proc.pid)
        out, _ = proc.communicate(timeout=30)
        deadline = time.monotonic() + 15  # an exited child can stay a zombie for a moment
        while time.monotonic() < deadline:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break  # nobody of the group is left
            time.sleep(0.2)
        else:
            pytest.fail("a process of the command outlived it by 15 s")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, out


def test_table1_jobs_stops_every_process_on_ctrl_c(tmp_path):
    """Ctrl-C (SIGINT to the terminal's process group) ends the command and all its training processes
    within seconds, with one line, and leaves no lock behind."""
    import os
    import signal

    code, out = _interrupt_table1_jobs(tmp_path, lambda pid: os.killpg(pid, signal.SIGINT))
    assert code == 130 and "interrupted" in out
    assert not list((tmp_path / "x").glob("*/train.lock"))


def test_table1_jobs_stops_every_process_on_kill(tmp_path):
    """``kill`` (SIGTERM) of the command alone stops its training processes too."""
    import os
    import signal

    code, _ = _interrupt_table1_jobs(tmp_path, lambda pid: os.kill(pid, signal.SIGTERM))
    assert code == 128 + signal.SIGTERM


def test_table1_jobs_runs_end_when_the_command_is_killed_outright(tmp_path):
    """SIGKILL leaves the command no chance to clean up: its runs notice within a second and end."""
    import os
    import signal

    code, _ = _interrupt_table1_jobs(tmp_path, lambda pid: os.kill(pid, signal.SIGKILL))
    assert code == -signal.SIGKILL
