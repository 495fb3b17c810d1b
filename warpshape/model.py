"""The disentangling autoencoder: a shape encoder, a pose encoder and one decoder on a mesh hierarchy.

Architecture of the authors' release (see ``docs/method.md``): each encoder runs a spiral
convolution (LeakyReLU 0.02) on every level, then keeps the next level's vertices (``D``); a Linear layer
maps the coarsest features to the code. The decoder maps ``[beta, theta]`` with a Linear layer to the
coarsest level, then on each level up-samples (``U``) and convolves; the last convolution (to xyz) has
no activation. Encoders share no weights.

Vertices are ``(B, V, 3)`` in metres, centred per mesh; codes are ``beta (B, shape_dim)`` and
``theta (B, pose_dim)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .hierarchy import Level, _from_arrays, _to_arrays, build_hierarchy, level_sizes
from .mesh import check_faces, check_vertices
from .nn import Pool, SpiralConv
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

    def fitted_to(self, num_vertices: int) -> "ModelConfig":
        """This config with as many levels as a template of ``num_vertices`` supports."""
        n = len(self.factors)
        while n > 1 and level_sizes(num_vertices, self.factors[:n])[-1] < MIN_COARSE_VERTICES:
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


def _act() -> nn.Module:
    return nn.LeakyReLU(NEGATIVE_SLOPE)


class SpiralEncoder(nn.Module):
    """Spiral convolutions with down-sampling, then a Linear map to a code: ``(B, V, 3) -> (B, dim)``."""

    def __init__(self, spirals, downs, coarse_vertices: int, channels, dim: int, kernels: str):
        super().__init__()
        widths = (3,) + tuple(channels)
        self.convs = nn.ModuleList(
            SpiralConv(widths[k], widths[k + 1], spirals[k], backend=kernels) for k in range(len(downs))
        )
        self.downs = nn.ModuleList(downs)
        self.act = _act()
        self.head = nn.Linear(coarse_vertices * widths[-1], dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv, down in zip(self.convs, self.downs):
            x = down(self.act(conv(x)))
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
        self.config = config
        if hierarchy is None:
            hierarchy = build_hierarchy(v, f, config.factors)
        if len(hierarchy) != len(config.factors) + 1 or hierarchy[0].num_vertices != len(v):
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
        """Set the input/output normalisation from ``(N, V, 3)`` training meshes (metres).

        Mean is per vertex, std one number (the RMS deviation from that mean), so relative sizes and
        proportions between subjects stay intact for the encoders.
        """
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

    def encode(self, vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, V, 3)`` meshes -> ``beta (B, shape_dim)``, ``theta (B, pose_dim)``."""
        self._check(vertices, "vertices")
        x = self._normalized(vertices)
        return self.shape_encoder(x), self.pose_encoder(x)

    def encode_shape(self, vertices: torch.Tensor) -> torch.Tensor:
        """``(B, V, 3)`` -> ``beta (B, shape_dim)``."""
        self._check(vertices, "vertices")
        return self.shape_encoder(self._normalized(vertices))

    def encode_pose(self, vertices: torch.Tensor) -> torch.Tensor:
        """``(B, V, 3)`` -> ``theta (B, pose_dim)``."""
        self._check(vertices, "vertices")
        return self.pose_encoder(self._normalized(vertices))

    def decode(self, beta: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """``beta (B, shape_dim)``, ``theta (B, pose_dim)`` -> ``(B, V, 3)`` meshes."""
        if beta.dim() != 2 or theta.dim() != 2 or beta.shape[0] != theta.shape[0]:
            raise ValueError(f"decode: expected beta (B, {self.config.shape_dim}) and theta (B, {self.config.pose_dim}), "
                             f"got {tuple(beta.shape)} and {tuple(theta.shape)}")
        return self.data_mean + self.data_std * self.decoder(torch.cat([beta, theta], dim=1))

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
            "hierarchy": _to_arrays(self.hierarchy),
        }

    @classmethod
    def from_export(cls, data: dict) -> "ShapePoseAutoencoder":
        config = ModelConfig(**data["config"])
        hierarchy = _from_arrays({k: np.asarray(a) for k, a in data["hierarchy"].items()}, len(config.factors))
        return cls(data["template_vertices"], data["faces"], config, hierarchy)


def load_model(path, device=None) -> ShapePoseAutoencoder:
    """Rebuild a trained model from a checkpoint written by ``warpshape-train``, from the file alone.

    Args:
        path: ``checkpoint.pt`` (or a folder holding one).
        device: where to put the model (default: CPU).

    Returns:
        The model in eval mode.
    """
    from .checkpoint import read_checkpoint

    ckpt = read_checkpoint(path)
    model = ShapePoseAutoencoder.from_export(ckpt["model_export"])
    model.load_state_dict(ckpt["model"])
    return model.to(device or "cpu").eval()


__all__ = ["ModelConfig", "ShapePoseAutoencoder", "load_model"]
