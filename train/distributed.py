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
"""

from __future__ import annotations

import importlib
import os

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
