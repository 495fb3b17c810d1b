"""Training: the loss falls, the four variants run, resume reproduces, checkpoints survive, DDP agrees."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from warpshape.datasets import load
from warpshape.checkpoint import load_model
from warpshape.model import ModelConfig, ShapePoseAutoencoder
from warpshape.train.losses import ConsistencyLoss, augment, mesh_size
from warpshape.train.trainer import TrainConfig, Trainer, TrainingDiverged, TrainingStopped, read_checkpoint

TINY = dict(num_shapes=6, num_poses=4, vertices=500, test_fraction=0.34)
SMALL_MODEL = ModelConfig(shape_dim=4, pose_dim=8, shape_channels=(4, 8, 8), pose_channels=(8, 8, 16),
                          decoder_channels=(16, 8, 8), factors=(4, 4, 4), hops=(2, 1, 1), dilation=(1, 1, 1))


@pytest.fixture(scope="module")
def data():
    return load("smal", split="train", quiet=True, **TINY), load("smal", split="test", quiet=True, **TINY)


def make_trainer(data, out, **kw):
    train, val = data
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, SMALL_MODEL)
    cfg = TrainConfig(**{"epochs": 2, "batch_size": 4, "val_pairs": 8, **kw})
    return Trainer(model, train, val, cfg, out, device="cpu", quiet=True)


def test_loss_falls(data, tmp_path):
    t = make_trainer(data, tmp_path, lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    timings = dict.fromkeys(("data", "forward", "arap", "backward", "optimizer"), 0.0)
    batch = t.sampler.triplets(0)[:4]
    losses = [t.step(batch, gen, timings)["loss"] for _ in range(12)]
    assert losses[-1] < 0.7 * losses[0]
    assert timings["arap"] > 0 and all(v >= 0 for v in timings.values())


@pytest.mark.parametrize("variant", ["full", "no-arap", "no-self-consistency", "supervised"])
def test_variants_run_and_log(data, tmp_path, variant):
    t = make_trainer(data, tmp_path, epochs=1, variant=variant)
    history = t.fit(log=lambda s: None)
    rec = history[0]
    assert np.isfinite(rec["loss"]) and rec["val_pose_transfer_mm"] > 0
    assert (rec["loss_self"] == 0) == (variant == "no-self-consistency")
    assert (rec["arap_share"] > 0) == (variant == "full")
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert lines == [json.loads(json.dumps(rec))]
    for key in ("epoch", "loss", "loss_cross", "loss_self", "seconds", "arap_share", "val_pose_transfer_mm"):
        assert key in lines[0]


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_other_arap_backends_match_warp(data, tmp_path, backend):
    a = make_trainer(data, tmp_path / "a", epochs=1).fit(log=lambda s: None)
    b = make_trainer(data, tmp_path / "b", epochs=1, arap_backend=backend).fit(log=lambda s: None)
    assert abs(a[0]["loss"] - b[0]["loss"]) < 1e-4 * a[0]["loss"]
    # The two CG backends solve to the same tolerance in the same iterations; the direct one reports none.
    if backend == "torch":
        assert b[0]["arap_cg_iterations"] == pytest.approx(a[0]["arap_cg_iterations"], rel=0.05)
    else:
        assert "arap_cg_iterations" not in b[0]


def test_resume_reproduces_losses(data, tmp_path):
    full = make_trainer(data, tmp_path / "full", epochs=3).fit(log=lambda s: None)
    part = make_trainer(data, tmp_path / "part", epochs=3)
    part.fit(log=lambda s: None, until=1)
    resumed = make_trainer(data, tmp_path / "part", epochs=3)
    resumed.resume()
    assert resumed.epoch == 1
    history = resumed.fit(log=lambda s: None)
    for a, b in zip(full, history):
        for key in ("loss", "loss_cross", "loss_self", "val_pose_transfer_mm"):
            assert a[key] == b[key], (key, a[key], b[key])
    assert len((tmp_path / "part" / "metrics.jsonl").read_text().splitlines()) == 3
    # Other settings are refused rather than silently mixed.
    other = make_trainer(data, tmp_path / "part", epochs=4, lr=5e-4)
    with pytest.raises(ValueError, match="lr"):
        other.resume()


def test_a_stop_within_an_epoch_and_step_checkpoints_resume_exactly(data, tmp_path):
    """A stop asked for between two steps writes the exact state there (the epoch's position, every
    generator, the loss sums), and so does every ``checkpoint_every``-th step; resumed from either,
    the run repeats the uninterrupted one's losses bit for bit."""
    import shutil
    import signal

    keys = ("loss", "loss_cross", "loss_self", "val_pose_transfer_mm")
    full = make_trainer(data, tmp_path / "full", epochs=2).fit(log=lambda s: None)
    part = make_trainer(data, tmp_path / "part", epochs=2)
    assert part.steps_per_epoch == 4
    part.checkpoint_every = 3
    saved, run_step = [], part.step

    def save(position=None):
        path = Trainer.save(part, position)
        saved.append(None if position is None else (part.epoch, position["step"]))
        if len(saved) == 1:
            shutil.copy(path, tmp_path / "step3.pt")
        return path

    def step(*args):
        out = run_step(*args)
        if part.scheduler.last_epoch == 7:  # within the 7th step: a signal handler sets this
            part.stop_requested = signal.SIGTERM
        return out

    part.save, part.step = save, step
    with pytest.raises(TrainingStopped, match=r"stopped by SIGTERM at epoch 2, step 3 of 4; the checkpoint at "
                                              r"epoch 2, step 3 of 4 is kept") as stop:
        part.fit(log=lambda s: None)
    assert stop.value.signum == signal.SIGTERM
    # steps 3 and 6 of the run, the end of epoch 1 (step 4), and the stop after step 7
    assert saved == [(0, 3), None, (1, 2), (1, 3)]
    position = read_checkpoint(tmp_path / "part" / "checkpoint.pt")["position"]
    assert position["step"] == 3 and len(position["generators"]) == 1
    for source in (tmp_path / "part" / "checkpoint.pt", tmp_path / "step3.pt"):
        resumed = make_trainer(data, tmp_path / "part", epochs=2)
        resumed.resume(source)
        assert resumed.saved_step == 3
        history = resumed.fit(log=lambda s: None)
        assert [r["epoch"] for r in history] == [1, 2]
        for a, b in zip(full, history):
            for key in keys:
                assert a[key] == b[key], (source.name, key, a[key], b[key])
    # A position needs the generators of as many processes as wrote it.
    ckpt = torch.load(tmp_path / "step3.pt", weights_only=True)
    for key in ("generators", "sums"):
        ckpt["position"][key].append(ckpt["position"][key][0])
    torch.save(ckpt, tmp_path / "two.pt")
    with pytest.raises(ValueError, match=r"written within an epoch by 2 process\(es\).*resume it with 2"):
        make_trainer(data, tmp_path / "part", epochs=2).resume(tmp_path / "two.pt")


def test_checkpoint_survives_a_kill_mid_write(data, tmp_path, monkeypatch):
    t = make_trainer(data, tmp_path, epochs=1)
    t.fit(log=lambda s: None)
    before = (tmp_path / "checkpoint.pt").read_bytes()

    def dying_save(obj, fh, *a, **k):
        fh.write(b"PK\x03\x04 half a checkpoint")
        raise KeyboardInterrupt  # stands for the process being killed mid-write

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        t.save()
    monkeypatch.undo()
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert read_checkpoint(tmp_path / "checkpoint.pt")["epoch"] == 1
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_load_model_round_trip(data, tmp_path):
    t = make_trainer(data, tmp_path, epochs=1)
    t.fit(log=lambda s: None)
    model = load_model(tmp_path / "checkpoint.pt")
    x = torch.as_tensor(data[1].vertices[:3])
    t.model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(x), t.model(x), rtol=0, atol=0)
        beta, theta = model.encode(x)
        assert beta.shape == (3, 4) and theta.shape == (3, 8)
        torch.testing.assert_close(model.transfer(x, x.flip(0)), model.decode(beta, theta.flip(0)))
    with pytest.raises(ValueError, match="topology"):
        model.encode(x[:, :-1])
    with pytest.raises(ValueError, match="no such checkpoint"):
        load_model(tmp_path / "nothing.pt")
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_model(tmp_path / "broken.pt")


def test_nan_loss_stops_and_keeps_checkpoint(data, tmp_path):
    fresh = make_trainer(data, tmp_path / "fresh", epochs=2)
    with torch.no_grad():
        fresh.model.decoder.head.bias.fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match="not finite at epoch 1; stopping, no checkpoint was written"):
        fresh.fit(log=lambda s: None)
    t = make_trainer(data, tmp_path, epochs=2)
    t.fit(log=lambda s: None, until=1)
    good = (tmp_path / "checkpoint.pt").read_bytes()
    with torch.no_grad():
        t.model.decoder.head.bias.fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match="not finite at epoch 2; stopping, the checkpoint of epoch 1 is kept"):
        t.fit(log=lambda s: None)
    t.config.variant = "no-self-consistency"  # the check on the loss itself
    with pytest.raises(TrainingDiverged, match="loss is not finite"):
        t.fit(log=lambda s: None)
    assert (tmp_path / "checkpoint.pt").read_bytes() == good


def test_supervised_needs_a_generator(data, tmp_path):
    train, val = data
    plain = train.subset(np.arange(len(train)))
    plain.generator = None
    model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, SMALL_MODEL)
    with pytest.raises(ValueError, match="supervised variant needs a parametric dataset"):
        Trainer(model, plain, None, TrainConfig(variant="supervised", batch_size=4), tmp_path)
    with pytest.raises(ValueError, match="larger than the training set"):
        Trainer(model, train, None, TrainConfig(batch_size=len(train) + 1), tmp_path)
    with pytest.raises(ValueError, match="unknown variant"):
        TrainConfig(variant="half")


def test_augmentation_is_one_scale_plus_small_noise():
    x = torch.randn(4, 50, 3)
    y = augment(x, torch.Generator().manual_seed(1))
    # Fit y = s x + n: one scale for the batch, noise in [0, 0.01).
    s = float((x * y).sum() / (x * x).sum())
    n = y - s * x
    assert 0.7 <= s <= 1.3
    assert n.min() > -1e-3 and n.max() < 0.011


def test_size_augmentation_hides_the_size_of_the_input():
    """With ``sizes`` each mesh gets the size of a random one of them, +-30 %: the same mesh at any scale
    gives the same augmented mesh for the same random draws."""
    x = torch.randn(6, 80, 3, dtype=torch.float64)
    x = x - x.mean(1, keepdim=True)
    big = x * torch.tensor([0.2, 1.0, 3.0, 7.0, 0.5, 11.0], dtype=torch.float64)[:, None, None]
    sizes = torch.tensor([0.5, 2.0])
    y = augment(x, torch.Generator().manual_seed(3), sizes)
    torch.testing.assert_close(augment(big, torch.Generator().manual_seed(3), sizes), y)
    assert len(set(np.round(mesh_size(y).numpy(), 4))) == 6  # one draw per mesh, not per batch


def test_size_augmentation_draws_the_sizes_it_is_given():
    # Sizes 0.1 and 10 m: every output lies within +-30 % of one of them (2 % more for the 1 cm noise,
    # which is large beside 0.1 m), and both occur.
    x = torch.randn(400, 30, 3)
    out = mesh_size(augment(x, torch.Generator().manual_seed(0), torch.tensor([0.1, 10.0])))
    near_small = (out > 0.7 * 0.1 * 0.98) & (out < 1.3 * 0.1 * 1.02)
    near_large = (out > 0.7 * 10 * 0.98) & (out < 1.3 * 10 * 1.02)
    assert bool((near_small | near_large).all())
    assert 0.35 < float(near_small.float().mean()) < 0.65
    rms = np.sqrt((np.linalg.norm(x.numpy() - x.numpy().mean(1, keepdims=True), axis=2) ** 2).mean(1))
    np.testing.assert_allclose(mesh_size(x).numpy(), rms, rtol=1e-5)
    with pytest.raises(ValueError, match="scale augmentation"):
        TrainConfig(scale_augmentation="per-mesh")


def test_augmentation_noise_has_the_amplitude_it_is_given():
    """``T``'s noise is uniform in [0, noise) per coordinate: none at 0, the release's 0.01 m by default,
    and the tenth of it that data with expression classes get (their expressions move by millimetres)."""
    from warpshape.synthetic import closed_mesh, synthetic_dataset
    from warpshape.train.trainer import EXPRESSION_NOISE, default_noise

    x = torch.randn(64, 50, 3)
    scaled = augment(x, torch.Generator().manual_seed(1), noise=0.0)
    s = scaled / x
    assert torch.allclose(s, s.flatten()[0].expand_as(s))  # a pure scaling: one factor for the batch
    for amplitude in (0.01, 0.001):
        noise = augment(x, torch.Generator().manual_seed(1), noise=amplitude) - scaled  # the same draws
        assert 0 <= float(noise.min()) and float(noise.max()) < amplitude
        assert abs(float(noise.mean()) - amplitude / 2) < 0.02 * amplitude
    assert torch.equal(augment(x, torch.Generator().manual_seed(1)),
                       augment(x, torch.Generator().manual_seed(1), noise=0.01))
    ds = synthetic_dataset(*closed_mesh(200), 3, 4)
    assert default_noise(ds) == 0.01 == TrainConfig().noise
    ds.expressions = np.zeros(len(ds), dtype=np.int64)
    assert default_noise(ds) == EXPRESSION_NOISE == 0.001
    for bad in (-0.001, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="noise must be a finite number >= 0"):
            TrainConfig(noise=bad)


def test_trainer_draws_the_pose_encoder_sizes_from_its_training_set(data, tmp_path):
    t = make_trainer(data, tmp_path, scale_augmentation="size")
    sizes = mesh_size(torch.as_tensor(data[0].vertices))
    torch.testing.assert_close(t.sizes, sizes)
    x = torch.as_tensor(data[0].vertices[:4]) * 10  # far larger than anything in training
    out = mesh_size(t.augment(x, torch.Generator().manual_seed(0)))
    assert bool(((out > 0.69 * sizes.min()) & (out < 1.31 * sizes.max())).all())
    assert make_trainer(data, tmp_path / "release").sizes is None


def _ddp_worker(rank, world, port, x1, x2, a1, a2, state, out):
    import torch.distributed as dist

    from warpshape.train import distributed

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    # Two threads a rank, so each rank also splits its Warp launches over the launch helper's pool.
    torch.set_num_threads(2)
    distributed.start("gloo", rank=rank, world_size=world)
    train = load("smal", split="train", quiet=True, **TINY)
    model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, SMALL_MODEL)
    model.load_state_dict(state)
    ddp = torch.nn.parallel.DistributedDataParallel(ConsistencyLoss(model))
    sl = slice(rank, None, world)
    lc, ls = ddp(x1[sl], x2[sl], a1[sl], a2[sl])
    (0.5 * lc + 0.5 * ls).backward()
    if rank == 0:
        torch.save({k: p.grad for k, p in model.named_parameters()}, out)
    del ddp, lc, ls
    dist.barrier()  # rank 0 has written the gradients before either rank tears the group down
    distributed.end()
    # Nothing of the group may outlive it into the interpreter's teardown (train/distributed.py).
    left = distributed.threads_left()
    assert not left, f"rank {rank}: {left} still running after the process group ended"


@pytest.mark.distributed
def test_ddp_two_processes_average_to_the_joint_batch(data, tmp_path):
    """Two ranks of two threads each, eight times over (a fault that struck one run in two would pass
    eight in a row once in 256): each time the gradients equal the joint batch's, and the process group
    leaves no thread running behind it."""
    import socket

    import torch.multiprocessing as mp

    train, _ = data
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, SMALL_MODEL)
    x = torch.as_tensor(train.vertices[:8])
    x1, x2 = x[:4], x[4:]
    a1, a2 = augment(x1), augment(x2)
    lc, ls = ConsistencyLoss(model)(x1, x2, a1, a2)
    (0.5 * lc + 0.5 * ls).backward()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    for run in range(8):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        out = tmp_path / f"grads{run}.pt"
        mp.spawn(_ddp_worker, args=(2, port, x1, x2, a1, a2, state, str(out)), nprocs=2, join=True)
        grads = torch.load(out)
        for name, p in model.named_parameters():
            torch.testing.assert_close(grads[name], p.grad, rtol=1e-4, atol=1e-7)


def _cli(*args, env_extra=None, timeout=600):
    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "warpshape.train", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def _main(capsys, *args):
    """``warpshape-train ARGS`` in this process (a fresh Python costs more than most of these runs),
    reported as :func:`_cli` reports the program: returncode, stdout, stderr."""
    import types

    from warpshape.cli import train as train_cli

    capsys.readouterr()
    try:
        code = train_cli.main(list(args))
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return types.SimpleNamespace(returncode=code or 0, stdout=out.out, stderr=out.err)


def test_cli_bad_arguments(tmp_path, capsys):
    tiny = ["--num-shapes", "6", "--num-poses", "4", "--vertices", "500", "--quiet", "--out", str(tmp_path)]
    cases = [
        (["--dataset", "nonsense"], "not a dataset name"),
        (["--dataset", str(tmp_path / "missing_folder")], "missing_folder"),
        (["--dataset", "smal", "--variant", "half", *tiny], "argument --variant: invalid choice: 'half'"),
        (["--dataset", "smal", "--batch-size", "100000", *tiny], "larger than the training set"),
        (["--dataset", "smal", "--epochs", "0", *tiny], "argument --epochs: must be >= 1, got 0"),
        (["--dataset", "smal", *tiny, "--vertices", "300"], "too few to keep one closed surface"),
        (["--dataset", "smal", "--bogus"], "unrecognized arguments: --bogus"),
    ]
    for k, (args, message) in enumerate(cases):
        r = _cli(*args) if k == len(cases) - 1 else _main(capsys, *args)  # the last one as a program
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_cli_trains_and_resumes(tmp_path, capsys):
    args = ["--dataset", "smal", "--num-shapes", "6", "--num-poses", "4", "--vertices", "500",
            "--test-fraction", "0.34", "--batch-size", "8", "--quiet", "--out", str(tmp_path),
            "--shape-dim", "4", "--pose-dim", "8"]
    r = _cli(*args, "--epochs", "1")
    assert r.returncode == 0, r.stderr
    assert "not SMAL" in r.stdout and "epoch 1" in r.stdout
    r = _main(capsys, *args, "--epochs", "2", "--resume")  # in this process: the program started above
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]
    assert "epoch 1 " not in r.stdout and "epoch 2" in r.stdout
    # Without --epochs, --resume finishes the run as it was started, not to the preset's epochs.
    r = _main(capsys, *args, "--resume")
    assert r.returncode == 0, r.stderr
    assert "nothing to train" in r.stdout and "already holds 2 epochs" in r.stdout
    # The end of training draws the validation pose-transfer grid and the curves.
    import matplotlib.image

    for name in ("pose_transfer.png", "curves.png"):
        img = matplotlib.image.imread(tmp_path / name)
        assert img.shape[0] > 100 and img[..., :3].std() > 0.05, name


def _torchrun(*args):
    return [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "-m", "warpshape.train", *args]


def _worker_of_rank(parent: int, rank: int) -> int | None:
    """The PID of the torchrun worker (a child of ``parent``) whose environment says ``RANK=rank``."""
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/environ", "rb") as fh:
                env = fh.read().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent and f"RANK={rank}".encode() in env:
            return int(entry)
    return None


def _epoch_losses(out):
    return [{k: r[k] for k in ("epoch", "loss", "loss_cross", "loss_self", "val_pose_transfer_mm")}
            for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())]


@pytest.mark.distributed
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the ranks' processes through /proc")
def test_torchrun_two_cpu_processes_stop_together_and_resume_exactly(tmp_path):
    """Two ranks under the real torchrun: SIGTERM to one rank alone stops both at the same step
    boundary with one checkpoint (rank 0's), and ``--resume`` repeats the uninterrupted run's losses."""
    import signal
    import time

    def args(out, *more):
        return ["--dataset", "smal", "--num-shapes", "6", "--num-poses", "4", "--vertices", "500",
                "--test-fraction", "0.34", "--batch-size", "2", "--quiet", "--out", str(out), "--epochs", "3",
                "--device", "cpu", "--checkpoint-every", "3", *more]

    reference = tmp_path / "reference"
    r = subprocess.run(_torchrun(*args(reference)), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "batch 2 x 2 processes" in r.stdout
    assert read_checkpoint(reference / "checkpoint.pt")["epoch"] == 3

    out = tmp_path / "run"
    proc = subprocess.Popen(_torchrun(*args(out)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "checkpoint.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        rank1 = _worker_of_rank(proc.pid, 1)
        assert rank1 is not None, "no rank 1 worker found"
        os.kill(rank1, signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    stops = [line for line in stderr.splitlines() if "warpshape-train: stopped by SIGTERM" in line]
    assert proc.returncode != 0 and len(stops) == 1, stderr[-3000:]  # both ranks stopped; rank 0 said so
    assert "exitcode  : 143" in stderr, stderr[-3000:]
    ckpt = read_checkpoint(out / "checkpoint.pt")
    assert ckpt["epoch"] < 3
    if ckpt["position"] is not None:  # within an epoch: both ranks' streams, in rank 0's one file
        assert len(ckpt["position"]["generators"]) == len(ckpt["position"]["sums"]) == 2
    assert {p.name for p in out.iterdir()} <= {"checkpoint.pt", "metrics.jsonl", "tensorboard"}
    r = subprocess.run(_torchrun(*args(out, "--resume")), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming " in r.stdout
    assert _epoch_losses(out) == _epoch_losses(reference)


def test_resume_treats_settings_newer_than_the_checkpoint_as_their_defaults(tmp_path):
    """A checkpoint written before a setting existed resumes when the setting is at its default, and is
    refused, naming it, when it is not."""
    from warpshape.synthetic import closed_mesh, synthetic_dataset
    from warpshape.train.trainer import build_model

    v, f = closed_mesh(200)
    data = synthetic_dataset(v, f, 3, 3)

    def trainer(**config):
        torch.manual_seed(0)
        return Trainer(build_model(data), data, None, TrainConfig(epochs=2, batch_size=4, val_pairs=0, **config),
                       tmp_path, quiet=True)

    t = trainer()
    t.fit(until=1)
    path = tmp_path / "checkpoint.pt"
    ckpt = torch.load(path, weights_only=True)
    del ckpt["train_config"]["augment_proxy"]  # as written before the setting existed
    del ckpt["train_config"]["scale_augmentation"]
    del ckpt["model_export"]["config"]["min_coarse_vertices"]
    torch.save(ckpt, path)
    trainer().resume()
    with pytest.raises(ValueError, match="augment_proxy"):
        trainer(augment_proxy=False).resume()
    with pytest.raises(ValueError, match="scale_augmentation"):
        trainer(scale_augmentation="size").resume()


def test_resume_refuses_another_preset_and_other_data(data, tmp_path):
    make_trainer(data, tmp_path, epochs=2, preset="quick").fit(log=lambda s: None, until=1)
    # long shares quick's model; resuming a quick run as long would keep quick's cosine period.
    with pytest.raises(ValueError, match="preset"):
        make_trainer(data, tmp_path, epochs=4, preset="long").resume()
    make_trainer(data, tmp_path, epochs=4, preset="quick").resume()  # more epochs of the same preset: fine
    # A plain --resume finishes the run as it started; a preset's schedule must match the run's exactly.
    finish = make_trainer(data, tmp_path, epochs=4, preset="quick")
    finish.resume(epochs="saved")
    assert finish.config.epochs == 2 and finish.epoch == 1
    with pytest.raises(ValueError, match="epochs: 2 there, 4 here"):
        make_trainer(data, tmp_path, epochs=4, preset="quick").resume(epochs="exact")
    make_trainer(data, tmp_path, epochs=2, preset="quick").resume(epochs="exact")
    with pytest.raises(ValueError, match="epochs: 2 there, 1 here; fewer would end it"):
        make_trainer(data, tmp_path, epochs=1, preset="quick").resume()
    with pytest.raises(ValueError, match="'given', 'saved' or 'exact'"):
        make_trainer(data, tmp_path, epochs=2, preset="quick").resume(epochs="more")
    # The same command line (here: no options) on other data, as after a default changed, is refused.
    def run(train, out):
        torch.manual_seed(0)
        model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, SMALL_MODEL)
        cfg = TrainConfig(epochs=2, batch_size=4, val_pairs=0)
        return Trainer(model, train, None, cfg, out, device="cpu", quiet=True,
                       dataset_info={"name": "smal", "options": {}})

    run(data[0], tmp_path / "b").fit(log=lambda s: None, until=1)
    other = load("smal", split="train", quiet=True, **{**TINY, "num_poses": 5})
    with pytest.raises(ValueError, match="num_poses 4 there, 5 here"):
        run(other, tmp_path / "b").resume()


def test_checkpoints_of_the_old_default_smal_data_rebuild_it():
    """Before checkpoints recorded the resolved options, smal's default size was 40 x 24: a checkpoint
    whose options named no size trained on that, and is scored on it, not on today's default."""
    from warpshape.checkpoint import check_data, data_options

    old = {"name": "smal", "options": {}}
    assert data_options(old) == {"num_shapes": 40, "num_poses": 24, "vertices": 2500}
    assert data_options({"name": "smal", "options": {"num_shapes": 6}}) == {"num_shapes": 6}
    assert data_options({"name": "smal", "options": {}, "resolved": {"num_shapes": 160}}) == {}
    ds = load("smal", split="all", quiet=True, **TINY)
    with pytest.raises(ValueError, match="num_shapes 40 there, 6 here"):
        check_data(old, ds, "ck.pt")
    check_data({"name": "smal", "options": dict(TINY)}, ds, "ck.pt")
    check_data({"name": "smal", "options": {}, "resolved": ds.options}, ds, "ck.pt")
