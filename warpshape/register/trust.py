"""The trust measure of a registration: how well the registered template and the input cover each
other (:func:`measure`, :func:`trust_figures`), and the verdict on a registration not to use
(:func:`failure`, :data:`TRUST_LIMITS`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..surface import SurfaceBVH, surface_points, vertex_areas
from .prepare import Prepared

__all__ = ["COVERAGE_RADIUS", "TRUST_LIMITS", "trust_figures", "failure", "Measured", "measure"]

# A point of one surface is "covered" by the other within this share of the template's RMS radius.
COVERAGE_RADIUS = 0.05

# What a registration of a real input of the model's kind stays within (measured on held-out meshes,
# remeshed, against a sphere, a cube, a torus, a capsule and a single triangle: benchmarks/RESULTS.md).
TRUST_LIMITS = {"coverage": 0.9, "area_ratio": (0.5, 2.0), "refine_share": 0.025}


def trust_figures(res_mm: np.ndarray, areas: np.ndarray, res_t_mm: np.ndarray, t_areas: np.ndarray, radius: float,
                  fit_loss: float) -> dict:
    """The two-sided fit of a registration.

    Args:
        res_mm: ``(N,)`` each input vertex's distance to the registered mesh (mm); areas: ``(N,)`` its
            vertex areas (m^2).
        res_t_mm: ``(V,)`` each registered vertex's distance to the input (mm); t_areas: ``(V,)`` its
            vertex areas (m^2).
        radius: the template's RMS radius (metres); fit_loss: the latent fit's final distance (template
            radii squared).

    Returns:
        ``{"input_to_registration_mm", "registration_to_input_mm"}``: area-weighted mean distances both
        ways; ``"coverage_input"``, ``"coverage_template"``: the area share of each surface within
        ``"coverage_mm"`` (:data:`COVERAGE_RADIUS` template radii) of the other; ``"area_ratio"``: the
        registered surface's area over the input's; ``"fit_energy"``: ``fit_loss``. Floats.
    """
    d = COVERAGE_RADIUS * radius * 1000.0
    share = lambda r, a: float((a * (r <= d)).sum() / max(a.sum(), 1e-30))  # noqa: E731
    return {"input_to_registration_mm": float(np.average(res_mm, weights=areas + 1e-30)),
            "registration_to_input_mm": float(np.average(res_t_mm, weights=t_areas + 1e-30)),
            "coverage_input": share(res_mm, areas), "coverage_template": share(res_t_mm, t_areas),
            "coverage_mm": d, "area_ratio": float(t_areas.sum() / max(areas.sum(), 1e-30)),
            "fit_energy": float(fit_loss)}


def failure(trust: dict) -> str | None:
    """Why a registration with these trust figures (:attr:`~warpshape.register.Registration.trust`) is not
    one to use, in a sentence, or ``None``: the input is not a mesh of the kind the model knows (or the
    fit found no good minimum)."""
    lim = TRUST_LIMITS
    if trust["coverage_template"] < lim["coverage"]:
        return (f"only {trust['coverage_template']:.1%} of the registered template lies within "
                f"{trust['coverage_mm']:.0f} mm of the input (at least {lim['coverage']:.0%} for a mesh of the "
                "model's kind)")
    if trust["coverage_input"] < lim["coverage"]:
        return (f"only {trust['coverage_input']:.1%} of the input lies within {trust['coverage_mm']:.0f} mm of the "
                f"registration (at least {lim['coverage']:.0%})")
    lo, hi = lim["area_ratio"]
    if not lo <= trust["area_ratio"] <= hi:
        return (f"the registered template has {trust['area_ratio']:.2g} times the input's surface area (from "
                f"{lo:g} to {hi:g} for a mesh of the model's kind)")
    if trust.get("refine_share", 0.0) > lim["refine_share"]:
        return (f"the model's shapes do not explain the input: the refinement had to move the fitted template "
                f"{trust['refine_mm']:.0f} mm on average ({trust['refine_share']:.1%} of its radius; at most "
                f"{lim['refine_share']:.1%})")
    return None


@dataclass
class Measured:
    """What :func:`measure` found.

    Attributes:
        faces: ``(N,)`` int64, for each input vertex the template face of its closest point on the
            registered mesh; bary: ``(N, 3)`` float32 its barycentric coordinates.
        residuals_mm: ``(N,)`` float32, each input vertex's distance to the registered mesh (mm).
        residual_mm: ``{"mean", "p90"}`` of it and ``{"template_mean", "template_p90"}`` of the registered
            vertices' distances to the input (mm).
        trust: :func:`trust_figures`, and ``"refine_mm"``, ``"refine_share"``: how far the refinement
            moved the fitted template on average (mm, and as a share of the template's radius).
        failed: :func:`failure` of ``trust``.
    """

    faces: np.ndarray
    bary: np.ndarray
    residuals_mm: np.ndarray
    residual_mm: dict
    trust: dict
    failed: str | None


@torch.no_grad()
def measure(prep: Prepared, y: torch.Tensor, rest: torch.Tensor, fit_loss: float) -> Measured:
    """The registered mesh against the input, both ways, and the trust in it.

    Args:
        prep: the prepared input and template.
        y: ``(1, V, 3)`` float32, the registered mesh in the input's frame (metres).
        rest: ``(1, V, 3)`` float32, the latent fit's mesh there (before the refinement).
        fit_loss: the latent fit's final distance (template radii squared).

    Returns:
        :class:`Measured`.
    """
    y0 = y[0]
    bvh = SurfaceBVH(y0, prep.tfaces)
    fi, bary = bvh.closest(prep.p)
    on_y = surface_points(y0[None], prep.tfaces, fi, bary)[0]
    res = ((prep.p - on_y).norm(dim=-1) * 1000.0).cpu().numpy().astype(np.float32)
    fj, bary_j = prep.input_bvh.closest(y0)
    on_p = surface_points(prep.p[None], prep.f, fj, bary_j)[0]
    res_t = ((y0 - on_p).norm(dim=-1) * 1000.0).cpu().numpy()
    t_areas = vertex_areas(y0.double(), prep.tfaces).cpu().numpy()
    trust = trust_figures(res, prep.areas.double().cpu().numpy(), res_t, t_areas, prep.radius, fit_loss)
    trust["refine_mm"] = float((y - rest).norm(dim=-1).mean()) * 1000.0
    trust["refine_share"] = trust["refine_mm"] / (1000.0 * prep.radius)
    return Measured(faces=fi[0].cpu().numpy(), bary=bary[0].cpu().numpy(), residuals_mm=res,
                    residual_mm={"mean": float(res.mean()), "p90": float(np.percentile(res, 90)),
                                 "template_mean": float(res_t.mean()),
                                 "template_p90": float(np.percentile(res_t, 90))},
                    trust=trust, failed=failure(trust))
