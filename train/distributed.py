"""Starting and ending the process group of a multi-process run, so that nothing of it outlives the run.

``torch.nn.parallel.DistributedDataParallel`` imports ``torch._dynamo`` the first time one is built.
Imported after ``init_process_group``, ``torch._dynamo`` keeps references to the default group (the
group object's reference count goes from 10 to 20, none of them visible to the garbage collector), so
``destroy_process_group()`` no longer destroys it: the gloo group's two work threads, its TCP event
loop and, on rank 0, the TCP store's server thread keep running until the interpreter tears its modules
down at exit, in whatever order that happens. Imported before, it holds nothing of the group: :func:`end`
destroys it, and its threads are joined as soon as nothing else holds it (a DDP module does until it
is freed), while the interpreter is whole. :func:`threads_left` names the ones still running (the
tests check that none is).

A stop asked for by a signal (SIGTERM, Ctrl-C) reaches one process, or each at another step; the ranks
agree on it at every step boundary (:func:`agreed_stop`), so that all stop at the same step and write
one checkpoint of one state.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import signal
import threading

import torch
import torch.distributed as dist

# Names (``/proc/self/task/*/comm``) of the threads a gloo process group and its TCP store start.
GROUP_THREADS = ("gloo_tcp_loop", "pt_gloo_runloop", "pt_tcpstore_uv")


def start(backend: str, **kwargs) -> None:
    """``torch.distributed.init_process_group(backend, **kwargs)``, with ``torch._dynamo`` imported
    first (see the module docstring)."""
    importlib.import_module("torch._dynamo")
    dist.init_process_group(backend, **kwargs)


def end() -> None:
    """``destroy_process_group()`` if a group is running (its threads end with the last reference to
    it: here, unless a DDP module still holds it)."""
    if dist.is_initialized():
        dist.destroy_process_group()


NO_SIGNAL = 1 << 16  # a stop asked for without a signal, in the number the ranks agree on


def running() -> bool:
    """Whether this process is one of several in a running process group."""
    return dist.is_initialized() and dist.get_world_size() > 1


def gathered(tensor: torch.Tensor, device) -> list[torch.Tensor]:
    """``tensor`` of every rank, in rank order (on ``device`` under NCCL, which needs it there, else on
    the CPU). Every rank must call it with a tensor of the same shape and dtype."""
    tensor = tensor.to(device if dist.get_backend() == "nccl" else "cpu")
    out = [torch.empty_like(tensor) for _ in range(dist.get_world_size())]
    dist.all_gather(out, tensor)
    return out


def agreed_stop(asked, device) -> int | None:
    """The stop every rank agrees on, from this rank's ``asked`` (``None``, ``0`` or ``False``: none;
    ``True``: one without a signal; else a signal number): the largest any rank asked for, as a signal
    number or :data:`NO_SIGNAL`, or ``None`` if no rank asked. One collective when several processes
    run (every rank must call it at the same point), none otherwise."""
    asked = 0 if not asked else NO_SIGNAL if asked is True else int(asked)
    if running():
        flag = torch.tensor([asked], device=device if dist.get_backend() == "nccl" else "cpu")
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        asked = int(flag.item())
    return asked or None


def signal_of(asked: int) -> int | None:
    """The signal number of an agreed stop (:func:`agreed_stop`), ``None`` for :data:`NO_SIGNAL`."""
    try:
        return int(signal.Signals(asked))
    except ValueError:
        return None


def stopped_by(asked: int) -> str:
    """``"by SIGTERM "`` for an agreed stop asked for by a signal, else ``""`` (for messages)."""
    signum = signal_of(asked)
    return f"by {signal.Signals(signum).name} " if signum is not None else ""


def threads_left() -> list[str]:
    """The names of this process's threads that belong to a process group (:data:`GROUP_THREADS`),
    one entry per thread; empty where ``/proc`` does not list them (not Linux)."""
    tasks = "/proc/self/task"
    if not os.path.isdir(tasks):  # pragma: no cover - not Linux
        return []
    names = []
    for task in os.listdir(tasks):
        try:
            with open(f"{tasks}/{task}/comm") as fh:
                name = fh.read().strip()
        except OSError:  # the thread ended meanwhile
            continue
        if name in GROUP_THREADS:
            names.append(name)
    return sorted(names)


def all_agree(ok: bool) -> bool:
    """Whether every process is ``ok`` (so that one refusing does not leave the others waiting)."""
    if not dist.is_initialized():
        return ok
    flag = torch.tensor([int(ok)], device="cuda" if dist.get_backend() == "nccl" else "cpu")
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item())


@contextlib.contextmanager
def stop_at_a_step_boundary(trainer):
    """While training: SIGTERM and SIGINT ask ``trainer`` (a :class:`~warpshape.train.trainer.Trainer`)
    to stop at its next step boundary, after its checkpoint (the ranks then agree on it:
    :func:`agreed_stop`); a second SIGINT raises ``KeyboardInterrupt`` at once."""

    def ask(signum, frame):
        if signum == signal.SIGINT and trainer.stop_requested:
            raise KeyboardInterrupt
        trainer.stop_requested = signum

    if threading.current_thread() is not threading.main_thread():  # only the main thread gets signals
        yield
        return
    previous = {s: signal.signal(s, ask) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
