"""The Warp ops as torch.library custom ops: torch's own checks, torch.compile and torch.export of a whole model.

``torch.compile(..., fullgraph=True)`` raises at the first graph break, so a compiled forward and
backward that runs at all ran as one graph; the values are compared with eager execution. The model-wide
tests use the ``aot_eager`` backend (the same tracing, fake kernels and autograd as inductor, without
generating code); one small stack of layers goes through inductor itself, which on the CPU compiles C++.
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import scipy.sparse as sp
import torch
import trimesh

from warpshape.model import ModelConfig, ShapePoseAutoencoder
from warpshape.layers import SpiralConv
from warpshape.ops import CSR, _sparse_matmul_op, _spiral_gather_op, spiral_index
from warpshape.spirals import build_spirals

TINY = ModelConfig(shape_dim=3, pose_dim=5, shape_channels=(4, 8), pose_channels=(8, 8), decoder_channels=(8, 8),
                   factors=(4, 4), hops=(1, 1), dilation=(1, 1))


@pytest.fixture(scope="module")
def mesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _batch(v, n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.as_tensor(v, dtype=torch.float32)[None]
    return base * (1 + 0.2 * torch.rand(n, 1, 3, generator=g)) + 0.01 * torch.randn(n, len(v), 3, generator=g)


# torch's own checks of a custom op, but AOT dispatch, which the compiled models below go through.
OPCHECKS = ("test_schema", "test_autograd_registration", "test_faketensor")


def test_the_custom_ops_pass_torchs_operator_checks():
    """``torch.library.opcheck``: schema, fake (meta) kernel against the real one and autograd
    registration, for both ops, on a table with padding and a matrix with an empty row."""
    m = trimesh.creation.icosphere(subdivisions=1)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    index = spiral_index(build_spirals(f, len(v), 7), torch.float64)
    inv, gat = index.inverse, index.gather
    x = torch.randn(2, len(v), 3, dtype=torch.float64, requires_grad=True)
    torch.library.opcheck(_spiral_gather_op, (x, index.spirals, inv.indptr, inv.indices, inv.values, gat.indptr,
                                              gat.indices, gat.values, False), test_utils=OPCHECKS)
    m = sp.random(30, 20, density=0.15, random_state=0, format="lil")
    m[3, :] = 0
    a = CSR.from_scipy(m.tocsr(), torch.float64)
    at = a.transpose()
    y = torch.randn(3, 20, 4, dtype=torch.float64, requires_grad=True)
    torch.library.opcheck(_sparse_matmul_op, (y, a.indptr, a.indices, a.values, at.indptr, at.indices, at.values,
                                              20, False), test_utils=OPCHECKS)


def test_a_compiled_model_runs_as_one_graph_with_eager_values(mesh):
    """The whole autoencoder (spiral gathers, gather-sum products, pooling) under
    ``torch.compile(fullgraph=True)``: forward and backward give eager's values and gradients."""
    v, f = mesh
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(v, f, TINY)
    x = _batch(v)
    forms = {conv.form for conv in model.modules() if isinstance(conv, SpiralConv)}
    assert forms == {"gather", "gather-sum"}  # both forms are on the path
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    grads = []
    for run in (model, compiled):
        model.zero_grad(set_to_none=True)
        y = run(x)
        (y.square().mean() + y.abs().mean()).backward()
        grads.append((y.detach(), [p.grad.clone() for p in model.parameters()]))
    (y0, g0), (y1, g1) = grads
    torch.testing.assert_close(y1, y0, rtol=1e-5, atol=1e-6)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_a_model_exports_with_the_warp_ops_in_its_graph(mesh):
    """``torch.export`` captures the autoencoder with the Warp ops as nodes of its graph (custom ops, not
    a Python fallback), and the exported program computes what the model does."""
    v, f = mesh
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(v, f, TINY)
    x = _batch(v)
    program = torch.export.export(model, (x,))
    ops = {str(n.target) for n in program.graph.nodes if n.op == "call_function"}
    assert {"warpshape.spiral_gather.default", "warpshape.sparse_matmul.default"} <= ops
    with torch.no_grad():
        torch.testing.assert_close(program.module()(x), model(x), rtol=1e-6, atol=1e-7)


def test_the_trainer_compiles_its_losses(tmp_path, monkeypatch):
    """``Trainer(compile=True)`` (``warpshape-train --compile``) runs the losses compiled as one graph:
    a training step gives the eager step's losses and weights, to float rounding."""
    from warpshape.datasets import load
    from warpshape.train.trainer import TrainConfig, Trainer

    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda model, **kw: real(model, **{**kw, "backend": "aot_eager"}))
    # The tiny set of tests/test_train.py (its cache is shared within a test run).
    train = load("smal", split="train", quiet=True, num_shapes=6, num_poses=4, vertices=500, test_fraction=0.34)
    results = []
    for compile in (False, True):
        torch.manual_seed(0)
        model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, TINY)
        t = Trainer(model, train, None, TrainConfig(epochs=1, batch_size=4), tmp_path / str(compile), device="cpu",
                    quiet=True, compile=compile)
        gen = torch.Generator().manual_seed(0)
        timings = dict.fromkeys(("data", "forward", "arap", "backward", "optimizer"), 0.0)
        batch = t.sampler.triplets(0)[:4]
        losses = [t.step(batch, gen, timings)["loss"] for _ in range(2)]
        results.append((losses, [p.detach().clone() for p in model.parameters()]))
    (l0, w0), (l1, w1) = results
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    for a, b in zip(w1, w0):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_compile_is_refused_without_a_cpp_compiler(monkeypatch, capsys, tmp_path):
    """On the CPU, inductor compiles C++: without a compiler, ``--compile`` is one line and exit code 2,
    before any data is made."""
    from warpshape.cli.train import main

    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(SystemExit) as exc:
        main(["--compile", "--device", "cpu", "--out", str(tmp_path / "run")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--compile" in err and "C++ compiler" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def _cpp_compiler_available() -> bool:
    return bool(os.environ.get("CXX") and shutil.which(os.environ["CXX"])) or any(
        shutil.which(c) for c in ("g++", "c++", "clang++"))


@pytest.mark.skipif(not _cpp_compiler_available(), reason="inductor's CPU backend needs a C++ compiler "
                    "(g++, clang++ or $CXX); none is on PATH")
def test_inductor_compiles_around_the_warp_ops(mesh):
    """Inductor itself (generated C++) around both custom ops: a gather-form and a gather-sum-form
    spiral convolution with an activation between, forward and backward, as eager."""
    v, f = mesh
    spirals = build_spirals(f, len(v), 7)
    torch.manual_seed(0)
    layers = torch.nn.Sequential(SpiralConv(3, 8, spirals, form="gather"), torch.nn.LeakyReLU(0.02),
                                 SpiralConv(8, 4, spirals, form="gather-sum"))
    x = _batch(v).requires_grad_(True)
    compiled = torch.compile(layers, fullgraph=True)
    outs = []
    for run in (layers, compiled):
        x.grad = None
        y = run(x)
        y.sin().sum().backward()
        outs.append((y.detach(), x.grad.clone()))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(outs[1][1], outs[0][1], rtol=1e-5, atol=1e-6)
