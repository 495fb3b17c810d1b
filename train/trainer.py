"""The training loop of the paper: triplets, cross- and self-consistency, one ARAP step per batch.

:meth:`Trainer.step` is the paper's training step (``docs/method.md``). An epoch's triplets,
augmentation noise and ARAP anchors all come from generators seeded by ``(seed, epoch, rank)``, so a run
resumed from an epoch's checkpoint repeats the uninterrupted run exactly on CPU. Under ``torchrun`` the
loss module runs in DistributedDataParallel and every rank trains on its share of each global batch.

A run can also stop between two steps of an epoch (:attr:`Trainer.checkpoint_every`, or a stop asked
for by a signal handler through :attr:`Trainer.stop_requested`): the checkpoint then also holds the
epoch's position (steps done, every rank's generator state, the loss sums so far), and a resumed run
repeats the uninterrupted one exactly on CPU from there too.

Beside it: the run's settings and presets (:mod:`.config`), its checkpoint and the checks before a
resume (:mod:`.checkpoints`), the ranks' agreement on a stop (:mod:`.distributed`), the timing of its
steps and the records of its epochs (:mod:`.metrics`), several runs side by side (:mod:`.jobs`).
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from warpshape.checks import best_device
from warpshape.checkpoint import jsonable, read_checkpoint
from warpshape.datasets import TripletSampler
from warpshape.datasets.parametric import on_device
from warpshape.evaluation import pose_transfer_errors, pose_transfer_pairs, reconstruction_errors

from . import checkpoints, distributed, metrics
from .checkpoints import check_resumable
from .config import (CPU_MODEL, EXPRESSION_NOISE, PRESET_MODELS, PRESETS, SCALE_AUGMENTATIONS, VARIANTS,
                     TrainConfig, config_from_preset, default_noise)
from .losses import ConsistencyLoss, augment, mesh_size
from .metrics import PHASES, Timings


class TrainingDiverged(RuntimeError):
    """The loss became NaN or inf; the run stops, and the checkpoint of its last finished epoch (if it
    wrote one) stays as it was."""


class TrainingStopped(RuntimeError):
    """A stop was asked for (:attr:`Trainer.stop_requested`); the run stopped at a step boundary after
    writing the checkpoint of its exact state. ``signum`` is the signal that asked, if one did."""

    def __init__(self, message: str, signum: int | None = None):
        super().__init__(message)
        self.signum = signum


def _seed(*parts: int) -> int:
    # Shifted as a Python int: NumPy before 2.0 refuses ``uint64 >> int`` (the value is the same).
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint64)[0]) >> 1


class Trainer:
    """Trains a :class:`~warpshape.model.ShapePoseAutoencoder` on a training set of triplets.

    Args:
        model: the autoencoder (moved to ``device``).
        train_set: :class:`~warpshape.datasets.MeshDataset` to train on.
        val_set: held-out subjects for ``val_pose_transfer_mm`` (parametric data), or ``None``.
        config: :class:`TrainConfig`.
        out_dir: where ``checkpoint.pt`` and ``metrics.jsonl`` go.
        device: torch device (default: CUDA if torch sees one, else CPU; per rank under torchrun).
        dataset_info: ``{"name": ..., "options": ...}`` saved with checkpoints, checked on resume.
        quiet: no progress bar.
        compile: run the step's network work (the proxy's decoding, the losses' forward and backward)
            through ``torch.compile(fullgraph=True)``, and AdamW's fused kernel: the same values to float
            rounding, after a compile of its own at the first step (and at a batch of a new size); not
            saved with the run.

    Attributes (besides the arguments):
        sizes: ``(N,)`` float32 size of every training mesh (``warpshape.train.losses.mesh_size``, metres)
            for the ``"size"`` scale augmentation, else ``None``.
        checkpoint_every: also write the checkpoint after every this many steps of the run (counted
            over all epochs), between the end-of-epoch ones (``None``: at epoch ends only).
        stop_requested: set it (to the number of the signal that asks, or ``True``) from a signal handler
            or another thread: the run writes the checkpoint of its exact state at the next step boundary and
            raises :class:`TrainingStopped`. Under ``torchrun`` the ranks agree at every step boundary,
            so all stop at the same step when any one is asked to.
    """

    checkpoint_every: int | None = None
    stop_requested: int | None = None
    _position: dict | None = None  # where a resumed run stands within its epoch (None: at its start)
    saved_step: int | None = None  # step within the epoch of the checkpoint on disk (None: an epoch end)

    def __init__(self, model, train_set, val_set, config: TrainConfig, out_dir, device=None,
                 dataset_info: dict | None = None, quiet: bool = False, compile: bool = False):
        self.config = config
        self.out_dir = Path(out_dir)
        self.quiet = quiet
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
        self.device = torch.device(device) if device is not None else best_device()
        if config.variant == "supervised" and not train_set.parametric:
            raise ValueError(
                f"{train_set.name}: the supervised variant needs a parametric dataset (with generate()); "
                "this one has none"
            )
        if config.batch_size > len(train_set):
            raise ValueError(f"batch size {config.batch_size} is larger than the training set ({len(train_set)} meshes)")
        if config.batch_size < self.world:
            raise ValueError(f"batch size {config.batch_size} is smaller than the number of processes ({self.world})")
        if config.batch_size % self.world:
            raise ValueError(f"batch size {config.batch_size} does not divide evenly among {self.world} processes")
        self.model = model.to(self.device)
        self.train_set, self.val_set = train_set, val_set
        # "resolved": every option of the data with its defaults, so that the data a run trained on can
        # be checked and rebuilt even after a default changes (warpshape.checkpoint.check_data).
        self.dataset_info = {**(dataset_info or {"name": train_set.name, "options": train_set.options}),
                             "resolved": jsonable(train_set.options)}
        self.sampler = TripletSampler(train_set.subjects, seed=config.seed)
        # an array's meshes as one tensor; meshes kept as body-model parameters are made per batch there
        self.data = on_device(train_set.vertices, self.device)
        # In slices: the whole set at once would take two more copies of it (paper-sized data on a GPU).
        self.sizes = (torch.cat([mesh_size(x) for x in self.data.split(1024)])
                      if config.scale_augmentation == "size" else None)
        self.loss_module = ConsistencyLoss(self.model)
        self._transfer = self.model.transfer  # the proxy's decoding, without gradient
        if compile:
            # The Warp ops are torch.library custom ops (warpshape/ops.py): one graph each, no break.
            self.loss_module = torch.compile(self.loss_module, fullgraph=True)
            self._transfer = torch.compile(self.model.transfer, fullgraph=True)
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.loss_module = torch.nn.parallel.DistributedDataParallel(self.loss_module, device_ids=ids)
        # Compiled, the step also takes AdamW's fused kernel (one pass over all parameters, not a few ops
        # per tensor); a resumed run keeps the optimiser its checkpoint holds.
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr, weight_decay=0.0,
                                           **({"fused": True} if compile else {}))
        steps = self.steps_per_epoch
        period = (config.restart_epochs or config.epochs) * steps
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
            self.optimizer, T_0=max(1, period), eta_min=config.eta_min
        )
        self._arap_stats = None  # ARAPStats of the latest ARAP step solved by CG, for the epoch's record
        self.faces = torch.as_tensor(train_set.faces)
        self.epoch = 0  # epochs completed
        self.saved_epoch: int | None = None  # epoch of the checkpoint on disk, written or resumed from
        self.history: list[dict] = []
        self.val_pairs = None
        if val_set is not None and val_set.parametric and config.val_pairs > 0 and val_set.num_subjects >= 2:
            self.val_pairs = pose_transfer_pairs(val_set.subjects, config.val_pairs, seed=config.seed)

    # ------------------------------------------------------------------------------------------
    @property
    def steps_per_epoch(self) -> int:
        n, b = len(self.train_set), self.config.batch_size
        full, rest = divmod(n, b)
        return full + (1 if rest >= self.world else 0)

    def batches(self, epoch: int):
        """This rank's triplets of each step of ``epoch`` (from 1), in order: ``(b, 3)`` int64 mesh indices
        (x1, x2, x3; x1 and x2 of one subject), ``b`` the global batch over the ranks."""
        for batch in self.sampler.batches(epoch, self.config.batch_size):
            if len(batch) >= self.world:  # a last batch too small to give every rank a mesh is dropped
                # Equal shares: DDP averages the ranks' gradients with equal weights, so a rank with
                # fewer meshes would weigh each of them more (the rest of a last batch is dropped).
                yield batch[: len(batch) - len(batch) % self.world][self.rank :: self.world]

    def augment(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """The augmentation ``T`` (:func:`~warpshape.train.losses.augment`) of ``x (B, V, 3)`` metres, as
        the config sets it, drawn from ``generator``."""
        return augment(x, generator, self.sizes, self.config.noise)

    def proxy(self, idx: np.ndarray, x2: torch.Tensor, x3: torch.Tensor, generator) -> torch.Tensor | None:
        """``proxy``, x3's shape in x2's pose (``(B, V, 3)`` metres, no gradient), before ARAP: decoded from
        x3's shape code and the augmented x2's pose code; the generator's ground truth in the
        ``"supervised"`` variant; ``None`` without self-consistency. ``idx``: the step's ``(B, 3)`` triplets."""
        variant = self.config.variant
        if variant == "no-self-consistency":
            return None
        if variant == "supervised":
            make_rows = getattr(self.data, "make_rows", None)
            if make_rows is not None:  # kept as parameters: made where training runs, as the batch is
                return make_rows(idx[:, 2], idx[:, 1])
            ds = self.train_set
            mesh = ds.generate(ds.shape_params[idx[:, 2]], ds.pose_params[idx[:, 1]])
            return torch.as_tensor(mesh, device=self.device)
        with torch.no_grad():
            proxy = self._transfer(x3, self.augment(x2, generator))
        if not bool(torch.isfinite(proxy).all()):
            # Parameters are the same on every rank, so every rank stops here together.
            raise TrainingDiverged(f"the decoded proxy is not finite at epoch {self.epoch + 1}; stopping, "
                                   f"{self.kept()}")
        return proxy

    @torch.no_grad()
    def refine(self, x3: torch.Tensor, proxy: torch.Tensor, generator) -> torch.Tensor:
        """The ARAP proxy correction: one ARAP iteration of ``proxy`` towards x3's local shape, with random
        anchors (:meth:`_anchors`) held where the decoder put them; ``(B, V, 3)``, no gradient."""
        from warpshape.arap import refine

        anchors = self._anchors(len(proxy), generator)
        result = refine(x3, proxy, self.faces, anchors, iterations=1, backend=self.config.arap_backend)
        if result.solved_by_cg:  # a direct solve has no iterations to report
            self._arap_stats = result.stats
        return result.vertices

    def _anchors(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        """``(B, K)`` per-sample random anchors, ``K`` a share in ``anchor_fraction`` drawn per batch."""
        lo, hi = self.config.anchor_fraction
        v = self.train_set.num_vertices
        frac = lo + (hi - lo) * torch.rand((), generator=generator, device=self.device).item()
        k = max(1, int(round(frac * v)))
        return torch.rand((batch, v), generator=generator, device=self.device).argsort(dim=1)[:, :k]

    def step(self, idx: np.ndarray, generator: torch.Generator, timings: dict | None = None) -> dict:
        """One training step (``docs/method.md``) on triplets ``idx (B, 3)``; returns this rank's losses.

        ``generator`` draws the augmentation and the anchors; ``timings``, if given, a dict to which the
        step adds its seconds per phase (:data:`PHASES`; ARAP's not in the forward's).
        """
        clock = Timings(timings, self.device)
        with clock("data"):
            # one read of 3 B meshes (one making of them, for meshes kept as parameters)
            x1, x2, x3 = self.data[torch.as_tensor(idx.T.reshape(-1), device=self.device)].split(len(idx))
        with clock("forward"):
            proxy = self.proxy(idx, x2, x3, generator)
        if self.config.variant == "full":
            with clock("arap"):
                proxy = self.refine(x3, proxy, generator)
        with clock("forward"):
            # cross-consistency: x2's shape (x1's subject) in x1's pose gives back x1; self-consistency:
            # x1's shape in the proxy's pose (x2's) gives back x2
            x1_aug = self.augment(x1, generator)
            augment_proxy = proxy is not None and self.config.augment_proxy
            proxy_aug = self.augment(proxy, generator) if augment_proxy else proxy
            loss_cross, loss_self = self.loss_module(x1, x2, x1_aug, proxy_aug)
            loss = 0.5 * loss_cross + 0.5 * loss_self
        with clock("backward"):
            self._stop_if_not_finite(loss, loss_cross, loss_self)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with clock("optimizer"):
            self.optimizer.step()
            self._lr_used = self.optimizer.param_groups[0]["lr"]  # before the schedule moves on: the lr logged
            self.scheduler.step()
        return {"loss": loss.item(), "loss_cross": loss_cross.item(), "loss_self": loss_self.item()}

    def _stop_if_not_finite(self, loss, loss_cross, loss_self) -> None:
        """Raise :class:`TrainingDiverged` if any rank's loss is NaN or inf, before it reaches the weights."""
        finite = torch.isfinite(loss.detach()).to(torch.float32)
        if self.world > 1:
            dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        if finite.item() < 1:
            raise TrainingDiverged(
                f"loss is not finite at epoch {self.epoch + 1} (cross {loss_cross.item():.4g}, "
                f"self {loss_self.item():.4g}); stopping, {self.kept()}"
            )

    def train_epoch(self) -> dict:
        """Train the epoch after :attr:`epoch` (from where a resumed run stands in it) and return its
        record: mean losses over the ranks, seconds, steps, learning rate, seconds per step by phase."""
        epoch = self.epoch + 1
        self.model.train()
        generator = torch.Generator(device=self.device)
        generator.manual_seed(_seed(self.config.seed, epoch, self.rank))
        timings = dict.fromkeys(PHASES, 0.0)
        sums = dict.fromkeys(("loss", "loss_cross", "loss_self"), 0.0)
        steps = 0
        start = time.perf_counter()
        position, self._position = self._position, None
        if position is not None:  # resumed within this epoch: go on from its step with its state
            generator.set_state(position["generators"][self.rank])
            steps = int(position["step"])
            sums.update(position["sums"][self.rank])
            timings.update(position["timings"])
            start -= float(position["seconds"])
        bar = tqdm(total=self.steps_per_epoch, initial=steps, desc=f"epoch {epoch}/{self.config.epochs}",
                   disable=True if (self.quiet or self.rank) else None)
        with bar:
            for idx in itertools.islice(self.batches(epoch), steps, None):
                t = time.perf_counter()
                losses = self.step(idx, generator, timings)
                for k in sums:
                    sums[k] += losses[k]
                steps += 1
                bar.set_postfix_str(f"loss {sums['loss'] / steps:.4f} {time.perf_counter() - t:.2f}s/step",
                                    refresh=False)
                bar.update()
                if steps < self.steps_per_epoch:  # the epoch's end has its own checkpoint (fit)
                    self._step_boundary(epoch, steps, generator, sums, timings, start)
        seconds = time.perf_counter() - start
        means = torch.tensor([sums[k] / max(steps, 1) for k in sums], dtype=torch.float64)
        if self.world > 1:
            dist.all_reduce(means)
            means /= self.world
        record = {"epoch": epoch, **{k: float(v) for k, v in zip(sums, means)}, "seconds": seconds,
                  "steps": steps, "lr": getattr(self, "_lr_used", self.optimizer.param_groups[0]["lr"])}
        step_total = sum(timings.values())
        record["arap_share"] = timings["arap"] / step_total if step_total else 0.0
        record["step_seconds"] = {k: v / max(steps, 1) for k, v in timings.items()}
        if self._arap_stats is not None:
            record["arap_cg_iterations"] = float(np.mean(self._arap_stats.cg_iterations))
        self.epoch = epoch
        return record

    @torch.no_grad()
    def validate(self) -> dict:
        """Held-out errors (mm): pose transfer on ``val_pairs`` pairs of different subjects, and the
        reconstruction of the same pairs' first meshes; ``{}`` without parametric held-out data."""
        if self.val_pairs is None:
            return {}
        self.model.eval()
        err = pose_transfer_errors(self.model, self.val_set, self.val_pairs, device=self.device)
        meshes = self.val_set.vertices[np.unique(self.val_pairs[:, 0])]
        rec = reconstruction_errors(self.model, meshes, device=self.device)
        return {"val_pose_transfer_mm": float(err.mean()), "val_reconstruction_mm": float(rec.mean())}

    def fit(self, log=print, until: int | None = None) -> list[dict]:
        """Train until ``config.epochs`` (or ``until``) epochs are done, with a checkpoint and a metrics
        line after each."""
        epochs_log = metrics.EpochLog(self.out_dir) if self.rank == 0 else None
        last = self.config.epochs if until is None else min(until, self.config.epochs)
        while self.epoch < last:
            record = self.train_epoch()
            if self.rank == 0:
                record.update(self.validate())
                self.history.append(record)
                self.save()
                epochs_log.write(record)
                log(metrics.summary(record))
            if self.world > 1:
                dist.barrier()
            if self.epoch < last:  # (a finished run is not stopped: only its pictures are left to draw)
                self._stop_if_asked()
        if self.rank == 0 and self.epoch >= self.config.epochs:
            self.draw()
        return self.history

    def draw(self, size: int = 4) -> list[Path]:
        """Write ``curves.png`` (from ``metrics.jsonl``) and ``pose_transfer.png``: up to ``size`` held-out
        subjects (rows) in up to ``size`` held-out poses (columns), coloured by the error against the
        generator's truth where the data has one (both centred, as ``warpshape-eval`` measures)."""
        from warpshape.render import dataset_view, grid_indices, model_pose_transfer_grid, training_curves

        written = []
        if (self.out_dir / "metrics.jsonl").is_file():
            written.append(training_curves(self.out_dir / "metrics.jsonl", self.out_dir / "curves.png"))
        ds = self.val_set if self.val_set is not None and self.val_set.num_subjects >= 2 else None
        if ds is None:
            return written
        rows, cols = grid_indices(ds, size)
        written.append(model_pose_transfer_grid(
            self.model, self.out_dir / "pose_transfer.png", [(ds, i) for i in rows], ds, cols, device=self.device,
            shape_titles=[f"subject {int(ds.subjects[i])}" for i in rows],
            pose_titles=[f"mesh {i} (subject {int(ds.subjects[i])})" for i in cols],
            title=f"pose transfer on held-out subjects after {self.epoch} epochs",
            view=dataset_view(self.dataset_info.get("name"))))
        return written

    def _stop_if_asked(self) -> None:
        """At an epoch boundary (its checkpoint, if any, written): stop if a stop was asked for."""
        asked = distributed.agreed_stop(self.stop_requested, self.device)
        if asked is not None:
            raise TrainingStopped(f"stopped {distributed.stopped_by(asked)}after epoch {self.epoch}; {self.kept()}",
                                  distributed.signal_of(asked))

    def _step_boundary(self, epoch: int, steps: int, generator, sums: dict, timings: dict, start: float) -> None:
        """Between two steps of ``epoch`` (``steps`` of it done): the checkpoint of the exact state every
        ``checkpoint_every`` steps of the run, or now and a stop if one was asked for."""
        asked = distributed.agreed_stop(self.stop_requested, self.device)
        every = self.checkpoint_every
        due = every is not None and ((epoch - 1) * self.steps_per_epoch + steps) % every == 0
        if asked is None and not due:
            return
        # Every rank's generator and loss sums (its own share of each batch), so each takes up its own.
        states, losses = [generator.get_state()], [dict(sums)]
        if self.world > 1:
            states = [t.cpu() for t in distributed.gathered(states[0], self.device)]
            local = torch.tensor([sums[k] for k in sums], dtype=torch.float64)
            losses = [dict(zip(sums, t.cpu().tolist())) for t in distributed.gathered(local, self.device)]
        if self.rank == 0:
            self.save(position={"step": steps, "generators": states, "sums": losses, "timings": dict(timings),
                                "seconds": time.perf_counter() - start})
        else:
            self.saved_epoch, self.saved_step = self.epoch, steps
        if self.world > 1:
            dist.barrier()  # the checkpoint is on disk before any rank reports it
        if asked is not None:
            raise TrainingStopped(f"stopped {distributed.stopped_by(asked)}at epoch {epoch}, step {steps} of "
                                  f"{self.steps_per_epoch}; {self.kept()}", distributed.signal_of(asked))

    # ------------------------------------------------------------------------------------------
    def checkpoint(self, position: dict | None = None) -> dict:
        """Everything a resumed run needs (:func:`~warpshape.train.checkpoints.training_state`);
        ``position`` (from a step boundary) says where it stands within the epoch after ``epoch``,
        ``None`` at an epoch's end."""
        return checkpoints.training_state(epoch=self.epoch, position=position, model=self.model,
                                          optimizer=self.optimizer, scheduler=self.scheduler, config=self.config,
                                          dataset_info=self.dataset_info, history=self.history)

    def save(self, position: dict | None = None) -> Path:
        """Write ``checkpoint.pt`` atomically (temporary file, fsync, rename); ``position`` as in
        :meth:`checkpoint`."""
        path = checkpoints.write_checkpoint(self.out_dir / "checkpoint.pt", self.checkpoint(position))
        self.saved_epoch = self.epoch
        self.saved_step = None if position is None else int(position["step"])
        return path

    def close(self) -> None:
        """Free the DistributedDataParallel wrapper (and its reducer) now, while the process group is
        still there. A reducer freed after ``destroy_process_group()`` holds the group's last reference,
        and destroying the group from its deallocation, with the GIL held, joins gloo's work threads while
        one of them waits for that GIL to free the tensors of its last collective: the process hangs at
        exit (seen in about one torchrun run in two). The trainer cannot train after this."""
        import gc

        if isinstance(self.loss_module, torch.nn.parallel.DistributedDataParallel):
            self.loss_module = None
            gc.collect()  # the wrapper's reference cycles, so the reducer goes now, not at some later pass

    def kept(self) -> str:
        """What a run stopped now leaves behind, in words (for its last message)."""
        if self.saved_epoch is None:
            return "no checkpoint was written"
        if self.saved_step is not None:
            return (f"the checkpoint at epoch {self.saved_epoch + 1}, step {self.saved_step} of {self.steps_per_epoch} "
                    f"is kept ({self.out_dir / 'checkpoint.pt'})")
        return f"the checkpoint of epoch {self.saved_epoch} is kept ({self.out_dir / 'checkpoint.pt'})"

    def resume(self, path=None, epochs: str = "given", new_run: str = "another --out or --overwrite") -> None:
        """Continue from ``checkpoint.pt`` in ``out_dir`` (or ``path``).

        ``epochs`` says what ``config.epochs`` means against the checkpoint's own: ``"given"``, train to
        ``config.epochs`` (more extend the run, whose cosine keeps its period); ``"saved"``, train to the
        checkpoint's epochs (``config.epochs`` is set to them: a plain ``--resume`` finishes the run as it
        was started, even if its preset trains longer now); ``"exact"``, the two must be equal (a run of
        a preset's schedule: a run made when the preset had other epochs is another schedule).
        ``new_run`` ends a refusal: how the caller's user trains a new run instead.

        Raises:
            ValueError: naming the checkpoint, for one this run cannot continue
                (:func:`~warpshape.train.checkpoints.read_for_resume`, and a position within an epoch
                that another number of processes or another kind of device wrote).
        """
        path = Path(path) if path else self.out_dir / "checkpoint.pt"
        ckpt = checkpoints.read_for_resume(path, model=self.model, train_set=self.train_set,
                                           dataset_info=self.dataset_info, config=self.config, epochs=epochs,
                                           new_run=new_run)
        checkpoints.restore(path, ckpt, self.model, self.optimizer, self.scheduler)
        position = ckpt.get("position")
        if position is not None:
            checkpoints.check_position(path, position, self.world, self.steps_per_epoch, self.device)
        if epochs == "saved":
            self.config.epochs = int(ckpt["train_config"]["epochs"])
        self.epoch = int(ckpt["epoch"])
        self.saved_epoch = self.epoch
        self._position = position
        self.saved_step = None if position is None else int(position["step"])
        self.history = list(ckpt["history"])
        if self.rank == 0:  # metrics.jsonl holds exactly the checkpoint's epochs
            metrics.rewrite(self.out_dir / "metrics.jsonl", self.history)


def build_model(train_set, model_config=None, seed: int = 0, device=None):
    """A fresh autoencoder on ``train_set``'s topology, its hierarchy built from the mean training mesh.

    The initial weights depend only on ``seed``. ``device``: where meshes kept as body-model parameters
    are made for the mean and the normalisation, one pass (default: :func:`~warpshape.checks.best_device`, where the
    trainer trains); an array's meshes are averaged in NumPy as always. The model stays on the CPU.
    """
    from warpshape.model import ShapePoseAutoencoder

    moments = getattr(train_set.vertices, "moments", None)
    if moments is not None:  # made on demand: one pass on the training device, kept for both uses below
        moments(device if device is not None else best_device())
    torch.manual_seed(seed)
    model = ShapePoseAutoencoder(train_set.vertices.mean(axis=0), train_set.faces, model_config)
    model.set_normalization(train_set.vertices)
    return model


# The run's configuration (train/config.py), the checks before a resume (train/checkpoints.py) and the
# step's timer (train/metrics.py) are named here too, where the trainer's users have always imported them.
__all__ = ["CPU_MODEL", "EXPRESSION_NOISE", "PHASES", "PRESETS", "PRESET_MODELS", "SCALE_AUGMENTATIONS", "VARIANTS",
           "TrainConfig", "Timings", "Trainer", "TrainingDiverged", "TrainingStopped", "build_model", "check_resumable",
           "config_from_preset", "default_noise", "read_checkpoint"]
