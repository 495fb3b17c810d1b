"""The settings of a registration (:class:`RegisterConfig`), which every stage reads."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["RegisterConfig"]


@dataclass
class RegisterConfig:
    """Settings of :func:`~warpshape.register.register` (the defaults are the ones
    ``benchmarks/bench_register.py`` measures).

    Attributes:
        keep: starts that go from the rigid stage on to the full latent fit (the best by distance).
        rigid_iterations: Adam steps of the rigid motion alone, every start.
        encode_depths: the codes after each of these numbers of encoder projections
            (:func:`~warpshape.register.fit.encode_projections`) are starts of the fit (each rigid start
            times each depth; empty: the mean mesh's codes). The fit ends in another minimum from each
            now and then, and the best by distance is kept.
        fit_iterations: Adam steps of codes and rigid motion together.
        refine_iterations: closest-point iterations of the ARAP refinement (0: none).
        arap_iterations: ARAP iterations (local + global step) per refinement iteration.
        anchor_share_start: share of the confident vertices anchored in the first refinement iteration;
            it grows geometrically to all of them in the last, so the mesh first moves as a whole, as
            rigidly as ARAP keeps it, and only at the end is every confident vertex held at its target.
        fit_points: input vertices (at most; a seeded random subset of larger inputs) the fit measures.
        template_points: template vertices (at most, likewise) whose distance to the input it measures.
        rigid_points: input and template vertices (at most) the rigid stage measures.
        refine_points: input vertices (at most) whose closest points pull the template in the refinement.
        prior_weight: weight of the code prior ``mean((z - z0)^2)`` against the squared distances,
            which are measured in units of the template's RMS radius.
        lr_codes, lr_rotation, lr_translation: Adam step sizes (code units, radians, template radii).
        confident_distance: a refinement target counts as confident within this many times the median
            target distance (and a floor of 0.2 % of the template's radius).
        confident_normal: and where the normals of the template vertex and the input face agree to this
            cosine.
        seed: seeds the subset of input vertices.
    """

    keep: int = 2
    rigid_iterations: int = 30
    encode_depths: tuple[int, ...] = (3, 6)
    fit_iterations: int = 80
    refine_iterations: int = 15
    arap_iterations: int = 3
    fit_points: int = 1000
    template_points: int = 1000
    rigid_points: int = 500
    refine_points: int = 4000
    prior_weight: float = 1e-3
    lr_codes: float = 0.03
    lr_rotation: float = 0.02
    lr_translation: float = 0.01
    anchor_share_start: float = 0.05
    confident_distance: float = 3.0
    confident_normal: float = 0.5
    seed: int = 0

    def __post_init__(self):
        for name in ("keep", "fit_points", "template_points", "rigid_points", "refine_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"RegisterConfig.{name} must be >= 1, got {getattr(self, name)}")
        self.encode_depths = tuple(sorted({int(d) for d in self.encode_depths}))
        if any(d < 1 for d in self.encode_depths):
            raise ValueError(f"RegisterConfig.encode_depths must be >= 1, got {self.encode_depths}")
        for name in ("rigid_iterations", "fit_iterations", "refine_iterations", "arap_iterations"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"RegisterConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("prior_weight", "lr_codes", "lr_rotation", "lr_translation", "confident_distance"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RegisterConfig.{name} must be a finite number >= 0, got {v}")
        if not 0 < self.anchor_share_start <= 1:
            raise ValueError(f"RegisterConfig.anchor_share_start must lie in (0, 1], got {self.anchor_share_start}")
