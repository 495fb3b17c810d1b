"""warpshape.model: architecture, adaptive levels, normalisation, Warp vs torch kernels."""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from warpshape.model import ModelConfig, ShapePoseAutoencoder
from warpshape.layers import SpiralConv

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


def test_encoders_compute_only_the_vertices_their_selection_keeps(mesh):
    v, f = mesh
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(v, f, SMALL).double()
    x = torch.as_tensor(v)[None].repeat(2, 1, 1) * torch.tensor([1.0, 0.8])[:, None, None]
    for enc in (model.shape_encoder, model.pose_encoder):
        assert all(enc.fused)
        for conv, down in zip(enc.convs, enc.downs):
            assert conv.num_rows == down.shape[0] and conv.num_vertices == down.shape[1]
        # The release's order, every vertex convolved and then D applied, gives the same code.
        h = model._normalized(x)
        for conv, down in zip(enc.convs, enc.downs):
            whole = SpiralConv(conv.in_channels, conv.out_channels, conv.spirals).double()
            whole.load_state_dict(conv.state_dict())
            h = down(enc.act(whole(h)))
        torch.testing.assert_close(enc(model._normalized(x)), enc.head(h.reshape(2, -1)), rtol=1e-12, atol=1e-12)


def test_an_encoder_applies_a_down_sampling_that_is_not_a_selection(mesh):
    from warpshape.hierarchy import build_hierarchy
    from warpshape.model import SpiralEncoder
    from warpshape.layers import Pool
    from warpshape.spirals import build_spirals

    v, f = mesh
    levels = build_hierarchy(v, f, factors=(4,))
    spirals = [build_spirals(f, len(v), 9)]
    # U^T sums several fine vertices into each coarse one: a real down-sampling, not a selection.
    downs = [Pool(levels[1].up.T.tocsr())]
    torch.manual_seed(0)
    enc = SpiralEncoder(spirals, downs, levels[1].num_vertices, (4,), 5, "warp").double()
    assert enc.fused == (False,) and enc.convs[0].num_rows == len(v)
    x = torch.randn(2, len(v), 3, dtype=torch.float64)
    h = torch.from_numpy(np.stack([levels[1].up.T @ y for y in enc.act(enc.convs[0](x)).detach().numpy()]))
    torch.testing.assert_close(enc(x), enc.head(h.reshape(2, -1)), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="down-sampling reads"):
        SpiralEncoder(spirals, [Pool(levels[1].up)], len(v), (4,), 5, "warp")


def test_config_validation():
    with pytest.raises(ValueError, match="kernels"):
        ModelConfig(kernels="cuda")
    with pytest.raises(ValueError, match="one entry per level"):
        ModelConfig(factors=(4, 4, 4, 4, 4))


def test_levels_are_fitted_to_the_template():
    from warpshape.hierarchy import level_sizes

    def sizes(n, **kw):
        return level_sizes(n, ModelConfig(**kw).fitted_to(n).factors)

    assert sizes(2500) == [2500, 625, 157, 40, 10]  # the release's four levels while the coarsest has 8+
    assert sizes(2500, min_coarse_vertices=100) == [2500, 625, 157]
    # 1229 -> 308 -> 77: the 100-vertex rule alone would leave one level; min_levels keeps two.
    assert sizes(1229, min_coarse_vertices=100) == [1229, 308]
    assert sizes(1229, min_coarse_vertices=100, min_levels=2) == [1229, 308, 77]
    assert sizes(40, min_coarse_vertices=100, min_levels=2) == [40, 10]  # 40 -> 10 -> 3: under 8, dropped
    c = ModelConfig(min_coarse_vertices=100, min_levels=2).fitted_to(1229)
    assert c.hops == (2, 2) and c.decoder_channels == (32, 16) and c.shape_channels == (4, 8)
    with pytest.raises(ValueError, match="min_levels"):
        ModelConfig(min_levels=0)


def test_float64_input_is_cast_to_the_model_dtype(mesh):
    v, f = mesh
    model = ShapePoseAutoencoder(v, f, SMALL)
    x = torch.as_tensor(v)[None]  # float64, as NumPy data comes
    beta, theta = model.encode(x)
    assert beta.dtype == theta.dtype == torch.float32
    b32, t32 = model.encode(x.float())
    torch.testing.assert_close(beta, b32, rtol=0, atol=0)
    y = model.decode(beta.double(), theta.double())
    assert y.dtype == torch.float32
    torch.testing.assert_close(y, model(x.float()), rtol=0, atol=0)
    with pytest.raises(ValueError, match="decode: expected beta"):
        model.decode(beta[:, :-1], theta)


def test_one_rule_for_the_code_sizes():
    from types import SimpleNamespace

    from warpshape.model import default_code_sizes

    assert default_code_sizes(SimpleNamespace(expressions=np.zeros(3, int))) == (4, 4)  # faces, COMA folders
    assert default_code_sizes(SimpleNamespace(expressions=None)) == (16, 112)


def test_a_model_made_under_inference_mode_runs(sphere):
    """Inference tensors have no version counter; the cast cache of the pooling values must cope."""
    v, f = sphere
    with torch.inference_mode():
        model = ShapePoseAutoencoder(v, f)
        y = model(torch.as_tensor(v, dtype=torch.float32)[None])
    assert y.shape == (1, len(v), 3) and torch.isfinite(y).all()
