"""Training runs in a folder each, resumed where they stopped, several at once as processes of their own.

:func:`train_or_resume` trains (or finishes, or only loads) the run in one folder; :func:`train_in_parallel`
runs several of them side by side, each in a process with its share of torch's threads, and stops them
all on Ctrl-C, SIGTERM or an error. ``warpshape-experiment`` trains its tables' variants and folds with
them (``--jobs N``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path

import numpy as np

from .checkpoints import check_resumable, read_checkpoint
from .rundir import RunLock, clear_run
from .trainer import Trainer, build_model


def _with_out_hint(exc: ValueError) -> str:
    """A refusal to resume, with the way out that ``warpshape-experiment``, which has no --overwrite, has."""
    return str(exc) if "another --out" in str(exc) else f"{exc}; or pass another --out"


def train_or_resume(train_set, val_set, out_dir: Path, config, model_config, dataset_info: dict, device,
                    log=print, quiet: bool = True, epochs: str = "exact"):
    """Train one run in ``out_dir``, continuing from its checkpoint if there is one; return the model.

    ``epochs``: how ``config.epochs`` must relate to the checkpoint's (:meth:`Trainer.resume`): ``"exact"``
    (the default: a run of the preset's schedule) or ``"given"`` (``--epochs`` given: more extend it).

    The folder is locked meanwhile. Without a checkpoint, what an earlier start left there (metrics,
    pictures) is removed first, so a fresh run never appends to another run's metrics.

    Raises:
        ValueError: if another process trains there, or the checkpoint there has other data or settings.
    """
    model = build_model(train_set, model_config, config.seed, device=device)
    with RunLock(out_dir):
        trainer = Trainer(model, train_set, val_set, config, out_dir, device=device, dataset_info=dataset_info,
                          quiet=quiet)
        if (out_dir / "checkpoint.pt").is_file():
            try:
                trainer.resume(epochs=epochs, new_run="another --out")
            except ValueError as exc:
                raise ValueError(_with_out_hint(exc)) from None
            if trainer.epoch >= config.epochs:
                log(f"{out_dir}: already trained ({trainer.epoch} epochs), not trained again")
        else:
            clear_run(out_dir)
        if trainer.epoch < config.epochs:
            trainer.fit(log=log)
    return trainer.model.eval()


def _train_job(job: dict) -> None:
    """One run of :func:`train_in_parallel`, in its own process."""
    import torch

    from warpshape.datasets import load

    torch.set_num_threads(job["threads"])
    if "hold_out" in job:  # an extrapolation fold: every mesh but those of one expression class
        all_set = load(job["dataset"], split="all", quiet=True, **job["options"])
        train_set, val_set = expression_fold(all_set, job["hold_out"])[0], None
    else:
        train_set = load(job["dataset"], split="train", quiet=True, **job["options"])
        val_set = load(job["dataset"], split="test", quiet=True, **job["options"])
    tag = f"[{job['tag']}] "
    train_or_resume(train_set, val_set, job["out"], job["config"], job["model_config"], job["info"], job["device"],
                    log=lambda line: print(tag + line, flush=True), epochs=job.get("epochs", "exact"))


class JobFailed(RuntimeError):
    """A run of :func:`train_in_parallel` died or failed with an error that could not be sent back."""


def _watch_parent(parent: int) -> None:
    """End this process if the one that started it is gone (killed with no chance to stop its runs)."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)  # the checkpoint on disk is whole (written atomically); the lock dies with the process


def _job_main(job: dict, conn) -> None:
    """A process of :func:`train_in_parallel`: one job, then its error (or ``None``) sent back."""
    import threading

    threading.Thread(target=_watch_parent, args=(job["parent"],), daemon=True).start()
    # A parent started in the background (SIGINT ignored, which children inherit) still stops its runs
    # with SIGINT: the run takes it as Ctrl-C.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _train_job(job)
        conn.send(None)
    except BaseException as exc:  # noqa: BLE001 - every failure goes to the parent, which raises it
        try:
            conn.send(exc)
        except Exception:  # an exception that does not pickle
            conn.send(JobFailed(f"{job['tag']}: {type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _stop_on_signals():
    """While the runs train, SIGTERM (``kill``) raises ``SystemExit`` here and SIGINT ``KeyboardInterrupt``
    (also where the shell started this process with SIGINT ignored, as it does a background job), so the
    clean-up stops the runs as well; returns the handlers to restore (empty off the main thread, where
    Python cannot set one)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def stop(signum, frame):
        raise SystemExit(128 + signum)

    return {signal.SIGTERM: signal.signal(signal.SIGTERM, stop),
            signal.SIGINT: signal.signal(signal.SIGINT, signal.default_int_handler)}


def train_in_parallel(jobs: list[dict], workers: int) -> None:
    """Train (or finish) several runs at once, each in its own process with its share of torch's threads.

    On a CPU the model's small per-layer ops do not keep two cores busy from one process (measured in
    ``docs/learning_curves.md``), so independent runs side by side finish sooner than one after the
    other. Each job is a dict of :func:`train_or_resume`'s arguments, with ``dataset`` and ``options``
    (reloaded in the worker, from the dataset cache) in place of the data sets, ``hold_out`` for an
    extrapolation fold (the expression class its run leaves out of ``split="all"``), and ``tag`` for its
    log lines. A run folder whose checkpoint cannot go on under its job's settings is refused before
    any process starts. Jobs start in the order given, at most ``workers`` at a time. Every job runs to
    its end even when another fails; then the first failure is raised. An interrupt (Ctrl-C), SIGTERM
    or any error here stops every process at once, and a run whose parent was killed outright stops
    within a second: checkpoints are written atomically and the locks die with their processes.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    import torch

    # Here, not in the workers: a run refused there is found only after the others have trained.
    for job in jobs:
        path = Path(job["out"]) / "checkpoint.pt"
        if path.is_file():
            try:
                check_resumable(path, read_checkpoint(path)["train_config"], job["config"], job.get("epochs", "exact"),
                                "another --out")
            except ValueError as exc:
                raise ValueError(_with_out_hint(exc)) from None
    workers = max(1, min(workers, len(jobs)))
    threads = max(1, torch.get_num_threads() // workers)
    # spawn, not fork: this process has torch's and the launch helper's threads running. Daemonic, so
    # that no run outlives this process, however it ends.
    ctx = mp.get_context("spawn")
    pending, running, errors, started = list(jobs), {}, [], []
    previous = _stop_on_signals()
    try:
        while pending or running:
            while pending and len(running) < workers:
                job = pending.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_job_main, args=({**job, "threads": threads, "parent": os.getpid()}, send),
                                   name=f"warpshape-{job['tag']}", daemon=True)
                started.append(proc)
                proc.start()
                send.close()
                running[recv] = (proc, job["tag"])
            for recv in wait(list(running)):  # a job's answer, or the end of a process that died
                proc, tag = running.pop(recv)
                try:
                    exc = recv.recv()
                except EOFError:
                    exc = None
                proc.join()
                if isinstance(exc, KeyboardInterrupt):
                    raise exc  # Ctrl-C reached this run before this process: stop, start nothing more
                if exc is None and proc.exitcode != 0:
                    exc = JobFailed(f"the process training {tag} ended with exit code {proc.exitcode}")
                if exc is not None:
                    errors.append(exc)
    except BaseException as exc:
        alive = [proc for proc in started if proc.pid is not None and proc.is_alive()]
        if isinstance(exc, KeyboardInterrupt):
            # Ctrl-C reaches the whole process group, a SIGINT sent to this process alone does not: a run
            # still going after a moment did not get it, and is passed it (once: a second one would cut
            # its clean-up short); then the runs stop and release their locks before they are made to.
            end = time.monotonic() + 1
            for proc in alive:
                proc.join(max(0.0, end - time.monotonic()))
            for proc in alive:
                if proc.is_alive():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(proc.pid, signal.SIGINT)
            end = time.monotonic() + 10
            for proc in alive:
                proc.join(max(0.0, end - time.monotonic()))
        for proc in alive:
            proc.terminate()
        for proc in alive:
            proc.join()
        raise
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if errors:
        raise errors[0]


def expression_fold(all_set, held_out: int):
    """``(train, test)`` subsets of ``all_set`` (a dataset with expression classes): all meshes but those
    of expression class ``held_out``, and those; one fold of the leave-one-expression-out protocol."""
    held = all_set.expressions == held_out
    return (all_set.subset(np.flatnonzero(~held), split="train"),
            all_set.subset(np.flatnonzero(held), split="test"))


__all__ = ["JobFailed", "expression_fold", "train_in_parallel", "train_or_resume"]
