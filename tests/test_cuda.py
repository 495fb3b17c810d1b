"""The same checks on CUDA, where a GPU is present (skipped elsewhere; ``benchmarks/gpu_check.sh`` runs them).

On CUDA every op is one launch on torch's stream; these tests compare it with the CPU path and with the
independent references, at the tolerances the CPU tests use.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
]


@pytest.fixture(scope="module")
def mesh():
    from warpshape.synthetic import closed_mesh

    return closed_mesh(1200)


@pytest.mark.parametrize("some_rows", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("channels", [3, 8, 16])
def test_spiral_gather_and_its_gradient_match_the_cpu(mesh, dtype, channels, some_rows):
    from warpshape.ops import spiral_gather, spiral_index
    from warpshape.spirals import build_spirals

    v, f = mesh
    table = build_spirals(f, len(v), 9)
    if some_rows:  # the spirals of a quarter of the vertices, as an encoder level gathers them
        table = table[torch.randperm(len(v), generator=torch.Generator().manual_seed(0))[: len(v) // 4]]
    index = spiral_index(table, dtype, num_vertices=len(v))
    x = torch.randn(4, len(v), channels, dtype=dtype, requires_grad=True)
    xc = x.detach().cuda().requires_grad_(True)
    y, yc = spiral_gather(x, index), spiral_gather(xc, index.to("cuda"))
    assert torch.equal(y, yc.cpu())
    g = torch.randn_like(y)
    (gx,) = torch.autograd.grad(y, x, g)
    (gxc,) = torch.autograd.grad(yc, xc, g.cuda())
    torch.testing.assert_close(gx, gxc.cpu())


@pytest.mark.parametrize("kernels", ["warp", "torch"])
def test_model_forward_and_backward_match_the_cpu(mesh, kernels):
    from warpshape.model import ModelConfig, ShapePoseAutoencoder

    v, f = mesh
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(v, f, ModelConfig(kernels=kernels)).double()
    x = torch.as_tensor(v)[None].repeat(2, 1, 1) + 0.01 * torch.randn(2, len(v), 3, dtype=torch.float64)
    out = model.decode(*model.encode(x))
    out.square().mean().backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    model.cuda()
    out_c = model.decode(*model.encode(x.cuda()))
    out_c.square().mean().backward()
    torch.testing.assert_close(out, out_c.cpu(), rtol=1e-9, atol=1e-9)
    for g, p in zip(grads, model.parameters()):
        torch.testing.assert_close(g, p.grad.cpu(), rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_arap_matches_the_reference(mesh, dtype, backend):
    from warpshape.arap import arap
    from warpshape.synthetic import deformed_batch, random_anchors

    v, f = mesh
    rest, guess = deformed_batch(v, 5, dtype=dtype)
    anchors = random_anchors(5, len(v))
    ref = arap(rest, guess, f, anchors, backend="numpy")
    out = arap(rest.cuda(), guess.cuda(), f, anchors.cuda(), backend=backend)
    assert out.device.type == "cuda" and out.arap_stats.converged
    size = float((rest[0].max(0).values - rest[0].min(0).values).norm())
    assert float((out.cpu().double() - ref.double()).abs().max()) < (2e-5 if dtype == torch.float32 else 1e-4) * size
    idx = anchors.cuda()[..., None].expand(-1, -1, 3)
    assert torch.equal(torch.gather(out, 1, idx), torch.gather(guess.cuda(), 1, idx))


def test_a_training_step_runs_on_cuda(tmp_path, mesh):
    from warpshape.model import ShapePoseAutoencoder
    from warpshape.synthetic import synthetic_dataset
    from warpshape.train.trainer import TrainConfig, Trainer

    v, f = mesh
    data = synthetic_dataset(v, f, 4, 3)
    model = ShapePoseAutoencoder(data.vertices.mean(0), data.faces)
    trainer = Trainer(model, data, None, TrainConfig(epochs=1, batch_size=4), tmp_path, device="cuda", quiet=True)
    idx = trainer.sampler.triplets(0)[:4]
    timings = dict.fromkeys(("data", "forward", "arap", "backward", "optimizer"), 0.0)
    losses = trainer.step(idx, torch.Generator(device="cuda").manual_seed(0), timings)
    assert all(np.isfinite(x) for x in losses.values())


def test_closest_points_and_a_registration_match_the_cpu(mesh):
    """The BVH queries on CUDA answer as on the CPU, and a registration runs there with the same outcome
    (the fit's float32 reductions differ in the last bits, so the results agree to a fraction of a mm)."""
    from warpshape.model import ModelConfig, ShapePoseAutoencoder
    from warpshape.register import RegisterConfig, register
    from warpshape.surface import SurfaceBVH, surface_points
    from warpshape.synthetic import remeshed

    v, f = mesh
    x = torch.as_tensor(v, dtype=torch.float32)
    q = torch.randn(2, 500, 3, generator=torch.Generator().manual_seed(0))
    cpu, gpu = SurfaceBVH(x, f), SurfaceBVH(x.cuda(), f)
    pc = surface_points(cpu.points.expand(2, -1, -1), cpu.faces, *cpu.closest(q))
    pg = surface_points(gpu.points.expand(2, -1, -1), gpu.faces, *gpu.closest(q.cuda()))
    torch.testing.assert_close(pc, pg.cpu(), atol=1e-5, rtol=0)
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(v, f, ModelConfig(shape_dim=4, pose_dim=8)).eval()
    rv, rf = remeshed(v, f, seed=0)
    config = RegisterConfig(fit_iterations=20, refine_iterations=3)
    a = register(model, rv, rf, config=config)
    b = register(model.cuda(), rv, rf, config=config)
    assert np.linalg.norm(a.vertices - b.vertices, axis=1).mean() < 1e-3 * np.ptp(v)
