"""One launch helper for every kernel of warpshape: all CPU cores on the CPU, one launch on CUDA.

Warp's CPU backend runs a launch on the calling thread, one kernel thread after the other, but it
releases the GIL while the kernel runs. :func:`launch` therefore splits a CPU launch along its leading
dimension into contiguous chunks, prepares each chunk's recorded launch on the calling thread, and
runs them on persistent Python threads (and the calling one), so ``n`` threads keep ``n`` cores busy. On CUDA it is a single ``wp.launch``, as the device schedules threads
itself.

A chunkable kernel takes, as one of its inputs, the index of the first item of the leading dimension
that the launch covers (by convention an ``int`` named ``start``), and adds it to its first thread
index; the launch site passes :data:`START` in that position and :func:`launch` fills it in, chunk by
chunk (0 on CUDA). Chunks are disjoint and every item is computed by the same code as in one launch,
so for kernels without atomics the result is bitwise the same for any thread count; kernels that
reduce (the CG's dot products) must reduce only within one leading item (a mesh), which keeps them
deterministic too.

A kernel whose items are cheap (a CSR row of a few nonzeros, a short spiral) may also take
:data:`STOP` (the end of its chunk) and :data:`GRAIN` (items per kernel thread): kernel thread ``t``
then computes items ``start + t * grain ...`` up to ``grain`` of them, below ``stop``, and the launch
has ``ceil((stop - start) / grain)`` threads. On the CPU, where Warp runs kernel threads one after
the other and each one has a cost of its own (it copies the launch's arguments), grain
is :data:`CPU_GRAIN`, which pays for itself on CSR rows of a few nonzeros (measured in
``benchmarks/RESULTS.md``). On CUDA it is 1, a thread per item, the mapping the device wants.
Every item is still computed by the same code, so the grain never changes a result.

**torch's OpenMP threads.** torch runs its CPU ops on an OpenMP thread pool, and GNU OpenMP (libgomp,
which torch's Linux wheels ship) lets an idle worker spin for a while after every parallel op before it
sleeps (``GOMP_SPINCOUNT``, 300,000 turns by default). A Warp launch nearly always
follows a torch op, so its chunks found torch's workers spinning on the cores they were handed, and
waited for the scheduler instead of running side by side. The environment variables that stop this
(``OMP_WAIT_POLICY=PASSIVE``) are read once, when torch loads its OpenMP runtime, so they depended on
whatever the program imported first. libgomp also shortens every spin to 100 turns (libgomp's manual,
``GOMP_SPINCOUNT``) while it manages more threads than the process has CPUs: before the first launch
that it splits, :func:`launch` therefore starts a small team of OpenMP threads on a thread of its own,
which sleep at once and stay asleep, so that the count stays above the CPUs, whatever the import order.
A policy the user chose (``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT`` in the environment) is left as it
is. An OpenMP runtime that cannot be told so (LLVM's or Intel's, in some torch builds) gets one warning
that says which variable to set before Python starts.
"""

from __future__ import annotations

import ctypes
import os
import sys
import threading
import warnings
import weakref

import warp as wp

__all__ = ["START", "STOP", "GRAIN", "CPU_GRAIN", "launch", "chunks", "quiet_openmp", "openmp_runtimes"]


class _Placeholder:
    """A launch argument that :func:`launch` fills in per chunk (see the module docstring)."""

    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return self.name


START = _Placeholder("START")  # the first leading index of a chunk
STOP = _Placeholder("STOP")  # one past its last
GRAIN = _Placeholder("GRAIN")  # leading items per kernel thread

# Items one CPU kernel thread takes in turn where a launch passes GRAIN: 16 already gave most of the
# gain on one-nonzero CSR rows and 256 little more (benchmarks/RESULTS.md); 64 keeps the last thread
# of a chunk from holding much more than its share.
CPU_GRAIN = 64

# A chunk of less work than this (in units of the cheapest kernels' per-thread work)
# costs more in dispatch (its preparation and the hand-off to a worker) than it saves; such launches
# stay on one thread.
MIN_CHUNK_WORK = 8192

# Recorded launches (``wp.launch(..., record_cmd=True)``) per (kernel, device, argument types, chunk,
# thread): a later launch only swaps the arguments in. ``wp.launch`` packs every argument with type
# checks on each call, which costs more than a small kernel runs (a CSR product of a few thousand
# rows); swapping prepared ``ctypes`` arguments costs a fraction of that (benchmarks/RESULTS.md).
_recorded: dict = {}
MAX_RECORDED = 4096

_workers: list = []  # the threads that run chunks of split launches (_Worker), made as needed and kept
_workers_lock = threading.Lock()  # held by the one launch that uses them
# Kernels that have launched once per (kernel, device, argument types): Warp builds and loads a module
# on its first launch, which must not happen from several threads at once.
_warm: set = set()


def _forget_threads() -> None:
    """In a forked child the workers' threads do not exist (only the parent's objects were copied)."""
    global _workers, _workers_lock
    _workers, _workers_lock = [], threading.Lock()
    _recorded.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_threads)


class _Worker:
    """A thread that runs one prepared launch at a time, handed over and back by two locks.

    A launch's chunks are prepared on the calling thread (:func:`_prepare`), so a worker only replays
    one: the little Python it runs holds the GIL briefly, and no queue or future stands between the
    hand-off and the kernel, whose wait for a core is the cost of a split launch.
    """

    def __init__(self):
        self._go = threading.Lock()
        self._go.acquire()
        self._done = threading.Lock()
        self._done.acquire()
        self._job = None
        self._error: BaseException | None = None
        threading.Thread(target=self._loop, name="warpshape-launch", daemon=True).start()

    def _loop(self) -> None:
        while True:
            self._go.acquire()
            try:
                self._job()
            except BaseException as exc:  # handed to the launching thread
                self._error = exc
            self._job = None
            self._done.release()

    def start(self, job) -> None:
        self._job = job
        self._go.release()

    def wait(self) -> None:
        self._done.acquire()
        if self._error is not None:
            error, self._error = self._error, None
            raise error


def _workers_for(count: int) -> list:
    """``count`` workers (made on first need); call with :data:`_workers_lock` held."""
    while len(_workers) < count:
        _workers.append(_Worker())
    return _workers[:count]


# --------------------------------------------------------------------------------------------------
# OpenMP runtimes whose idle threads spin (see the module docstring)
# --------------------------------------------------------------------------------------------------
# How a user chooses the way OpenMP threads wait: with any of these set, the runtime is left alone.
WAIT_POLICY_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")
# File names of the OpenMP runtimes torch builds link: GNU's (``libgomp.so.1``, or renamed with a hash in
# torch's wheels), LLVM's and Intel's.
OPENMP_RUNTIMES = ("libgomp", "libomp", "libiomp5")

_openmp_lock = threading.Lock()
_openmp_extra = 0  # sleeping OpenMP threads started so far, over all idle teams
_openmp_ok_from: float = float("inf")  # launches of this many threads or more need nothing more done
_openmp_saw_torch = False  # whether torch was loaded when the runtimes were last looked at
_openmp_warned = False
_openmp_teams: list = []  # (runtime path, team size, thread) of every idle team


@ctypes.CFUNCTYPE(None, ctypes.c_void_p)
def _nothing(_data) -> None:
    """The body of the idle teams' one parallel region."""


def openmp_runtimes() -> list[str]:
    """Paths of the OpenMP runtimes loaded into this process, from ``/proc/self/maps`` (empty where it
    cannot be read, e.g. on macOS or Windows)."""
    try:
        with open("/proc/self/maps") as fh:
            paths = {fields[5].strip() for fields in (line.split(None, 5) for line in fh) if len(fields) == 6}
    except OSError:
        return []
    return sorted(p for p in paths if os.path.basename(p).startswith(OPENMP_RUNTIMES))


def _available_cpus() -> int:
    """The CPUs this process may run on, as libgomp counts them (its affinity mask)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _start_idle_team(runtime: str, size: int) -> bool:
    """Start ``size`` OpenMP threads of ``runtime`` (libgomp) on a thread of their own, and return once
    they have run their (empty) parallel region; ``size - 1`` of them are new and sleep from then on.

    The team is libgomp's thread pool of that thread, so the thread stays alive, parked, for the rest of
    the process; the GIL is released while it waits.
    """
    try:
        parallel = ctypes.CDLL(runtime).GOMP_parallel  # GCC's entry point of ``#pragma omp parallel``
    except (OSError, AttributeError):
        return False
    parallel.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
    parallel.restype = None
    ready = threading.Event()

    def hold() -> None:
        parallel(ctypes.cast(_nothing, ctypes.c_void_p), None, size, 0)
        ready.set()
        threading.Event().wait()

    thread = threading.Thread(target=hold, name="warpshape-openmp-idle", daemon=True)
    thread.start()
    _openmp_teams.append((runtime, size, thread))
    return ready.wait(30.0)


def quiet_openmp(threads: int) -> None:
    """Before a CPU launch split over ``threads`` threads: see that the OpenMP runtimes' idle threads do
    not spin on the cores its chunks need (module docstring). Cheap after the first call.

    For libgomp, its manual's rule: idle threads spin 100 turns instead of 300,000 while libgomp manages
    more threads than there are CPUs. It manages the initial thread, torch's ``threads - 1`` workers and
    the workers of other threads' teams, so ``cpus - threads + 1`` sleeping workers make the difference.
    Nothing is done where the user set a wait policy (:data:`WAIT_POLICY_VARIABLES`).
    """
    global _openmp_extra, _openmp_ok_from, _openmp_saw_torch, _openmp_warned
    torch_loaded = "torch" in sys.modules
    if threads >= _openmp_ok_from and torch_loaded == _openmp_saw_torch:
        return
    with _openmp_lock:
        if torch_loaded != _openmp_saw_torch:
            _openmp_saw_torch, _openmp_ok_from = torch_loaded, float("inf")  # a runtime may have come with it
        if threads >= _openmp_ok_from:
            return
        if any(v in os.environ for v in WAIT_POLICY_VARIABLES):
            _openmp_ok_from = 0
            return
        runtimes = openmp_runtimes()
        gnu = [r for r in runtimes if os.path.basename(r).startswith("libgomp")]
        other = [r for r in runtimes if r not in gnu]
        if other and not _openmp_warned:
            _openmp_warned = True
            warnings.warn(
                f"the OpenMP runtime {os.path.basename(other[0])} keeps its idle threads spinning after every "
                "parallel op, on the cores that warpshape's threaded CPU launches need, and cannot be told "
                "otherwise once loaded: set KMP_BLOCKTIME=0 (or OMP_WAIT_POLICY=PASSIVE) in the environment "
                "before Python starts", RuntimeWarning, stacklevel=4)
        missing = _available_cpus() - threads + 1 - _openmp_extra
        if gnu and missing > 0:
            # Every libgomp loaded counts its own threads; torch's is the one whose workers spin here.
            started = [_start_idle_team(runtime, missing + 1) for runtime in gnu]
            if any(started):  # a libgomp without GOMP_parallel (before GCC 4.9) is not tried again
                _openmp_extra += missing
        _openmp_ok_from = threads


def chunks(n: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous ``(start, stop)`` ranges covering ``range(n)``, sizes differing by at most 1."""
    parts = max(1, min(int(parts), int(n)))
    base, extra = divmod(int(n), parts)
    out, start = [], 0
    for k in range(parts):
        stop = start + base + (1 if k < extra else 0)
        out.append((start, stop))
        start = stop
    return out


def _signature(kernel, args) -> tuple:
    return (kernel, *((a.dtype, a.ndim) if isinstance(a, wp.array) else type(a) for a in args))


def _seen(a):
    """What :func:`_prepare` remembers of an argument it packed: a weak reference to an array, the type
    and value of a Python number, else ``None`` (packed again every time)."""
    if isinstance(a, wp.array):
        return weakref.ref(a)
    if a.__class__ in (int, float, bool):
        return (a.__class__, a)
    return None


def _prepare(kernel, dims, inputs, outputs, device, stream, slot):
    """The recorded launch of ``wp.launch(kernel, dims, inputs, outputs)``, ready to run with
    ``.launch(stream)``: from the second call on (same kernel, device, argument types, ``slot`` and
    calling thread) the recorded one with the new arguments swapped in."""
    args = inputs + outputs
    key = (_signature(kernel, args), device.alias, slot, threading.get_ident())
    entry = _recorded.get(key)
    if entry is None:
        # The first launch of a signature goes through wp.launch, which checks every argument's type
        # (and picks the overload of a generic kernel) and records the packed launch for next time.
        cmd = wp.launch(kernel, dims, inputs=inputs, outputs=outputs, device=device, stream=stream, record_cmd=True)
        # The packed ctypes arguments are all a replay needs; the argument objects the launch keeps (for
        # graph capture, which warpshape does not use) would only keep this call's arrays alive.
        cmd.fwd_args = cmd.adj_args = None
        if len(_recorded) >= MAX_RECORDED:
            _recorded.clear()
        _recorded[key] = (cmd, [dims, *(_seen(a) for a in args)])
        return cmd
    cmd, seen = entry
    if dims != seen[0]:
        cmd.set_dim(dims)
        seen[0] = dims
    # Only what changed since this command's last launch is packed again (a CG iteration changes one
    # number of its twenty arguments). An array is the same one only if it is the same object: a weak
    # reference, so a recorded launch keeps no array alive.
    for i, a in enumerate(args):
        last = seen[i + 1]
        if isinstance(a, wp.array):
            if last.__class__ is weakref.ref and last() is a:
                continue
            # Same dtype and rank as the recorded argument (the key says so): its ctypes view is exact.
            cmd.set_param_at_index_from_ctype(i, a.__ctype__())
        elif a.__class__ in (int, float, bool) and last.__class__ is tuple and last[0] is a.__class__ \
                and last[1] == a:
            continue
        else:
            cmd.set_param_at_index(i, a)
        seen[i + 1] = _seen(a)
    return cmd


def launch(kernel, dim, inputs, outputs=(), device=None, stream=None, threads: int = 1,
           thread_work: int = 1) -> None:
    """``wp.launch(kernel, dim, inputs, outputs)``, split over ``threads`` CPU threads along ``dim[0]``.

    Args:
        kernel: a Warp kernel whose inputs include an ``int`` first leading index (see the module
            docstring), passed as :data:`START` in ``inputs``; without one, the launch is never split.
            :data:`STOP` and :data:`GRAIN` in ``inputs`` are filled in too (items per kernel thread).
        dim: launch dimensions, an ``int`` or up to 4 ``int``; the first one is split.
        inputs, outputs: as for ``wp.launch``.
        device: Warp device (``None``: the device of the first array argument, else Warp's default).
        stream: Warp stream on CUDA (the torch stream), or ``None``.
        threads: CPU threads to use (``torch.get_num_threads()`` at the torch-facing call sites); the
            launch uses fewer where a chunk would hold less than :data:`MIN_CHUNK_WORK`. Ignored on CUDA.
        thread_work: work of one kernel thread in :data:`MIN_CHUNK_WORK`'s units (e.g. the vertices one
            thread sweeps, or ~50 for a 3x3 SVD); only sizes the chunks, never changes the result.
    """
    dims = (int(dim),) if isinstance(dim, int) else tuple(int(d) for d in dim)
    inputs, outputs = list(inputs), list(outputs)
    at = [k for k, a in enumerate(inputs) if a is START]
    at_stop = [k for k, a in enumerate(inputs) if a is STOP]
    at_grain = [k for k, a in enumerate(inputs) if a is GRAIN]
    if at_grain and not (at and at_stop):
        # Without both bounds a kernel thread cannot tell which of its grain's items exist.
        raise ValueError(f"{getattr(kernel, 'key', kernel)}: a launch that passes GRAIN needs START and STOP too")
    if device is None:
        device = next((a.device for a in inputs + outputs if isinstance(a, wp.array)), None)
    device = wp.get_device(device)
    if dims[0] == 0:
        return
    total = 1
    for d in dims:
        total *= d
    parts = 1
    if not device.is_cuda and at and threads > 1:
        parts = max(1, min(int(threads), dims[0], total * int(thread_work) // MIN_CHUNK_WORK))

    grain = 1 if device.is_cuda or not at_grain else CPU_GRAIN

    def prepare(start: int, stop: int, slot: int = 0):
        args = list(inputs)
        for k in at:
            args[k] = start
        for k in at_stop:
            args[k] = stop
        for k in at_grain:
            args[k] = grain
        return _prepare(kernel, (-(-(stop - start) // grain), *dims[1:]), args, outputs, device, stream, slot)

    if parts == 1:
        prepare(0, dims[0]).launch(stream)
        return
    ranges = chunks(dims[0], parts)
    key = _signature(kernel, inputs + outputs)
    # Warp builds and loads a module at its first launch: that one runs its chunks in turn, as does a
    # launch made while another thread's launch holds the workers.
    if key not in _warm or not _workers_lock.acquire(blocking=False):
        for k, r in enumerate(ranges):
            prepare(*r, slot=k).launch(stream)
        _warm.add(key)
        return
    try:
        quiet_openmp(int(threads))
        cmds = [prepare(*r, slot=k) for k, r in enumerate(ranges)]
        workers = _workers_for(len(cmds) - 1)
        for worker, cmd in zip(workers, cmds[1:]):
            worker.start(lambda cmd=cmd: cmd.launch(stream))
        try:
            cmds[0].launch(stream)
        finally:
            for worker in workers:
                worker.wait()
    finally:
        _workers_lock.release()
