"""The disentangling autoencoder: a shape encoder, a pose encoder and one decoder on a mesh hierarchy.

Architecture of the authors' release (see ``docs/method.md``): each encoder runs a spiral
convolution (LeakyReLU 0.02) on every level, then keeps the next level's vertices (``D``); a Linear layer
maps the coarsest features to the code. The decoder maps ``[beta, theta]`` with a Linear layer to the
coarsest level, then on each level up-samples (``U``) and convolves; the last convolution (to xyz) has
no activation. Encoders share no weights.

Vertices are ``(B, V, 3)`` in metres, centred per mesh; codes are ``beta (B, shape_dim)`` and
``theta (B, pose_dim)``. Inputs of another floating dtype (float64 NumPy data, say) are cast to the
model's dtype (float32 unless the model was converted), and results come in the model's dtype.

A saved model is checked before it is used: :func:`load_model` and
:meth:`ShapePoseAutoencoder.load_state_dict` refuse, with a ``ValueError`` naming the array, a hierarchy,
spiral table or pooling matrix that is out of range, malformed or inconsistent with the template, and
weights that are not finite.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .checks import check_csr, check_faces, check_index, check_vertices
from .hierarchy import Level, build_hierarchy, from_arrays, level_sizes, to_arrays
from .layers import Pool, SpiralConv, selected_rows
from .spirals import build_spirals, spiral_length

NEGATIVE_SLOPE = 0.02  # LeakyReLU slope of the release
MIN_COARSE_VERTICES = 8  # a coarsest level smaller than this drops a level (tiny templates)


@dataclass
class ModelConfig:
    """Hyper-parameters of :class:`ShapePoseAutoencoder` (defaults: the release's AMASS model).

    Attributes:
        shape_dim, pose_dim: code sizes (release: 16 + 112; COMA faces 4 + 4).
        shape_channels, pose_channels: encoder widths per level, finest first.
        decoder_channels: decoder widths per level, coarsest first; the last conv maps to 3.
        factors: down-sampling factor per level.
        hops: spiral rings per level (the spiral length follows the authors' mean + 2 std rule).
        dilation: spiral dilation per level.
        kernels: ``"warp"`` or ``"torch"`` (the reference ops).
        normalize: encoders see ``(x - mean) / std`` and the decoder's output is mapped back with
            ``mean + std * y``, with the per-vertex mean mesh and one global std of the training set
            (SpiralNet++'s practice; the losses stay in metres). Off: raw coordinates.
        min_coarse_vertices: levels are dropped (finest kept) while the coarsest would have fewer
            vertices than this. The release's SMPL model ends at 27 vertices; the default 8 keeps all
            four levels down to tiny templates (see the training presets and ``docs/learning_curves.md``).
        min_levels: ``min_coarse_vertices`` drops levels only down to this many; below it a level goes
            only if its coarsest would have fewer than :data:`MIN_COARSE_VERTICES` (a tiny template).
    """

    shape_dim: int = 16
    pose_dim: int = 112
    shape_channels: tuple[int, ...] = (4, 8, 16, 32)
    pose_channels: tuple[int, ...] = (12, 24, 48, 96)
    decoder_channels: tuple[int, ...] = (128, 64, 32, 16)
    factors: tuple[int, ...] = (4, 4, 4, 4)
    hops: tuple[int, ...] = (2, 2, 1, 1)
    dilation: tuple[int, ...] = (1, 1, 1, 1)
    kernels: str = "warp"
    normalize: bool = True
    min_coarse_vertices: int = MIN_COARSE_VERTICES
    min_levels: int = 1

    def __post_init__(self):
        for name in ("shape_channels", "pose_channels", "decoder_channels", "factors", "hops", "dilation"):
            setattr(self, name, tuple(int(x) for x in getattr(self, name)))
        n = len(self.factors)
        for name in ("shape_channels", "pose_channels", "decoder_channels", "hops", "dilation"):
            if len(getattr(self, name)) < n:
                raise ValueError(f"ModelConfig.{name} needs one entry per level ({n}), got {getattr(self, name)}")
        if self.kernels not in ("warp", "torch"):
            raise ValueError(f"ModelConfig.kernels must be 'warp' or 'torch', got {self.kernels!r}")
        if self.shape_dim < 1 or self.pose_dim < 1:
            raise ValueError("code sizes must be >= 1")
        if self.min_levels < 1 or self.min_coarse_vertices < 1:
            raise ValueError("ModelConfig.min_levels and .min_coarse_vertices must be >= 1")

    def fitted_to(self, num_vertices: int) -> "ModelConfig":
        """This config with as many levels as a template of ``num_vertices`` supports."""
        n = len(self.factors)
        floor = min(self.min_levels, n)

        def too_small(k: int) -> bool:
            limit = self.min_coarse_vertices if k > floor else min(self.min_coarse_vertices, MIN_COARSE_VERTICES)
            return level_sizes(num_vertices, self.factors[:k])[-1] < limit

        while n > 1 and too_small(n):
            n -= 1
        if n == len(self.factors):
            return self
        return dataclasses.replace(
            self,
            factors=self.factors[:n],
            hops=self.hops[:n],
            dilation=self.dilation[:n],
            shape_channels=self.shape_channels[:n],
            pose_channels=self.pose_channels[:n],
            decoder_channels=self.decoder_channels[-n:],
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def default_code_sizes(dataset) -> tuple[int, int]:
    """``(shape_dim, pose_dim)`` for a model of ``dataset``, the one rule every tool follows.

    Data with expression classes (``faces``, a COMA-layout folder) gets the paper's COMA model, 4 + 4;
    everything else the release's AMASS model, 16 + 112.
    """
    return (4, 4) if getattr(dataset, "expressions", None) is not None else (16, 112)


def training_bytes(config: ModelConfig, num_vertices: int) -> int:
    """Bytes that training a model of ``config`` on a ``num_vertices`` template holds for its three code
    layers (the encoders' Linear maps from the coarsest level to the codes and the decoder's back),
    counted without building it: float32 weights, their gradients and AdamW's two moments.

    These are the layers that grow with the code sizes and the vertex count; the convolutions (the
    widths times the spiral lengths, per level) are left out.
    """
    c = config.fitted_to(int(num_vertices))
    n = len(c.factors)
    coarse = level_sizes(int(num_vertices), c.factors)[-1]
    codes = c.shape_dim + c.pose_dim
    encoders = coarse * (c.shape_channels[n - 1] * c.shape_dim + c.pose_channels[n - 1] * c.pose_dim) + codes
    decoder = (codes + 1) * coarse * c.decoder_channels[-n]
    return 4 * 4 * (encoders + decoder)


def _act() -> nn.Module:
    return nn.LeakyReLU(NEGATIVE_SLOPE)


class SpiralEncoder(nn.Module):
    """Spiral convolutions with down-sampling, then a Linear map to a code: ``(B, V, 3) -> (B, dim)``.

    Where a level's down-sampling is a selection (the COMA hierarchy's ``D``), its convolution is
    computed at the kept vertices only (:class:`SpiralConv`'s ``rows``): the activation acts per entry,
    so ``act(conv(x))[keep]`` is ``D act(conv(x))`` without the three quarters of the level that ``D``
    drops. Other down-sampling matrices are applied as they are.
    """

    def __init__(self, spirals, downs, coarse_vertices: int, channels, dim: int, kernels: str):
        super().__init__()
        widths = (3,) + tuple(channels)
        keep = [selected_rows(down.matrix) for down in downs]
        for k, down in enumerate(downs):
            if down.shape[1] != len(spirals[k]):
                raise ValueError(f"level {k}: the down-sampling reads {down.shape[1]} vertices, the spirals have "
                                 f"{len(spirals[k])}")
        self.convs = nn.ModuleList(
            SpiralConv(widths[k], widths[k + 1], spirals[k], backend=kernels, rows=keep[k]) for k in range(len(downs))
        )
        # Saved with the weights and checked on load even where fused, but a fused level never reads its
        # D again: its kept vertices are fixed here (ShapePoseAutoencoder.load_state_dict refuses a D
        # that differs from the hierarchy's, so a loaded model cannot disagree with them).
        self.downs = nn.ModuleList(downs)
        self.fused = tuple(k is not None for k in keep)
        self.act = _act()
        self.head = nn.Linear(coarse_vertices * widths[-1], dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv, down, fused in zip(self.convs, self.downs, self.fused):
            x = self.act(conv(x))
            if not fused:
                x = down(x)
        return self.head(x.reshape(x.shape[0], -1))


class SpiralDecoder(nn.Module):
    """A Linear map to the coarsest level, then up-sampling and spiral convolutions: ``(B, dim) -> (B, V, 3)``."""

    def __init__(self, spirals, ups, coarse_vertices: int, channels, dim: int, kernels: str):
        super().__init__()
        widths = tuple(channels) + (3,)
        self.coarse_vertices = coarse_vertices
        self.head = nn.Linear(dim, coarse_vertices * widths[0])
        # ups[k] maps level k+1 to level k; the decoder walks from the coarsest level to level 0.
        n = len(ups)
        self.ups = nn.ModuleList(ups[::-1])
        self.convs = nn.ModuleList(
            SpiralConv(widths[i], widths[i + 1], spirals[n - 1 - i], backend=kernels) for i in range(n)
        )
        self.act = _act()

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.head(z).reshape(z.shape[0], self.coarse_vertices, -1)
        last = len(self.convs) - 1
        for i, (up, conv) in enumerate(zip(self.ups, self.convs)):
            x = conv(up(x))
            if i < last:
                x = self.act(x)
        return x


class ShapePoseAutoencoder(nn.Module):
    """Shape encoder ``f_beta``, pose encoder ``f_theta`` and decoder ``g`` on one template topology.

    Args:
        template_vertices: ``(V, 3)`` float rest mesh the hierarchy is built from (metres).
        faces: ``(F, 3)`` int triangles shared by every mesh.
        config: :class:`ModelConfig`; levels are dropped automatically for small templates.
        hierarchy: a prebuilt :func:`~warpshape.hierarchy.build_hierarchy` result (built if ``None``).
    """

    def __init__(self, template_vertices, faces, config: ModelConfig | None = None, hierarchy: list[Level] | None = None):
        super().__init__()
        v = np.asarray(template_vertices, dtype=np.float64)
        check_vertices(v, name="template_vertices")
        f = check_faces(faces, len(v))
        config = (config or ModelConfig()).fitted_to(len(v))
        for name in ("shape_dim", "pose_dim"):
            if getattr(config, name) > 3 * len(v):
                raise ValueError(f"{name} {getattr(config, name)} is larger than the {3 * len(v)} coordinates of the "
                                 f"{len(v)}-vertex meshes it encodes; a code cannot hold more than its input")
        self.config = config
        if hierarchy is None:
            hierarchy = build_hierarchy(v, f, config.factors)
        if (len(hierarchy) != len(config.factors) + 1 or hierarchy[0].num_vertices != len(v)
                or not np.array_equal(hierarchy[0].faces, f)):
            raise ValueError("hierarchy does not match the template and config")
        self.hierarchy = hierarchy
        n = len(config.factors)
        spirals = [
            build_spirals(
                lv.faces,
                lv.num_vertices,
                spiral_length(lv.faces, lv.num_vertices, config.hops[k]),
                config.dilation[k],
            )
            for k, lv in enumerate(hierarchy[:n])
        ]
        coarse = hierarchy[-1].num_vertices
        kernels = config.kernels

        def downs():
            return [Pool(hierarchy[k + 1].down, kernels) for k in range(n)]

        self.shape_encoder = SpiralEncoder(spirals, downs(), coarse, config.shape_channels[:n], config.shape_dim, kernels)
        self.pose_encoder = SpiralEncoder(spirals, downs(), coarse, config.pose_channels[:n], config.pose_dim, kernels)
        ups = [Pool(hierarchy[k + 1].up, kernels) for k in range(n)]
        self.decoder = SpiralDecoder(spirals, ups, coarse, config.decoder_channels[-n:], config.shape_dim + config.pose_dim, kernels)
        self.register_buffer("faces", torch.from_numpy(f.copy()), persistent=False)
        self.register_buffer("template", torch.from_numpy(v.astype(np.float32)), persistent=False)
        # Identity until set_normalization() is given the training set; saved with the weights.
        self.register_buffer("data_mean", torch.zeros(len(v), 3))
        self.register_buffer("data_std", torch.ones(()))

    @torch.no_grad()
    def set_normalization(self, vertices) -> None:
        """Set the input/output normalisation from ``(N, V, 3)`` training meshes (metres): an array, a
        tensor, or meshes made on demand (:class:`~warpshape.datasets.parametric.ModelMeshes`).

        Mean is per vertex, std one number (the RMS deviation from that mean), so relative sizes and
        proportions between subjects stay intact for the encoders.
        """
        moments = getattr(vertices, "moments", None)  # meshes made on demand (ModelMeshes): in chunks
        if moments is not None:
            if tuple(vertices.shape[1:]) != (self.num_vertices, 3):
                raise ValueError(f"vertices: expected meshes of the template's topology, shape (B, {self.num_vertices}, 3), "
                                 f"got {tuple(vertices.shape)}")
            mean, std = moments()
            mean = torch.as_tensor(mean, dtype=torch.float64)
            std = torch.tensor(std, dtype=torch.float64).clamp_min(1e-8)
        else:
            x = torch.as_tensor(np.asarray(vertices), dtype=torch.float64)
            self._check(x.float(), "vertices")
            mean = x.mean(dim=0)
            std = (x - mean).square().mean().sqrt().clamp_min(1e-8)
        if not self.config.normalize:
            mean, std = torch.zeros_like(mean), torch.ones_like(std)
        self.data_mean.copy_(mean.to(self.data_mean))
        self.data_std.copy_(std.to(self.data_std))

    def _normalized(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.data_mean) / self.data_std

    @property
    def num_vertices(self) -> int:
        return int(self.template.shape[0])

    def _check(self, x: torch.Tensor, name: str) -> None:
        if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[1:] != (self.num_vertices, 3):
            shape = tuple(x.shape) if hasattr(x, "shape") else type(x).__name__
            raise ValueError(f"{name}: expected meshes of the template's topology, shape (B, {self.num_vertices}, 3), got {shape}")

    def _input(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """``x`` on the model's device, cast to the model's dtype (float64 input is fine)."""
        if x.device != self.data_mean.device:
            raise ValueError(f"{name}: is on {x.device}, the model on {self.data_mean.device}; move one of them")
        if x.is_complex() or x.dtype == torch.bool:
            raise ValueError(f"{name}: expected real numbers, got {x.dtype}")
        return x.to(self.data_mean.dtype)

    def encode(self, vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, V, 3)`` meshes -> ``beta (B, shape_dim)``, ``theta (B, pose_dim)`` (in the model's dtype)."""
        self._check(vertices, "vertices")
        x = self._normalized(self._input(vertices, "vertices"))
        return self.shape_encoder(x), self.pose_encoder(x)

    def encode_shape(self, vertices: torch.Tensor) -> torch.Tensor:
        """``(B, V, 3)`` -> ``beta (B, shape_dim)``."""
        self._check(vertices, "vertices")
        return self.shape_encoder(self._normalized(self._input(vertices, "vertices")))

    def encode_pose(self, vertices: torch.Tensor) -> torch.Tensor:
        """``(B, V, 3)`` -> ``theta (B, pose_dim)``."""
        self._check(vertices, "vertices")
        return self.pose_encoder(self._normalized(self._input(vertices, "vertices")))

    def decode(self, beta: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """``beta (B, shape_dim)``, ``theta (B, pose_dim)`` -> ``(B, V, 3)`` meshes."""
        if (not isinstance(beta, torch.Tensor) or not isinstance(theta, torch.Tensor) or beta.dim() != 2
                or theta.dim() != 2 or beta.shape[0] != theta.shape[0]
                or beta.shape[1] != self.config.shape_dim or theta.shape[1] != self.config.pose_dim):
            shapes = [tuple(c.shape) if hasattr(c, "shape") else type(c).__name__ for c in (beta, theta)]
            raise ValueError(f"decode: expected beta (B, {self.config.shape_dim}) and theta (B, {self.config.pose_dim}), "
                             f"got {shapes[0]} and {shapes[1]}")
        z = torch.cat([self._input(beta, "beta"), self._input(theta, "theta")], dim=1)
        return self.data_mean + self.data_std * self.decoder(z)

    def transfer(self, shape_vertices: torch.Tensor, pose_vertices: torch.Tensor) -> torch.Tensor:
        """The shape of ``shape_vertices`` in the pose of ``pose_vertices`` (both ``(B, V, 3)``)."""
        return self.decode(self.encode_shape(shape_vertices), self.encode_pose(pose_vertices))

    def forward(self, vertices: torch.Tensor) -> torch.Tensor:
        """Auto-encode ``(B, V, 3)`` meshes."""
        return self.decode(*self.encode(vertices))

    # ------------------------------------------------------------------------------------------
    # saving and loading
    # ------------------------------------------------------------------------------------------
    def export(self) -> dict:
        """Everything :func:`load_model` needs besides the weights (template, hierarchy, config)."""
        return {
            "config": self.config.to_dict(),
            "template_vertices": self.hierarchy[0].vertices,
            "faces": self.hierarchy[0].faces,
            "hierarchy": to_arrays(self.hierarchy),
        }

    @classmethod
    def from_export(cls, data: dict) -> "ShapePoseAutoencoder":
        """The model :meth:`export` described (untrained), every array checked first.

        Raises:
            ValueError: naming the entry, for a missing one, an unknown config key, or a template,
                faces or hierarchy array that is malformed or out of range.
        """
        if not isinstance(data, dict):
            raise ValueError(f"model export: expected a dict, got {type(data).__name__}")
        missing = [k for k in ("config", "template_vertices", "faces", "hierarchy") if k not in data]
        if missing:
            raise ValueError(f"model export: missing {', '.join(missing)}")
        try:
            config = ModelConfig(**data["config"])
        except TypeError as exc:
            raise ValueError(f"model export config: {exc}") from None
        template = np.asarray(data["template_vertices"])
        if template.ndim != 2 or not np.issubdtype(template.dtype, np.floating):
            raise ValueError("model export template_vertices: expected (V, 3) floats, got "
                             f"{template.shape} {template.dtype}")
        check_vertices(template, name="model export template_vertices")
        faces = check_faces(data["faces"], len(template), name="model export faces")
        if not isinstance(data["hierarchy"], dict):
            raise ValueError("model export hierarchy: expected a dict of arrays")
        arrays = {k: np.asarray(a) for k, a in data["hierarchy"].items()}
        hierarchy = from_arrays(arrays, len(config.factors), name="model export hierarchy")
        return cls(template, faces, config, hierarchy)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict`` after checking ``state_dict`` against this model.

        Every tensor must have this model's shape, floats must be finite, and the index buffers (spiral
        tables, pooling CSR ``indptr`` / ``indices``) must be in range, well formed and the same as the
        ones this model built from its hierarchy: they come from the topology, not from training.

        Raises:
            ValueError: naming the entry that does not fit.
        """
        _check_state(self, state_dict, strict)
        return super().load_state_dict(state_dict, strict=strict, assign=assign)


def _check_state(model: nn.Module, state, strict: bool) -> None:
    own = model.state_dict()
    if not hasattr(state, "items"):
        raise ValueError(f"state dict: expected a mapping of names to tensors, got {type(state).__name__}")
    if strict:
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        if missing or unexpected:
            parts = [f"{what} {', '.join(keys[:3])}{' ...' if len(keys) > 3 else ''}"
                     for what, keys in (("missing", missing), ("unexpected", unexpected)) if keys]
            raise ValueError(f"state dict does not fit this model: {'; '.join(parts)}")
    for key, value in state.items():
        if key not in own:
            continue
        mine = own[key]
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{key}: expected a tensor, got {type(value).__name__}")
        if tuple(value.shape) != tuple(mine.shape):
            raise ValueError(f"{key}: has shape {tuple(value.shape)}, this model's is {tuple(mine.shape)}")
        if mine.is_floating_point():
            if not value.is_floating_point():
                raise ValueError(f"{key}: expected floats, got {value.dtype}")
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{key}: contains NaN or inf")
        elif value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
            raise ValueError(f"{key}: expected integers, got {value.dtype}")
    if "data_std" in state and not float(state["data_std"]) > 0:
        raise ValueError(f"data_std: must be > 0, got {float(state['data_std'])}")
    # Index buffers: well formed (so nothing reads out of bounds), then the same as the topology's.
    for name, module in model.named_modules():
        prefix = f"{name}." if name else ""
        if isinstance(module, Pool) and f"{prefix}a_indptr" in state and f"{prefix}a_indices" in state:
            check_csr(state[f"{prefix}a_indptr"].numpy(force=True), state[f"{prefix}a_indices"].numpy(force=True),
                      state.get(f"{prefix}a_values", own[f"{prefix}a_values"]).numpy(force=True), module.shape,
                      tuple(f"{prefix}a_{x}" for x in ("indptr", "indices", "values")))
        elif isinstance(module, SpiralConv) and f"{prefix}spirals" in state:
            s = state[f"{prefix}spirals"].numpy(force=True)
            check_index(s, module.num_vertices + 1, f"{prefix}spirals", s.shape)  # V is the padding
        else:
            continue
        for key in [k for k in own if k.startswith(prefix) and "." not in k[len(prefix):] and k in state]:
            value, mine = state[key].to(own[key].device), own[key]
            same = (torch.allclose(value.to(mine.dtype), mine, rtol=1e-6, atol=1e-7) if mine.is_floating_point()
                    else torch.equal(value.to(mine.dtype), mine))
            if not same:
                raise ValueError(f"{key}: differs from the one built from the model's mesh hierarchy "
                                 "(these buffers follow from the topology; a state dict must come with its hierarchy)")


__all__ = ["ModelConfig", "ShapePoseAutoencoder", "default_code_sizes"]
