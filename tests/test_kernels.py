"""The kernel modules themselves: they build for CUDA without a GPU, and chunked CPU launches are exact."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from warpshape import warp_runtime as _warp

KERNEL_MODULES = ("spiral", "sparse", "arap", "cg", "closest")


@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_module_builds_for_cuda(name, tmp_path):
    """Every kernel module compiles to CUDA code with NVRTC (here, no GPU needed): a CUDA code-generation
    error fails here, not on a user's GPU. Generic kernels need declared overloads for this."""
    wp = pytest.importorskip("warp")
    _warp.init()
    module = importlib.import_module(f"warpshape.kernels.{name}")
    wp.compile_aot_module(module, arch=[80, 90], module_dir=tmp_path, use_ptx=False)
    cubins = sorted(tmp_path.rglob("*.cubin"))  # what it wrote (older Warp returns no paths)
    assert [p.suffixes[-2] for p in cubins] == [".sm80", ".sm90"], cubins
    assert all(p.stat().st_size > 0 for p in cubins)


def test_chunks_cover_the_range_evenly():
    from warpshape.kernels.launch import chunks

    for n, parts in [(10, 3), (1, 4), (7, 7), (5, 1), (3, 8)]:
        r = chunks(n, parts)
        assert r[0][0] == 0 and r[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(r, r[1:]))
        sizes = [b - a for a, b in r]
        assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1 and len(r) == min(parts, n)


@pytest.mark.parametrize("batch", [1, 3, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_chunked_gather_and_spmm_are_bitwise_the_same(batch, dtype, monkeypatch, sphere):
    """Any thread count, including more threads than meshes and B not divisible by it, and any number
    of items per kernel thread (the grain; 7 leaves a remainder in every chunk) give the bits of one
    thread (no kernel here reduces across its leading dimension)."""
    from warpshape.kernels import launch as L
    from warpshape.ops import spiral_gather, spiral_index
    from warpshape.spirals import build_spirals

    monkeypatch.setattr(L, "MIN_CHUNK_WORK", 1)  # split even these small launches
    v, f = sphere
    index = spiral_index(build_spirals(f, len(v), 9), dtype)
    x = torch.randn(batch, len(v), 8, dtype=dtype, requires_grad=True)
    results = []
    threads = torch.get_num_threads()
    try:
        for grain in (1, 7, L.CPU_GRAIN):
            monkeypatch.setattr(L, "CPU_GRAIN", grain)
            for n in (1, 2, 3, 8):
                torch.set_num_threads(n)
                y = spiral_gather(x, index)
                (g,) = torch.autograd.grad(y, x, torch.arange(y.numel(), dtype=dtype).reshape(y.shape).sin())
                results.append((y.detach(), g))
    finally:
        torch.set_num_threads(threads)
    for y, g in results[1:]:
        assert torch.equal(y, results[0][0]) and torch.equal(g, results[0][1])


def test_launch_without_start_argument_runs_once(monkeypatch):
    """A kernel with no ``start`` input is never split (it could not know its chunk)."""
    import warp as wp

    from warpshape.kernels import launch as L

    _warp.init()
    calls = []
    real = L._prepare
    monkeypatch.setattr(L, "_prepare", lambda kernel, dims, *a: (calls.append(dims), real(kernel, dims, *a))[1])
    monkeypatch.setattr(L, "MIN_CHUNK_WORK", 1)
    @wp.kernel
    def fill(out: wp.array(dtype=wp.float32)):
        out[wp.tid()] = 1.0

    out = wp.zeros(100, dtype=wp.float32)
    L.launch(fill, 100, [], [out], threads=4)
    assert calls == [(100,)] and np.all(out.numpy() == 1.0)


def test_a_grain_needs_both_bounds_of_its_chunk():
    from warpshape.kernels import launch as L
    from warpshape.kernels.sparse import csr_spmm

    with pytest.raises(ValueError, match="GRAIN needs START and STOP"):
        L.launch(csr_spmm, 10, [L.START, 10, L.GRAIN], [], device="cpu", threads=2)


def test_recorded_launches_take_the_new_arguments():
    """From the second call on a launch is replayed with its arguments swapped in: it must see the new
    arrays, scalars and sizes, never the recorded ones."""
    import warp as wp

    from warpshape.kernels import launch as L

    _warp.init()

    @wp.kernel
    def scaled(start: int, x: wp.array(dtype=wp.float32), a: float, out: wp.array(dtype=wp.float32)):
        i = wp.tid() + start
        out[i] = a * x[i]

    for n, a in ((10, 2.0), (37, -1.5), (5, 0.25)):
        x = wp.array(np.arange(n, dtype=np.float32), dtype=wp.float32)
        out = wp.zeros(n, dtype=wp.float32)
        L.launch(scaled, n, [L.START, x, a], [out])
        np.testing.assert_array_equal(out.numpy(), a * np.arange(n, dtype=np.float32))
    # Only what changed is packed again: the same arrays with new contents, the same number, an array
    # swapped back in, and arrays freed and allocated anew (perhaps at the same address) are all seen.
    x, y = (wp.array(np.arange(6, dtype=np.float32) + k, dtype=wp.float32) for k in (0, 100))
    out, other = wp.zeros(6, dtype=wp.float32), wp.zeros(6, dtype=wp.float32)
    for src, dst, a, base in ((x, out, 3.0, 0), (x, out, 3.0, 0), (y, out, 3.0, 100), (x, other, 3.0, 0),
                              (x, other, -1.0, 0)):
        L.launch(scaled, 6, [L.START, src, a], [dst])
        np.testing.assert_array_equal(dst.numpy(), a * (np.arange(6, dtype=np.float32) + base))
    x.assign(np.full(6, 7.0, dtype=np.float32))
    L.launch(scaled, 6, [L.START, x, 2.0], [out])
    np.testing.assert_array_equal(out.numpy(), np.full(6, 14.0, dtype=np.float32))
    for k in range(5):
        del x, out
        x = wp.array(np.full(6, float(k), dtype=np.float32), dtype=wp.float32)
        out = wp.zeros(6, dtype=wp.float32)
        L.launch(scaled, 6, [L.START, x, 2.0], [out])
        np.testing.assert_array_equal(out.numpy(), np.full(6, 2.0 * k, dtype=np.float32))



def test_a_forked_child_can_still_launch(monkeypatch):
    """The launch pool's threads do not survive a fork: the child makes its own instead of waiting on
    threads that do not exist. (The child launches Warp kernels only: torch's own OpenMP pool is not
    fork-safe either, which is why DataLoader workers run torch on one thread.)"""
    import os
    import time

    from warpshape.kernels import launch as L
    from warpshape.kernels import sparse as ks
    from warpshape.ops import CSR, _feature_view

    _warp.init()
    monkeypatch.setattr(L, "MIN_CHUNK_WORK", 1)
    a = CSR.from_coo(np.arange(64), 63 - np.arange(64), np.ones(64), (64, 64))
    x, out = torch.randn(4, 64, 4), torch.empty(4, 64, 4)
    args = [_warp.to_warp(a.indptr), _warp.to_warp(a.indices), _warp.to_warp(a.values),
            _feature_view(x, 4), _feature_view(out, 4), 4, 64, 1]
    ks.spmm(*args, threads=2)  # first launch: builds the module
    ks.spmm(*args, threads=2)  # second: the parent's pool threads run a chunk
    expected = out.clone()
    pid = os.fork()
    if pid == 0:  # the child: exit 0 if the product is right, 1 if not; a hang is caught below
        out.zero_()
        ks.spmm(*args, threads=2)
        os._exit(0 if torch.equal(out, expected) else 1)
    deadline = time.time() + 20
    while time.time() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("the forked child hung in a threaded launch")
    assert os.waitstatus_to_exitcode(status) == 0


def test_per_call_matrices_are_not_kept_as_static_views():
    """Only module buffers get cached Warp views: a CSR made per call (a transpose built on the fly) must
    not fill the cache with tensors it keeps alive."""
    from warpshape import warp_runtime as W
    from warpshape.ops import CSR, sparse_matmul

    a = CSR.from_coo(np.arange(50), (np.arange(50) * 7) % 50, np.ones(50), (50, 50))
    x = torch.randn(2, 50, 4, requires_grad=True)
    sparse_matmul(x, a).sum().backward()
    before = len(W._STATIC)
    for _ in range(20):
        sparse_matmul(x, a).sum().backward()  # a_t omitted: a new transpose every call
    assert len(W._STATIC) == before


@pytest.mark.parametrize("first", ["torch", "warpshape"])
def test_importing_warpshape_leaves_the_environment_alone(first):
    """warpshape changes no environment variable of the process, imported before torch or after, nor
    when it launches (the OpenMP settings it once wrote are now handled at the first threaded launch)."""
    assert _openmp_probe(first)["environ_changes"] == []


# Run in a fresh process, torch or warpshape imported first: the idle OpenMP teams the threaded launches
# start (kernels/launch.py), before any launch and after a few split ones, and the environment variables
# that changed from the start, as JSON. libgomp shortens its
# idle workers' spin to 100 turns while it manages more threads than the process has CPUs, so what makes
# torch's workers sleep is a team on torch's libgomp that brings the count above the CPUs. What that is
# worth in CPU time and speed is measured by benchmarks/bench_import_order.py (its column ``spin``).
_OPENMP_PROBE = """
import json, os, sys
before = dict(os.environ)
first = sys.argv[1]
if first == "torch":
    import torch
    import warpshape
else:
    import warpshape
    import torch
import warpshape.ops, warpshape.arap, warpshape.model, warpshape.train.trainer
torch.set_num_threads(2)
from warpshape.kernels import launch as L
from warpshape.ops import spiral_gather

x = torch.randn(1 << 20)
x.add_(1)  # torch's workers exist before the first launch, as in a training step
# Warp's start and a first (unsplit) launch, which builds the module: nothing but the result printed
print(spiral_gather(torch.ones(1, 2, 1), torch.tensor([[0, 1], [1, 2]])).sum().item(), flush=True)
sys.stderr.write("-- the split launches --\\n")
sys.stderr.flush()
teams_before = list(L._openmp_teams)
tasks_before = set(os.listdir("/proc/self/task"))
L.MIN_CHUNK_WORK = 1
x = torch.randn(4, 3000, 8)
table = torch.randint(0, 3000, (3000, 9))
for _ in range(3):
    spiral_gather(x, table)  # the first launch builds the module; the later ones are split
print(json.dumps({
    "teams_before": len(teams_before),
    "teams": [[runtime, size, thread.is_alive()] for runtime, size, thread in L._openmp_teams],
    "extra": L._openmp_extra,
    "new_tasks": len(set(os.listdir("/proc/self/task")) - tasks_before),
    "runtimes": L.openmp_runtimes(),
    "torch_lib": os.path.dirname(torch.__file__),
    "cpus": L._available_cpus(),
    "threads": torch.get_num_threads(),
    "environ_changes": sorted(set(os.environ.items()) ^ set(before.items())),
}))
"""
_OPENMP_PROBES: dict = {}  # one fresh process per import order and environment serves every test of it


def _openmp_probe(first, **env_extra):
    import json
    import os
    import subprocess
    import sys

    key = (first, tuple(sorted(env_extra.items())))
    if key not in _OPENMP_PROBES:
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")}
        env.update(env_extra)
        out = subprocess.run([sys.executable, "-c", _OPENMP_PROBE, first], env=env, capture_output=True, text=True,
                             timeout=300)
        assert out.returncode == 0, out.stderr
        *printed, result = out.stdout.strip().splitlines()
        _OPENMP_PROBES[key] = {**json.loads(result), "printed_at_start": printed,
                               "stderr_at_start": out.stderr.partition("-- the split launches --\n")[0]}
    return _OPENMP_PROBES[key]


@pytest.mark.parametrize("first", ["torch", "warpshape"])
def test_torchs_idle_openmp_threads_stop_spinning_whatever_the_import_order(first):
    """torch's OpenMP workers (GNU OpenMP) spin for milliseconds after every op, on the cores a threaded
    Warp launch needs; from the first such launch on, a sleeping team on torch's own libgomp makes it
    manage more threads than there are CPUs, so its workers sleep at once, whichever of torch and
    warpshape was imported first, without any environment variable (kernels/launch.py)."""
    import os

    from warpshape.kernels.launch import _available_cpus

    if _available_cpus() < 2:
        pytest.skip("one CPU: torch has no OpenMP workers to spin")
    got = _openmp_probe(first)
    gomp = [r for r in got["runtimes"] if os.path.basename(r).startswith("libgomp")]
    if not gomp:
        pytest.skip(f"torch's OpenMP runtime is not GNU OpenMP here: {got['runtimes']}")
    assert got["teams_before"] == 0  # nothing happens at import or an unsplit launch, only at a split one
    torch_gomp = [r for r in gomp if r.startswith(got["torch_lib"])] or gomp
    assert {runtime for runtime, _, _ in got["teams"]} == set(gomp), got
    assert set(torch_gomp) <= {runtime for runtime, _, _ in got["teams"]}
    assert all(alive for _, _, alive in got["teams"]), "an idle team's thread ended: its workers are gone"
    # the main thread, torch's threads - 1 workers and the idle workers: more than the CPUs
    assert 1 + (got["threads"] - 1) + got["extra"] > got["cpus"], got
    assert all(size == got["extra"] + 1 for _, size, _ in got["teams"]), got  # one new sleeper per missing one
    # the team's holder thread and its size - 1 OpenMP workers exist (besides the launch's own workers)
    assert got["new_tasks"] >= got["teams"][0][1], got


@pytest.mark.parametrize("first", ["torch", "warpshape"])
def test_warp_starts_quietly(first):
    """Importing warpshape, starting Warp and building a kernel module at the first launch print nothing
    (no banner, no module-load lines, no warning): a command's output is its own."""
    got = _openmp_probe(first)
    assert got["printed_at_start"] == ["3.0"]
    assert got["stderr_at_start"] == ""


def test_a_wait_policy_the_user_chose_is_kept():
    """With OMP_WAIT_POLICY (or GOMP_SPINCOUNT, KMP_BLOCKTIME) in the environment, the launches leave the
    OpenMP runtime as the user set it: no idle team is started."""
    got = _openmp_probe("torch", GOMP_SPINCOUNT="10000")
    assert got["teams"] == [] and got["extra"] == 0, got


def test_an_openmp_runtime_that_cannot_be_quietened_is_named_once(monkeypatch):
    """LLVM's and Intel's OpenMP runtimes read their spin time only at start: one warning says which
    variable to set, the first time a launch is split, and never again."""
    import warnings

    from warpshape.kernels import launch as L

    for var in L.WAIT_POLICY_VARIABLES:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(L, "openmp_runtimes", lambda: ["/opt/lib/libiomp5.so"])
    monkeypatch.setattr(L, "_openmp_ok_from", float("inf"))
    monkeypatch.setattr(L, "_openmp_warned", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        L.quiet_openmp(2)
        monkeypatch.setattr(L, "_openmp_ok_from", float("inf"))  # as if a smaller launch came later
        L.quiet_openmp(1)
    assert len(caught) == 1 and "libiomp5.so" in str(caught[0].message)
    assert "KMP_BLOCKTIME=0" in str(caught[0].message)
