"""The paper's losses (Sec. 3.2-3.3) as one module, so DistributedDataParallel sees one forward pass.

With shape encoder ``f_beta``, pose encoder ``f_theta``, decoder ``g`` and augmentation ``T``:

* cross-consistency: ``y21 = g(f_beta(x2), f_theta(T(x1)))``, ``L_C = L1(y21, x1)``;
* self-consistency: ``y12 = g(f_beta(x1), f_theta(T(proxy')))``, ``L_S = L1(y12, x2)``, where ``proxy'``
  (x3's shape in x2's pose, refined by ARAP) is built beforehand without gradient.

L1 is the mean absolute difference over all coordinates.
"""

from __future__ import annotations

import torch
from torch import nn

SCALE_RANGE = (0.7, 1.3)  # release: one scale factor per batch
NOISE_AMPLITUDE = 0.01  # release: uniform noise in [0, 0.01) per coordinate (metres)


def augment(x: torch.Tensor, generator: torch.Generator | None = None,
            sizes: torch.Tensor | None = None, noise: float = NOISE_AMPLITUDE) -> torch.Tensor:
    """The pose encoder's augmentation ``T(x) = s x + noise U[0, 1)`` (the release: ``noise`` 0.01 m).

    Args:
        x: ``(B, V, 3)`` meshes in metres, centred.
        generator: torch generator on ``x``'s device (reproducible training), or ``None``.
        sizes: ``None``: the release's ``T``, one scale ``s ~ U(0.7, 1.3)`` for the whole batch.
            ``(N,)`` sizes (:func:`mesh_size`, metres) of the training meshes: every mesh gets its own
            ``s``, which gives it the size of a random one of them times ``U(0.7, 1.3)``, so the pose
            encoder sees sizes distributed as the data's but independent of the subject
            (``TrainConfig.scale_augmentation = "size"``).
        noise: the amplitude of the uniform noise, metres (``TrainConfig.noise``).

    Returns:
        ``(B, V, 3)``: the scaled meshes plus uniform noise per coordinate.
    """
    lo, hi = SCALE_RANGE
    if sizes is None:
        s = lo + (hi - lo) * torch.rand((), generator=generator, device=x.device, dtype=x.dtype)
    else:
        pick = torch.randint(len(sizes), (x.shape[0],), generator=generator, device=x.device)
        u = torch.rand((x.shape[0],), generator=generator, device=x.device, dtype=x.dtype)
        target = sizes.to(device=x.device, dtype=x.dtype)[pick] * (lo + (hi - lo) * u)
        s = (target / mesh_size(x).clamp_min(1e-12))[:, None, None]
    return x * s + noise * torch.rand(x.shape, generator=generator, device=x.device, dtype=x.dtype)


def mesh_size(x: torch.Tensor) -> torch.Tensor:
    """``(B, V, 3)`` meshes (metres) -> ``(B,)`` RMS distance of the vertices from their centroid (metres)."""
    return (x - x.mean(dim=1, keepdim=True)).square().sum(-1).mean(-1).sqrt()


def l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference over every coordinate (the paper's L1)."""
    return (a - b).abs().mean()


class ConsistencyLoss(nn.Module):
    """``forward(x1, x2, x1_aug, proxy_aug) -> (L_C, L_S)``; ``L_S`` is zero when ``proxy_aug`` is None.

    Args:
        model: a :class:`~warpshape.model.ShapePoseAutoencoder`.

    Shapes: every input ``(B, V, 3)``; ``x1_aug = T(x1)`` and ``proxy_aug = T(proxy')`` are the pose
    encoder's (augmented) inputs, drawn by the caller so that the randomness stays outside the module.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x1, x2, x1_aug, proxy_aug=None):
        m = self.model
        y21 = m.decode(m.encode_shape(x2), m.encode_pose(x1_aug))
        loss_cross = l1(y21, x1)
        if proxy_aug is None:
            return loss_cross, torch.zeros_like(loss_cross)
        y12 = m.decode(m.encode_shape(x1), m.encode_pose(proxy_aug))
        return loss_cross, l1(y12, x2)
