"""warpshape's own articulated quadruped: a SMAL-like parametric animal model (a stand-in, not SMAL).

The model, in the order a mesh is made:

1. **Skeleton.** 31 joints (:data:`JOINTS`): root (pelvis), three spine joints, two neck joints, head,
   jaw, two ears, five tail joints and four legs of four joints each; plus end sites (nose, jaw tip, ear
   tips, tail tip, toes) that shape the surface but carry no pose. Rest pose: standing, legs straight
   down. Frame (right-handed): ``+x`` forward, ``+y`` up, ``+z`` to the animal's right; metres. Joints
   and sites ending in ``_l`` / ``_r`` are on the animal's left (``z < 0``) / right (``z > 0``).
2. **Template surface.** Every bone (parent joint -> joint, joint -> site) is a tapered capsule; the
   surface is the zero set of their smooth union (polynomial smooth-min), polygonised once by marching
   tetrahedra on a regular grid (a closed, manifold, single-component surface by construction;
   :mod:`warpshape.geometry`) and simplified with fast-simplification to about the requested vertex count.
3. **Skinning weights.** Bone heat diffusion over the surface (:func:`skinning_weights`, with
   :func:`warpshape.geometry.bone_heat_weights`); a joint's
   weight is the sum over the bones it moves.
4. **Shape** (``beta``, :data:`SHAPE_PARAMS`, 13 log-scale factors). Each bone gets a length factor and
   a girth factor (``exp`` of a sum of parameters); the rest skeleton is rebuilt with the scaled bone
   offsets and each vertex is moved by the blend, with the skinning weights, of per-bone piecewise
   affine maps (axial stretch along the bone by the length factor, radial scaling by the girth factor).
   This changes proportions non-isometrically; ``size`` alone is a similarity.
5. **Families** (:data:`FAMILIES`): cat, dog, horse, cow and hippo-like means of ``beta`` with a spread.
6. **Pose** (``theta``, ``(J, 3)`` axis-angle per joint in the joint's rest frame, which is the world
   frame). Joint limits :func:`joint_limits`; sampled as 3D-CODED did for SMAL (root 0, other angles
   ``0.2 N(0, 1)``), then clipped to the limits. Posed by linear blend skinning (:mod:`.lbs`).

Everything is vectorised over meshes with NumPy in float64 and returned as float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import bone_heat_weights, marching_tetrahedra, relax_tangentially
from .lbs import linear_blend_skinning, rodrigues

# --------------------------------------------------------------------------------------------------
# shape parameters and families
# --------------------------------------------------------------------------------------------------
SHAPE_PARAMS = (
    "size",  # overall scale (the only isometric-up-to-scale one)
    "body_length",
    "body_girth",
    "front_leg_length",
    "hind_leg_length",
    "leg_girth",
    "neck_length",
    "neck_girth",
    "head_size",
    "snout_length",
    "tail_length",
    "tail_girth",
    "ear_size",
)
_P = {name: i for i, name in enumerate(SHAPE_PARAMS)}

# Family means of beta (log factors relative to the dog-like rest model) and their spread (std of the
# Gaussian around the mean, per parameter). Values chosen by eye to give recognisable silhouettes.
FAMILIES = {
    "cat": dict(size=np.log(0.5), body_girth=-0.15, front_leg_length=-0.1, hind_leg_length=-0.05,
                leg_girth=-0.15, neck_length=-0.3, head_size=0.1, snout_length=-0.7, tail_length=0.35,
                tail_girth=-0.2, ear_size=0.25),
    "dog": dict(),
    "horse": dict(size=np.log(1.9), body_length=0.1, body_girth=0.05, front_leg_length=0.35,
                  hind_leg_length=0.35, leg_girth=-0.1, neck_length=0.6, neck_girth=0.1, head_size=0.05,
                  snout_length=0.55, tail_length=-0.1, tail_girth=0.2, ear_size=-0.2),
    "cow": dict(size=np.log(1.8), body_length=0.1, body_girth=0.35, front_leg_length=-0.1,
                hind_leg_length=-0.05, leg_girth=0.1, neck_length=-0.1, neck_girth=0.3, head_size=0.15,
                snout_length=0.15, tail_length=0.1, tail_girth=-0.3, ear_size=0.0),
    "hippo": dict(size=np.log(2.0), body_length=0.05, body_girth=0.45, front_leg_length=-0.65,
                  hind_leg_length=-0.6, leg_girth=0.45, neck_length=-0.6, neck_girth=0.5, head_size=0.35,
                  snout_length=0.1, tail_length=-0.8, tail_girth=0.0, ear_size=-0.6),
}
FAMILY_SPREAD = 0.08  # std of every parameter around its family mean (log units, ~8 %)
FAMILY_RANGE = 0.3  # samples are clipped to mean +- this, so families never swap identity


def family_means() -> np.ndarray:
    """``(num_families, B)`` float64 family means of beta, in :data:`FAMILIES` order."""
    means = np.zeros((len(FAMILIES), len(SHAPE_PARAMS)))
    for f, values in enumerate(FAMILIES.values()):
        for name, value in values.items():
            means[f, _P[name]] = value
    return means


# --------------------------------------------------------------------------------------------------
# skeleton
# --------------------------------------------------------------------------------------------------
# (name, parent, rest position (m), capsule radius at the joint (m), shape parameters that scale the
# length of the bone into the joint, shape parameters that scale its girth). Parents come first.
_BODY = ("body_length",)
_GIRTH = ("body_girth",)


def _leg(side: str, z: float, front: bool):
    """The four joints of one leg; its top attaches to the chest (front) or the pelvis (hind)."""
    if front:
        names, parent, length = ("f_shoulder", "f_elbow", "f_wrist", "f_paw"), "spine3", ("front_leg_length",)
        xs, ys, radii = (0.45, 0.47, 0.46, 0.47), (0.50, 0.32, 0.11, 0.035), (0.07, 0.05, 0.035, 0.033)
    else:
        names, parent, length = ("h_hip", "h_knee", "h_ankle", "h_foot"), "root", ("hind_leg_length",)
        xs, ys, radii = (0.0, 0.06, -0.05, -0.03), (0.49, 0.31, 0.12, 0.035), (0.085, 0.055, 0.035, 0.033)
    rows = []
    for k in range(4):
        # the attachment point moves with the body's girth; the bones below with the leg length
        rows.append((f"{names[k]}_{side}", parent if k == 0 else f"{names[k - 1]}_{side}", (xs[k], ys[k], z),
                     radii[k], _GIRTH if k == 0 else length, ("leg_girth",)))
    return rows


JOINTS = (
    ("root", None, (0.0, 0.55, 0.0), 0.12, (), _GIRTH),
    ("spine1", "root", (0.15, 0.56, 0.0), 0.13, _BODY, _GIRTH),
    ("spine2", "spine1", (0.30, 0.57, 0.0), 0.14, _BODY, _GIRTH),
    ("spine3", "spine2", (0.45, 0.57, 0.0), 0.135, _BODY, _GIRTH),
    ("neck1", "spine3", (0.56, 0.63, 0.0), 0.085, ("neck_length",), ("neck_girth",)),
    ("neck2", "neck1", (0.64, 0.72, 0.0), 0.07, ("neck_length",), ("neck_girth",)),
    ("head", "neck2", (0.70, 0.80, 0.0), 0.075, ("neck_length",), ("head_size",)),
    ("jaw", "head", (0.73, 0.76, 0.0), 0.05, ("head_size",), ("head_size",)),
    ("ear_r", "head", (0.68, 0.86, 0.045), 0.022, ("head_size",), ("head_size", "ear_size")),
    ("ear_l", "head", (0.68, 0.86, -0.045), 0.022, ("head_size",), ("head_size", "ear_size")),
    ("tail1", "root", (-0.10, 0.57, 0.0), 0.045, _BODY, ("tail_girth",)),
    ("tail2", "tail1", (-0.19, 0.55, 0.0), 0.038, ("tail_length",), ("tail_girth",)),
    ("tail3", "tail2", (-0.28, 0.51, 0.0), 0.032, ("tail_length",), ("tail_girth",)),
    ("tail4", "tail3", (-0.36, 0.46, 0.0), 0.027, ("tail_length",), ("tail_girth",)),
    ("tail5", "tail4", (-0.43, 0.41, 0.0), 0.022, ("tail_length",), ("tail_girth",)),
    *_leg("r", 0.085, True),
    *_leg("l", -0.085, True),
    *_leg("r", 0.085, False),
    *_leg("l", -0.085, False),
)
# End sites: (joint that carries them, rest position, radius, length parameters, girth parameters).
SITES = (
    ("head", (0.93, 0.77, 0.0), 0.035, ("head_size", "snout_length"), ("head_size",)),
    ("jaw", (0.89, 0.72, 0.0), 0.026, ("head_size", "snout_length"), ("head_size",)),
    ("ear_r", (0.66, 0.96, 0.07), 0.014, ("head_size", "ear_size"), ("head_size", "ear_size")),
    ("ear_l", (0.66, 0.96, -0.07), 0.014, ("head_size", "ear_size"), ("head_size", "ear_size")),
    ("tail5", (-0.50, 0.37, 0.0), 0.017, ("tail_length",), ("tail_girth",)),
    *[(f"f_paw_{s}", (0.53, 0.02, z), 0.03, ("front_leg_length",), ("leg_girth",)) for s, z in (("r", 0.085), ("l", -0.085))],
    *[(f"h_foot_{s}", (0.03, 0.02, z), 0.03, ("hind_leg_length",), ("leg_girth",)) for s, z in (("r", 0.085), ("l", -0.085))],
)
JOINT_NAMES = tuple(j[0] for j in JOINTS)
NUM_JOINTS = len(JOINTS)
PARENTS = np.array([-1 if j[1] is None else JOINT_NAMES.index(j[1]) for j in JOINTS], dtype=np.int64)
REST_JOINTS = np.array([j[2] for j in JOINTS], dtype=np.float64)  # (J, 3) m

TORSO_WIDTH = 0.8  # torso cross-sections are 80 % as wide as they are tall
SMOOTH_MIN_K = 0.03  # m, blend radius of the smooth union (fillets between bones)
GRID_CELL = 0.01  # m, marching-tetrahedra cell size of the rest template
TRUNCATE = 3 * GRID_CELL  # m, the template's field is exact only this close to the surface
HEAT = 0.3  # bone-heat strength (Baran and Popovic use 1); lower spreads weights wider: less stretch
SKIN_CUTOFF = 1e-4  # weights below this are dropped (keeps far bones from leaking in)
RELAX_ITERATIONS = 10  # tangential smoothing passes after simplification
RELAX_STEP = 0.5  # fraction of the way to the one-ring centroid per pass


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Per-joint axis-angle limits ``(lo, hi)``, each ``(J, 3)`` float64 radians.

    Components are about the rest frame's axes: x (forward: roll / twist of the spine, abduction of
    the legs), y (up: side-to-side yaw), z (to the animal's right: flexion in the sagittal plane). The root
    is free.
    """
    lim = {
        "root": (np.pi, np.pi, np.pi),
        "spine": (0.15, 0.3, 0.3),
        "neck": (0.2, 0.5, 0.5),
        "head": (0.3, 0.5, 0.5),
        "ear": (0.4, 0.4, 0.4),
        "tail": (0.2, 0.6, 0.6),
        "leg_top": (0.25, 0.15, 0.8),
        "leg": (0.1, 0.1, 1.0),
    }
    lo = np.zeros((NUM_JOINTS, 3))
    hi = np.zeros((NUM_JOINTS, 3))
    for j, name in enumerate(JOINT_NAMES):
        if name == "jaw":
            lo[j], hi[j] = (-0.05, -0.05, -0.5), (0.05, 0.05, 0.0)  # opens downwards only
            continue
        if name == "root":
            key = "root"
        elif name.startswith(("f_shoulder", "h_hip")):
            key = "leg_top"
        elif name.startswith(("f_", "h_")):
            key = "leg"
        else:
            key = next(k for k in ("spine", "neck", "head", "ear", "tail") if name.startswith(k))
        hi[j] = lim[key]
        lo[j] = -hi[j]
    return lo, hi


@dataclass(frozen=True)
class _Bones:
    """The capsules of the rest model: one per (parent -> joint) bone and one per (joint -> site)."""

    start_joint: np.ndarray  # (S,) int64 joint at the capsule's start (the joint that moves it)
    end_joint: np.ndarray  # (S,) int64 joint at its end, -1 for a site
    start: np.ndarray  # (S, 3) rest start point (m)
    end: np.ndarray  # (S, 3) rest end point (m)
    r_start: np.ndarray  # (S,) radius at the start (m)
    r_end: np.ndarray  # (S,) radius at the end (m)
    width: np.ndarray  # (S,) z-scale of the cross-section
    length_params: np.ndarray  # (S, B) 0/1: parameters summed into the log length factor
    girth_params: np.ndarray  # (S, B) 0/1: parameters summed into the log girth factor


def _param_mask(names) -> np.ndarray:
    m = np.zeros(len(SHAPE_PARAMS))
    m[_P["size"]] = 1.0
    for n in names:
        m[_P[n]] = 1.0
    return m


def _bones() -> _Bones:
    rows = []
    for j, (name, parent, pos, r, length, girth) in enumerate(JOINTS):
        if parent is None:
            continue
        p = JOINT_NAMES.index(parent)
        # a side branch (leg, tail, ear) starts thin, not with the parent's full torso radius
        r0 = min(JOINTS[p][3], 1.3 * r)
        width = TORSO_WIDTH if name.startswith("spine") else 1.0
        rows.append((p, j, REST_JOINTS[p], np.array(pos), r0, r, width, length, girth))
    for joint, pos, r, length, girth in SITES:
        j = JOINT_NAMES.index(joint)
        rows.append((j, -1, REST_JOINTS[j], np.array(pos), JOINTS[j][3], r, 1.0, length, girth))
    cols = list(zip(*rows))
    return _Bones(
        start_joint=np.array(cols[0], dtype=np.int64),
        end_joint=np.array(cols[1], dtype=np.int64),
        start=np.array(cols[2], dtype=np.float64),
        end=np.array(cols[3], dtype=np.float64),
        r_start=np.array(cols[4], dtype=np.float64),
        r_end=np.array(cols[5], dtype=np.float64),
        width=np.array(cols[6], dtype=np.float64),
        length_params=np.stack([_param_mask(n) for n in cols[7]]),
        girth_params=np.stack([_param_mask(n) for n in cols[8]]),
    )


BONES = _bones()


# --------------------------------------------------------------------------------------------------
# template surface
# --------------------------------------------------------------------------------------------------
def _capsule_coords(points: np.ndarray, bones: _Bones = BONES):
    """Each point in each bone's frame, and its distance to the bone's capsule.

    Args:
        points: ``(P, 3)`` float64 (m).
    Returns:
        t_raw ``(P, S)`` axial parameter (0 at the start, 1 at the end, not clamped), radial
        ``(P, S, 3)`` offset from the bone's (infinite) axis line, sdf ``(P, S)`` distance to the
        tapered capsule's surface (negative inside).
    """
    axis = bones.end - bones.start  # (S, 3)
    length2 = np.einsum("sk,sk->s", axis, axis)
    rel = points[:, None, :] - bones.start[None]  # (P, S, 3)
    t_raw = np.einsum("psk,sk->ps", rel, axis) / length2
    t = np.clip(t_raw, 0.0, 1.0)
    closest = rel - t[..., None] * axis[None]
    # narrower torso: stretch z before measuring, so the cross-section is an ellipse
    scaled = closest.copy()
    scaled[..., 2] /= bones.width[None]
    radius = bones.r_start + t * (bones.r_end - bones.r_start)
    sdf = np.linalg.norm(scaled, axis=-1) - radius
    radial = rel - t_raw[..., None] * axis[None]
    return t_raw, radial, sdf


def _body_sdf_grid(lo: np.ndarray, shape, cell: float, bones: _Bones = BONES, k: float = SMOOTH_MIN_K) -> np.ndarray:
    """Signed distance-like field of the rest body on a regular grid (negative inside).

    The smooth union (Quilez's polynomial smooth minimum, blend radius ``k``) of the bones' tapered
    capsules, truncated at ``TRUNCATE`` above the surface: each bone then only touches the grid nodes in
    its bounding box grown by that much, since farther nodes would be left unchanged by the union.

    Args:
        lo: ``(3,)`` position of node ``(0, 0, 0)`` (m); shape: ``(nx, ny, nz)``; cell: spacing (m).
    Returns:
        ``(nx, ny, nz)`` float64.
    """
    reach = TRUNCATE + k
    d = np.full(tuple(shape), TRUNCATE)
    for s in range(len(bones.start)):
        r = max(bones.r_start[s], bones.r_end[s]) + reach
        box_lo = np.maximum(np.floor((np.minimum(bones.start[s], bones.end[s]) - r - lo) / cell).astype(int), 0)
        box_hi = np.minimum(np.ceil((np.maximum(bones.start[s], bones.end[s]) + r - lo) / cell).astype(int) + 1, shape)
        sub = tuple(slice(a, b) for a, b in zip(box_lo, box_hi))
        axes = [lo[i] + cell * np.arange(box_lo[i], box_hi[i]) for i in range(3)]
        points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # (a, b, c, 3)
        axis = bones.end[s] - bones.start[s]
        rel = points - bones.start[s]
        t = np.clip(rel @ axis / (axis @ axis), 0.0, 1.0)
        off = rel - t[..., None] * axis
        off[..., 2] /= bones.width[s]
        b = np.linalg.norm(off, axis=-1) - (bones.r_start[s] + t * (bones.r_end[s] - bones.r_start[s]))
        a = d[sub]
        h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
        d[sub] = b + (a - b) * h - k * h * (1.0 - h)
    return d


def _relax(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Even out the slivers quadric simplification leaves (:func:`~warpshape.geometry.relax_tangentially`)."""
    return relax_tangentially(vertices, faces, RELAX_ITERATIONS, RELAX_STEP)


def build_template(num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """The rest surface of the mean (dog-like, ``beta = 0``) quadruped.

    Args:
        num_vertices: target vertex count (the result is within a few percent of it).
    Returns:
        vertices ``(V, 3)`` float64 (m, rest frame, not centred) and faces ``(F, 3)`` int64: one closed
        manifold component.
    """
    import fast_simplification
    import trimesh

    pts = np.concatenate([BONES.start, BONES.end])
    rmax = max(BONES.r_start.max(), BONES.r_end.max())
    lo = pts.min(0) - rmax - 3 * GRID_CELL
    hi = pts.max(0) + rmax + 3 * GRID_CELL
    shape = np.ceil((hi - lo) / GRID_CELL).astype(int) + 1
    verts, faces = marching_tetrahedra(_body_sdf_grid(lo, shape, GRID_CELL), lo, GRID_CELL)
    target_faces = 2 * (num_vertices - 2)  # Euler: closed genus-0 surface
    v, f = fast_simplification.simplify(verts, faces, target_count=target_faces)
    mesh = trimesh.Trimesh(v, f, process=True)  # drop unreferenced vertices, keep one per position
    mesh.vertices = _relax(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    if not (mesh.is_watertight and mesh.is_winding_consistent and len(mesh.split(only_watertight=False)) == 1):
        # A bad argument, not a crash: too few vertices cannot hold legs, ears and tail as one surface.
        raise ValueError(
            f"quadruped template: {num_vertices} vertices are too few to keep one closed surface "
            "(use --vertices 500 or more)"
        )
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def skinning_weights(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-vertex bone weights ``(V, S)`` float64, rows summing to 1 (S = bones, see :data:`BONES`).

    Bone heat (:func:`~warpshape.geometry.bone_heat_weights`): each vertex is attached to its nearest
    bone (nearest capsule surface, so a chest vertex belongs to the spine and not to the buried top of a
    leg) with heat ``HEAT / d^2``, ``d`` its distance to that bone's axis, and the weights diffuse over
    the surface.
    """
    t_raw, _, sdf = _capsule_coords(vertices)
    nearest = sdf.argmin(axis=1)
    axis = BONES.end - BONES.start
    t = np.clip(t_raw[np.arange(len(vertices)), nearest], 0.0, 1.0)
    d = np.linalg.norm(vertices - BONES.start[nearest] - t[:, None] * axis[nearest], axis=1)
    return bone_heat_weights(vertices, faces, nearest, d, len(BONES.start), HEAT, SKIN_CUTOFF)


# --------------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------------
class Quadruped:
    """The parametric quadruped: ``(beta, theta) -> vertices``.

    Args:
        num_vertices: target vertex count of the template (default 2500).
        template: ``(rest_vertices, faces)`` from an earlier :func:`build_template` (a cached
            dataset passes it, so the model matches the stored meshes exactly); built if ``None``.

    Attributes:
        faces: ``(F, 3)`` int64 template faces.
        rest_vertices: ``(V, 3)`` float64 template in the rest frame (m).
        bone_weights: ``(V, S)`` float64 per-bone weights (shape blending).
        weights: ``(V, J)`` float64 per-joint skinning weights.
    """

    num_shape_params = len(SHAPE_PARAMS)
    num_joints = NUM_JOINTS

    def __init__(self, num_vertices: int = 2500, template=None):
        if template is None:
            template = build_template(num_vertices)
        self.rest_vertices, self.faces = template
        self.bone_weights = skinning_weights(self.rest_vertices, self.faces)
        owner = np.zeros((len(BONES.start_joint), NUM_JOINTS))
        owner[np.arange(len(BONES.start_joint)), BONES.start_joint] = 1.0
        self.weights = self.bone_weights @ owner  # (V, J)
        # per (vertex, bone): axial parameter and radial offset in the rest bone's frame
        t_raw, self._radial, _ = _capsule_coords(self.rest_vertices)
        self._t = np.clip(t_raw, 0.0, 1.0)
        axis = BONES.end - BONES.start
        self._length = np.linalg.norm(axis, axis=1)  # (S,)
        self._axis = axis / self._length[:, None]
        self._overflow = (t_raw - self._t) * self._length  # (V, S) m beyond the bone's ends

    @property
    def num_vertices(self) -> int:
        return len(self.rest_vertices)

    def shape(self, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rest skeleton and surface of shapes ``beta``.

        Args:
            beta: ``(M, B)`` log-scale shape parameters (:data:`SHAPE_PARAMS`).
        Returns:
            joints ``(M, J, 3)`` and vertices ``(M, V, 3)`` float64, rest pose (m).
        """
        beta = np.asarray(beta, dtype=np.float64).reshape(-1, len(SHAPE_PARAMS))
        length_f = np.exp(beta @ BONES.length_params.T)  # (M, S)
        girth_f = np.exp(beta @ BONES.girth_params.T)  # (M, S)
        size = np.exp(beta[:, _P["size"]])
        joints = np.empty((len(beta), NUM_JOINTS, 3))
        joints[:, 0] = REST_JOINTS[0] * size[:, None]
        bone_of_joint = {int(j): s for s, j in enumerate(BONES.end_joint) if j >= 0}
        for j in range(1, NUM_JOINTS):
            s = bone_of_joint[j]
            joints[:, j] = joints[:, PARENTS[j]] + length_f[:, s, None] * (REST_JOINTS[j] - REST_JOINTS[PARENTS[j]])
        start = joints[:, BONES.start_joint]  # (M, S, 3) shaped bone starts
        # piecewise affine map of each bone: stretch along the clamped axis, scale the radial offset and
        # the part beyond the ends by the girth (so capsule caps grow with girth, not with length)
        along = (self._t * self._length)[None] * length_f[:, None, :]  # (M, V, S)
        mapped = (
            start[:, None]
            + along[..., None] * self._axis[None, None]
            + girth_f[:, None, :, None] * (self._radial[None] + self._overflow[None, ..., None] * self._axis[None, None])
        )  # (M, V, S, 3)
        verts = np.einsum("vs,mvsk->mvk", self.bone_weights, mapped)
        return joints, verts

    def pose(self, joints: np.ndarray, rest: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Linear blend skinning (:func:`~warpshape.datasets.lbs.linear_blend_skinning`).

        Args:
            joints: ``(M, J, 3)`` rest joints; rest: ``(M, V, 3)`` rest vertices; theta: ``(M, J, 3)``
                axis-angle per joint (radians, rest frame).
        Returns:
            ``(M, V, 3)`` float64 posed vertices (not centred).
        """
        R = rodrigues(np.asarray(theta, dtype=np.float64).reshape(len(joints), NUM_JOINTS, 3))  # (M, J, 3, 3)
        return linear_blend_skinning(rest, joints, R, PARENTS, self.weights)

    def generate(self, beta, theta) -> np.ndarray:
        """Meshes for shapes ``beta (M, B)`` and poses ``theta (M, J*3)`` or ``(M, J, 3)``.

        Returns ``(M, V, 3)`` float32, metres, centred per mesh (vertex mean subtracted).
        """
        beta = np.asarray(beta, dtype=np.float64).reshape(-1, len(SHAPE_PARAMS))
        # a dataset repeats each shape over many poses: shape each distinct one once (rows are
        # independent, so the result is the same as shaping every row)
        unique, inverse = np.unique(beta, axis=0, return_inverse=True)
        joints, rest = self.shape(unique)
        v = self.pose(joints[inverse.ravel()], rest[inverse.ravel()], theta)
        v -= v.mean(axis=1, keepdims=True)
        return v.astype(np.float32)

    # ---- sampling -------------------------------------------------------------------------------
    @staticmethod
    def sample_shapes(num: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``num`` shapes, families in turn (cat, dog, horse, cow, hippo, cat, ...).

        Returns beta ``(num, B)`` float64 and family index ``(num,)`` int64.
        """
        means = family_means()
        family = np.arange(num) % len(means)
        noise = np.clip(FAMILY_SPREAD * rng.standard_normal((num, len(SHAPE_PARAMS))), -FAMILY_RANGE, FAMILY_RANGE)
        return means[family] + noise, family.astype(np.int64)

    @staticmethod
    def sample_poses(num: int, rng: np.random.Generator, std: float = 0.2) -> np.ndarray:
        """``num`` poses as 3D-CODED sampled SMAL: root 0, other angles ``std * N(0, 1)``, clipped to
        :func:`joint_limits`. Returns ``(num, J, 3)`` float64 radians."""
        lo, hi = joint_limits()
        theta = np.clip(std * rng.standard_normal((num, NUM_JOINTS, 3)), lo, hi)
        theta[:, 0] = 0.0
        return theta
