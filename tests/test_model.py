"""warpshape.model: architecture, adaptive levels, normalisation, Warp vs torch kernels."""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from warpshape.model import ModelConfig, ShapePoseAutoencoder

SMALL = ModelConfig(shape_dim=3, pose_dim=5, shape_channels=(4, 8, 8, 8), pose_channels=(8, 8, 16, 16),
                    decoder_channels=(16, 16, 8, 8))


@pytest.fixture(scope="module")
def mesh():
    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_shapes_and_levels(mesh):
    v, f = mesh
    model = ShapePoseAutoencoder(v, f, SMALL)
    # 642 vertices cannot give four levels of factor 4 with >= 8 coarse vertices: one is dropped.
    assert [lv.num_vertices for lv in model.hierarchy] == [642, 161, 41, 11]
    assert model.config.factors == (4, 4, 4) and model.config.decoder_channels == (16, 8, 8)
    x = torch.as_tensor(v, dtype=torch.float32)[None].repeat(2, 1, 1)
    beta, theta = model.encode(x)
    assert beta.shape == (2, 3) and theta.shape == (2, 5)
    assert model.decode(beta, theta).shape == (2, 642, 3)
    # The encoders share no weights.
    shape_ids = {id(p) for p in model.shape_encoder.parameters()}
    assert not shape_ids & {id(p) for p in model.pose_encoder.parameters()}
    with pytest.raises(ValueError, match="decode"):
        model.decode(beta, theta[:1])


def test_normalisation_is_set_from_data_and_saved(mesh):
    v, f = mesh
    rng = np.random.default_rng(0)
    data = (v[None] * rng.uniform(0.5, 1.5, (6, 1, 1))).astype(np.float32)
    model = ShapePoseAutoencoder(v, f, SMALL)
    model.set_normalization(data)
    torch.testing.assert_close(model.data_mean, torch.as_tensor(data.mean(0)))
    assert np.isclose(model.data_std.item(), np.sqrt(((data - data.mean(0)) ** 2).mean()), rtol=1e-5)
    # The decoder's output is mapped back around the mean mesh.
    with torch.no_grad():
        for p in model.decoder.parameters():
            p.zero_()
        y = model.decode(torch.zeros(1, 3), torch.zeros(1, 5))
    torch.testing.assert_close(y[0], model.data_mean)
    assert {"data_mean", "data_std"} <= set(model.state_dict())
    off = ShapePoseAutoencoder(v, f, dataclasses.replace(SMALL, normalize=False))
    off.set_normalization(data)
    assert off.data_std.item() == 1 and off.data_mean.abs().max() == 0


def test_warp_and_torch_kernels_agree(mesh):
    v, f = mesh
    torch.manual_seed(0)
    a = ShapePoseAutoencoder(v, f, SMALL).double()
    b = ShapePoseAutoencoder(v, f, dataclasses.replace(SMALL, kernels="torch")).double()
    b.load_state_dict(a.state_dict())
    x = torch.as_tensor(v)[None].repeat(2, 1, 1) * torch.tensor([1.0, 0.8])[:, None, None]
    ya, yb = a(x), b(x)
    torch.testing.assert_close(ya, yb, rtol=1e-10, atol=1e-10)
    ga = torch.autograd.grad(ya.square().sum(), list(a.parameters()))
    gb = torch.autograd.grad(yb.square().sum(), list(b.parameters()))
    for p, q in zip(ga, gb):
        torch.testing.assert_close(p, q, rtol=1e-8, atol=1e-10)


def test_config_validation():
    with pytest.raises(ValueError, match="kernels"):
        ModelConfig(kernels="cuda")
    with pytest.raises(ValueError, match="one entry per level"):
        ModelConfig(factors=(4, 4, 4, 4, 4))
