"""Registration of a mesh of any topology onto a trained model's template (``warpshape-register``).

The model's decoder is a learned prior of shapes and poses; fitted by optimisation, it registers a
scan or a mesh from another source, as 3D-CODED's learned deformation did. :func:`register` returns
the template mesh laid over the input, and a dense correspondence, in five steps, one module each:

1. **Preparation** (:mod:`~warpshape.register.prepare`). The input is checked and brought to metres
   (``scale``, the unit factor); its tree, normals, areas, centroid and samples, and those of the
   model's mean mesh, are computed once for the stages that follow. Size is not normalised: the shape
   code carries it (a cat is smaller than a horse), so a mesh in other units must say so (``scale``),
   and one far outside the template's size is refused.
2. **Rigid alignment** (:mod:`~warpshape.register.rigid`). The input is centred on its surface
   centroid and turned so that its principal axes (area-weighted) lie along the template's; the axes'
   signs are ambiguous, so the four proper sign choices (and the input's own orientation) are all
   tried, and the fit decides. With ``up`` the input is upright: only turns about the vertical are
   tried. The mean mesh's rigid motion and size are fitted alone from each of these starts.
3. **Latent fit** (:mod:`~warpshape.register.fit`). For the starts, the shape and pose codes and a
   rigid motion are optimised (Adam) so that the decoded mesh matches the input: the symmetric
   point-to-surface distance, from Warp BVH closest-point queries in both directions
   (:class:`~warpshape.surface.SurfaceBVH`; the correspondences are held fixed within an iteration and
   the distances differentiated in torch through the decoded vertices), area-weighted, plus a Gaussian
   prior pulling the codes towards those of the training set's mean mesh. The best ``keep`` starts go
   on to the full fit, and the best of those is kept.
4. **Non-rigid refinement** (:mod:`~warpshape.register.refine`). A few closest-point iterations with
   warpshape's ARAP solver (:func:`~warpshape.arap.arap`): the decoded mesh is the rest shape; each
   template vertex gets a target from both directions (its closest point on the input, and the pull of
   the input points whose closest point lies on its faces); the confident ones (near, normals agreeing)
   are hard anchors at their targets, ARAP places the others.
5. **Measure** (:mod:`~warpshape.register.trust`). The residuals both ways (mm; mean, p90), for each
   input vertex the template face and barycentric coordinates of its closest point on the registered
   mesh, and the trust figures with the verdict on a registration not to use (:func:`failure`). The
   registered mesh is returned in the template's topology, in the input's frame and units, and in the
   model's frame as the encoders take it.

A mesh that already has the template's topology (same vertex count and faces) is its own
registration (:mod:`~warpshape.register.known`): its vertices are the correspondence, so only its
rigid motion from the model's frame is estimated (Kabsch onto the mean mesh, refined with the codes on
the known correspondence), unless ``known_correspondence=False`` asks for the general pipeline on it
too.

Conventions: the input's vertices ``(N, 3)`` in its own units, faces ``(M, 3)`` int; a point ``x`` of
the input maps to the model's frame as ``rotation @ (scale * x - translation)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..mesh import has_template_topology
from ..units import SIZE_RATIO_LIMIT, mesh_size
from .config import RegisterConfig
from .fit import fit_latent
from .known import known_frame, vertex_correspondence
from .prepare import Prepared, check_input, parse_axis
from .refine import refine
from .rigid import axis_angle_matrix, fit_rigid, kabsch
from .trust import COVERAGE_RADIUS, TRUST_LIMITS, failure, measure

__all__ = ["RegisterConfig", "Registration", "register", "carry_displacement", "axis_angle_matrix", "kabsch",
           "SIZE_RATIO_LIMIT", "TRUST_LIMITS", "COVERAGE_RADIUS", "failure"]


@dataclass
class Registration:
    """What :func:`register` found.

    Attributes:
        vertices: ``(V, 3)`` float32, the template mesh laid over the input, in the input's frame and units.
        canonical: ``(V, 3)`` float32, the same mesh in the model's frame (metres, centred): what the
            encoders take (:meth:`~warpshape.model.ShapePoseAutoencoder.encode`).
        faces: ``(F, 3)`` int64, the template's faces.
        rotation: ``(3, 3)`` float64, translation: ``(3,)`` float64 metres, scale: the unit factor; an
            input point ``x`` lies at ``rotation @ (scale * x - translation)`` in the model's frame.
        correspondence_faces: ``(N,)`` int64, for each input vertex the template face of its closest
            point on the registered mesh; correspondence_bary: ``(N, 3)`` float32 its barycentric
            coordinates (in the order of the face's corners).
        residuals_mm: ``(N,)`` float32, each input vertex's distance to the registered mesh (mm).
        residual_mm: ``{"mean", "p90"}`` of ``residuals_mm``, and ``"template_mean"``, ``"template_p90"``
            of the registered vertices' distances to the input's surface.
        beta, theta: ``(shape_dim,)``, ``(pose_dim,)`` float32 codes of the latent fit (the refinement's
            rest shape is their decoding); ``None`` where the input was its own registration.
        same_topology: the input had the template's topology and was its own registration.
        seconds: wall time; fit_loss: the latent fit's final distance term (template radii squared).
        notes: what was found in the input and done about it (faces removed, fins and pieces kept), as
            sentences; empty for a clean input.
        stages: the stages' wall times (``*_seconds``) and final distances (``rigid_loss`` of every
            rigid start, ``projected_loss`` of every projected one, ``fit_loss`` of the kept ones).
        trust: the two-sided fit (:func:`~warpshape.register.trust.trust_figures`): mean distances both
            ways (mm), the share of each surface within ``coverage_mm`` of the other, the area ratio, the
            latent fit's energy and how far the refinement moved the fitted template; failed: why the
            registration is not one to use (:func:`failure`), or ``None``.
    """

    vertices: np.ndarray
    canonical: np.ndarray
    faces: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    correspondence_faces: np.ndarray
    correspondence_bary: np.ndarray
    residuals_mm: np.ndarray
    residual_mm: dict
    beta: np.ndarray | None = None
    theta: np.ndarray | None = None
    same_topology: bool = False
    seconds: float = 0.0
    fit_loss: float = float("nan")
    stages: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    trust: dict = field(default_factory=dict)
    failed: str | None = None

    def to_model(self, points) -> np.ndarray:
        """``(..., 3)`` points of the input's frame and units -> the model's frame (metres), float64."""
        p = np.asarray(points, dtype=np.float64)
        return (self.scale * p - self.translation) @ self.rotation.T

    def to_input(self, points) -> np.ndarray:
        """``(..., 3)`` points of the model's frame (metres) -> the input's frame and units, float64."""
        p = np.asarray(points, dtype=np.float64)
        return (p @ self.rotation + self.translation) / self.scale

    def correspondence(self) -> dict:
        """The arrays ``--correspondence`` writes (``.npz``): ``faces (N,)``, ``bary (N, 3)`` (template face
        and barycentric coordinates per input vertex), ``residual_mm (N,)``, ``rotation``,
        ``translation``, ``scale``, the template's ``template_faces``, ``trust_<figure>`` for each of
        :attr:`trust` and ``failed`` (the reason, or an empty string)."""
        return dict(faces=self.correspondence_faces, bary=self.correspondence_bary, residual_mm=self.residuals_mm,
                    rotation=self.rotation, translation=self.translation, scale=np.float64(self.scale),
                    template_faces=self.faces, failed=np.str_(self.failed or ""),
                    **{f"trust_{k}": np.float64(v) for k, v in self.trust.items()})


def register(model, vertices, faces, *, scale: float = 1.0, up=None, model_up="y", oriented: bool = False,
             config: RegisterConfig | None = None, known_correspondence: bool = True) -> Registration:
    """Register a triangle mesh of any topology onto ``model``'s template (see the module docstring).

    Args:
        model: a trained :class:`~warpshape.model.ShapePoseAutoencoder` (eval mode; its device is used).
        vertices: ``(N, 3)`` float array or tensor, the input's vertices in its own units.
        faces: ``(M, 3)`` int, triangles as they come: faces that repeat a vertex, have no area or
            repeat another face are dropped; fins, holes and several pieces are kept (``notes`` says so).
        scale: factor from the input's units to metres (``0.001`` for millimetres).
        up: the input's vertical axis (``"z"``, ``"-y"`` or a 3-vector) when it is upright; ``None``:
            any orientation. model_up: the template's vertical axis (the same forms).
        oriented: the input is oriented as the model's meshes are (the training data's frame, as meshes
            from the same source in another topology are): the fit starts from that orientation, and the
            model's frame is the input's, centred, instead of the turn the fit found (which trades off
            against the pose code: ``benchmarks/RESULTS.md``). ``up`` is then ignored.
        config: :class:`RegisterConfig` (defaults if ``None``).
        known_correspondence: an input with the template's topology is its own registration (only the
            similarity to the model's frame is estimated); ``False`` runs the general pipeline on it.

    Returns:
        A :class:`Registration`.

    Raises:
        ValueError: naming the problem, for an empty mesh, a point cloud (no faces), NaN or inf
            coordinates, faces out of range or all without area, a mesh whose size is more than
            :data:`SIZE_RATIO_LIMIT` times off the template's (other units: give ``scale``), or bad
            settings.
    """
    start_clock = time.perf_counter()
    config = config or RegisterConfig()
    scale = float(scale)
    mean = model.template.detach().double().cpu().numpy()
    tfaces = model.faces.cpu().numpy()
    p, f, notes = check_input(vertices, faces, scale, float(mesh_size(mean)))
    up_vec = None if up is None else parse_axis(up, "up")
    model_up_vec = parse_axis(model_up, "model_up")
    if known_correspondence and has_template_topology(p, f, model):
        rotation, translation, canonical = known_frame(model, p, mean, config, oriented)
        face_of, bary = vertex_correspondence(tfaces, len(p))
        zeros = np.zeros(len(p), dtype=np.float32)
        out = Registration(
            vertices=(p / scale).astype(np.float32), canonical=canonical.astype(np.float32), faces=tfaces,
            rotation=rotation, translation=translation, scale=scale, correspondence_faces=face_of,
            correspondence_bary=bary, residuals_mm=zeros,
            residual_mm={"mean": 0.0, "p90": 0.0, "template_mean": 0.0, "template_p90": 0.0}, same_topology=True)
    else:
        out = _fitted(model, p, f, tfaces, scale, up_vec, model_up_vec, config, oriented)
    out.seconds = time.perf_counter() - start_clock
    out.notes = notes
    return out


def _fitted(model, p, f, tfaces, scale, up, model_up, config, oriented) -> Registration:
    """The general registration of the checked input ``p`` (metres), ``f``: prepare, rigid, fit, refine,
    measure."""
    prep = Prepared(model, p, f, config)
    starts = fit_rigid(prep, up, model_up, oriented)
    fit = fit_latent(prep, starts)
    clock = time.perf_counter()
    y = refine(prep, fit.rest)
    refine_seconds = time.perf_counter() - clock
    m = measure(prep, y, fit.rest, fit.loss)
    # An oriented input's own frame is the model's: the fit's turn trades off against the pose code.
    rot, trans = (np.eye(3), prep.c.copy()) if oriented else (fit.rotation, fit.translation)
    yv = y[0].double().cpu().numpy()
    # x_in = (x_model - t) @ R + c, so x_model = R (x_in - c) + t; the canonical mesh is centred.
    canonical = (yv - prep.c) @ rot.T + trans
    shift = canonical.mean(0)
    canonical -= shift
    translation = prep.c - rot.T @ (trans - shift)  # rotation @ (scale x_file - translation) = canonical
    return Registration(
        vertices=(yv / scale).astype(np.float32), canonical=canonical.astype(np.float32), faces=tfaces,
        rotation=rot, translation=translation, scale=scale, correspondence_faces=m.faces,
        correspondence_bary=m.bary, residuals_mm=m.residuals_mm, residual_mm=m.residual_mm,
        beta=fit.beta.cpu().numpy(), theta=fit.theta.cpu().numpy(), fit_loss=fit.loss,
        stages={"rigid_seconds": starts.seconds, "rigid_loss": starts.loss.cpu().numpy().tolist(),
                "projected_loss": fit.projected_loss, "fit_seconds": fit.seconds, "fit_loss": fit.losses,
                "refine_seconds": refine_seconds},
        trust=m.trust, failed=m.failed)


def carry_displacement(registration: Registration, input_vertices, moved_canonical) -> np.ndarray:
    """The input mesh moved as its registration moved: each input vertex plus the displacement of its
    corresponding point on the registered template (barycentric interpolation), in the input's frame.

    Args:
        registration: the input's :class:`Registration`.
        input_vertices: ``(N, 3)`` the input's vertices (its own units).
        moved_canonical: ``(V, 3)`` the registered template after a change (a pose transfer, say), in
            the model's frame, metres.

    Returns:
        ``(N, 3)`` float32 in the input's frame and units.
    """
    moved = np.asarray(moved_canonical, dtype=np.float64)
    disp = moved - registration.canonical.astype(np.float64)  # (V, 3) model frame, metres
    fi = registration.correspondence_faces
    corners = registration.faces[np.clip(fi, 0, None)]  # (N, 3)
    d = (registration.correspondence_bary[..., None].astype(np.float64) * disp[corners]).sum(1)
    d[fi < 0] = 0.0
    # a displacement in the model's frame -> the input's: R^T d / scale
    return (np.asarray(input_vertices, dtype=np.float64) + d @ registration.rotation / registration.scale).astype(np.float32)
