"""``humans``, ``hands`` and ``faces``: meshes made with the ``anny`` parametric human model.

`anny <https://pypi.org/project/anny/>`_ (NAVER; Apache-2.0 code, CC0 MakeHuman assets) is an optional
dependency: ``pip install "warpshape[anny]"``. Its first model build is slow and fills a cache of its
own (``$ANNY_CACHE_DIR``, default ``~/.cache/anny``); later builds read that cache.

Subjects are phenotypes (``shape_params``, anny's order: gender, age, muscle, weight, height,
proportions, each in [0, 1]): gender ``U(0, 1)``, age ``U(0.5, 1)`` (adults), the others
``U(0.1, 0.9)``. Poses (``pose_params``) are axis-angle rotations, radians, in each bone's own frame
(anny's ``local-bone`` parameterisation: x = flexion, y = twist along the bone, z = abduction / spread),
for the bones listed in :data:`BODY_JOINTS` / :data:`HAND_JOINTS` in that order; all other bones keep
their rest orientation.

- ``humans``: the full body; each listed angle is drawn from a Beta(2, 2) stretched over its limits
  (most mass mid-range, none beyond the limits), independently, and a body whose parts pass through
  each other is drawn again (:func:`interpenetrating`: anny's own triangle-triangle test between parts of
  the body that share no bone, such as a hand inside the head or a forearm through the chest). Drawn
  independently, about one body in eight had such a penetration, which neither motion capture nor its
  registrations have. Default topology ``notoes_collapse10pc`` (1229 vertices, trains on a CPU);
  ``topology="anny"`` is the full 13718-vertex mesh (any anny topology name works).
- ``hands``: the right hand (1609 vertices). A grasp level ``g ~ U(0, 1)`` per mesh, each finger's flexion
  ``lo + (hi - lo) * clip(g + 0.2 N(0, 1), 0, 1)`` on all its joints (fingers curl together, as real
  hands do), spread at the knuckles Beta(2, 2) over its limits. Closed hands are not redrawn: skinned
  fingers curled into a fist pass into the palm (about half the hands, by :func:`interpenetrating`), and
  redrawing them would leave open hands only.
- ``faces``: the head (``head-noeyes-notongue``, 4200 vertices, one component) x 12 expression classes
  (:data:`EXPRESSIONS`, named after COMA's), each a named set of anny's 52 facial action units ramping
  from neutral to a per-(identity, class) peak ``U(0.7, 1)`` over ``num_poses`` frames, as COMA's
  sequences go from neutral to extreme. ``pose_params`` are the 52 unit activations;
  ``expressions`` the class per mesh, for the leave-one-expression-out protocol.
"""

from __future__ import annotations

import warnings

import numpy as np
from tqdm.auto import tqdm

from .base import DEFAULT_TEST_FRACTION, MeshDataset, cached_arrays, centre, split_dataset

ANNY_VERSION = 2  # bump when the recipes below change (2: humans redraw interpenetrating bodies)
INSTALL_HINT = 'pip install "warpshape[anny]"'

# bone: ((lo_x, lo_y, lo_z), (hi_x, hi_y, hi_z)) radians, anny local-bone frames (measured on anny 0.6:
# +x flexes hips backwards, knees and elbows into flexion, the spine and neck forwards)
BODY_JOINTS = {
    "spine01": ((-0.2, -0.3, -0.2), (0.4, 0.3, 0.2)),
    "spine03": ((-0.3, -0.4, -0.3), (0.5, 0.4, 0.3)),
    "neck01": ((-0.4, -0.6, -0.3), (0.6, 0.6, 0.3)),
    "head": ((-0.4, -0.5, -0.3), (0.4, 0.5, 0.3)),
    "clavicle.L": ((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2)),
    "clavicle.R": ((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2)),
    "upperarm01.L": ((-0.6, -0.5, -0.5), (1.4, 0.5, 1.2)),  # z: abduction (left arm)
    "upperarm01.R": ((-0.6, -0.5, -1.2), (1.4, 0.5, 0.5)),  # mirrored
    "lowerarm01.L": ((0.0, -0.6, 0.0), (2.0, 0.6, 0.0)),
    "lowerarm01.R": ((0.0, -0.6, 0.0), (2.0, 0.6, 0.0)),
    "wrist.L": ((-0.6, 0.0, -0.3), (0.6, 0.0, 0.3)),
    "wrist.R": ((-0.6, 0.0, -0.3), (0.6, 0.0, 0.3)),
    "upperleg01.L": ((-1.2, -0.3, -0.5), (0.3, 0.3, 0.15)),  # x < 0: leg forward; z < 0: outwards
    "upperleg01.R": ((-1.2, -0.3, -0.15), (0.3, 0.3, 0.5)),
    "lowerleg01.L": ((0.0, 0.0, 0.0), (1.6, 0.0, 0.0)),
    "lowerleg01.R": ((0.0, 0.0, 0.0), (1.6, 0.0, 0.0)),
    "foot.L": ((-0.3, 0.0, -0.1), (0.4, 0.0, 0.1)),
    "foot.R": ((-0.3, 0.0, -0.1), (0.4, 0.0, 0.1)),
}
# finger joints of the right hand: (flexion lo, hi) about x; spread (z) limits at the first joint
_FLEX = {1: (-0.2, 1.4), 2: (0.0, 1.6), 3: (0.0, 1.2)}
_THUMB_FLEX = {1: (-0.3, 0.8), 2: (0.0, 0.8), 3: (0.0, 1.0)}
SPREAD = (-0.25, 0.25)
THUMB_SPREAD = (-0.3, 0.5)
HAND_JOINTS = tuple(f"finger{f}-{k}.R" for f in range(1, 6) for k in range(1, 4))
GRASP_NOISE = 0.2

PHENOTYPE_RANGES = {  # U(lo, hi) per phenotype
    "gender": (0.0, 1.0), "age": (0.5, 1.0), "muscle": (0.1, 0.9),
    "weight": (0.1, 0.9), "height": (0.1, 0.9), "proportions": (0.1, 0.9),
}

# COMA's twelve expression classes, each as anny facial action units (ARKit blend-shape names)
EXPRESSIONS = {
    "bareteeth": ("mouthUpperUpLeft", "mouthUpperUpRight", "mouthLowerDownLeft", "mouthLowerDownRight",
                  "mouthStretchLeft", "mouthStretchRight"),
    "cheeks_in": ("mouthPucker", "mouthFunnel", "cheekSquintLeft", "cheekSquintRight"),
    "eyebrow": ("browInnerUp", "browOuterUpLeft", "browOuterUpRight", "eyeWideLeft", "eyeWideRight"),
    "high_smile": ("mouthSmileLeft", "mouthSmileRight", "cheekSquintLeft", "cheekSquintRight",
                   "eyeSquintLeft", "eyeSquintRight"),
    "lips_back": ("mouthStretchLeft", "mouthStretchRight", "mouthDimpleLeft", "mouthDimpleRight"),
    "lips_up": ("mouthUpperUpLeft", "mouthUpperUpRight", "noseSneerLeft", "noseSneerRight"),
    "mouth_down": ("mouthFrownLeft", "mouthFrownRight", "mouthLowerDownLeft", "mouthLowerDownRight"),
    "mouth_extreme": ("jawOpen", "mouthStretchLeft", "mouthStretchRight", "browInnerUp", "eyeWideLeft",
                      "eyeWideRight"),
    "mouth_middle": ("mouthPucker", "mouthRollLower", "mouthRollUpper"),
    "mouth_open": ("jawOpen",),
    "mouth_side": ("mouthLeft", "jawLeft"),
    "mouth_up": ("mouthShrugUpper", "mouthShrugLower", "mouthPressLeft", "mouthPressRight"),
}
PEAK_RANGE = (0.7, 1.0)

_SOURCES = {
    # name: (anny rig, default topology, default sizes, description)
    # humans and hands: 160 subjects, as smal's default (there 144 training subjects did better than 36:
    # docs/learning_curves.md), so a preset costs about what it costs on smal
    "humans": ("anny", "notoes_collapse10pc", dict(num_shapes=160, num_poses=24), "anny full body"),
    "hands": ("anny-hand.R", "hand.R", dict(num_shapes=160, num_poses=24), "anny right hand"),
    "faces": ("makehuman-head", "head-noeyes-notongue", dict(num_shapes=12, num_poses=10), "anny head"),
}
CHUNK = 64


def _anny():
    try:
        import anny
    except ImportError as exc:
        raise ImportError(f"the humans, hands and faces datasets need the anny package: {INSTALL_HINT}") from exc
    return anny


def _build_model(kind: str, topology: str):
    anny = _anny()
    import torch

    rig = _SOURCES[kind][0]
    kwargs = dict(rig=rig, topology=topology, pose_parameterization="local-bone")
    if kind == "faces":
        kwargs["facial_actions"] = "all"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # anny's deprecation notes are not the user's business
        model = anny.Anny(**kwargs)
    if model.template_vertices.dtype != torch.float64:  # float64 inside, so batches round alike
        model = model.to(torch.float64)
    return model


def _joint_arrays(kind: str):
    """Bone names and per-component limits ``(K, 3)`` of the varied bones."""
    if kind == "humans":
        names = tuple(BODY_JOINTS)
        lo = np.array([BODY_JOINTS[n][0] for n in names], dtype=np.float64)
        hi = np.array([BODY_JOINTS[n][1] for n in names], dtype=np.float64)
        return names, lo, hi
    lo = np.zeros((len(HAND_JOINTS), 3))
    hi = np.zeros((len(HAND_JOINTS), 3))
    for i, name in enumerate(HAND_JOINTS):
        finger, k = int(name[6]), int(name[8])
        lo[i, 0], hi[i, 0] = (_THUMB_FLEX if finger == 1 else _FLEX)[k]
        if k == 1:
            lo[i, 2], hi[i, 2] = THUMB_SPREAD if finger == 1 else SPREAD
    return HAND_JOINTS, lo, hi


def _sample_phenotypes(labels, num: int, rng) -> np.ndarray:
    out = np.full((num, len(labels)), 0.5)
    for i, label in enumerate(labels):
        if label in PHENOTYPE_RANGES:
            lo, hi = PHENOTYPE_RANGES[label]
            out[:, i] = rng.uniform(lo, hi, num)
    return out


def _sample_poses(kind: str, num: int, rng) -> np.ndarray:
    """``(num, K, 3)`` float64 radians within the limits (see the module docstring)."""
    _, lo, hi = _joint_arrays(kind)
    if kind == "humans":
        return lo + (hi - lo) * rng.beta(2.0, 2.0, (num,) + lo.shape)
    theta = np.zeros((num,) + lo.shape)
    grasp = rng.uniform(0.0, 1.0, num)
    level = np.clip(grasp[:, None] + GRASP_NOISE * rng.standard_normal((num, 5)), 0.0, 1.0)  # (num, 5)
    finger = np.array([int(n[6]) - 1 for n in HAND_JOINTS])
    theta[..., 0] = lo[:, 0] + (hi[:, 0] - lo[:, 0]) * level[:, finger]
    theta[..., 2] = lo[:, 2] + (hi[:, 2] - lo[:, 2]) * rng.beta(2.0, 2.0, (num, len(HAND_JOINTS)))
    return theta


MAX_REDRAWS = 200  # rounds of redrawing interpenetrating bodies before giving up (one in eight needs one)


class _Collisions:
    """anny's self-interpenetration test on one model (built on first use: it compiles a Warp kernel)."""

    def __init__(self, model):
        from anny.utils.collision import SelfInterpenetrationModule

        self._module = SelfInterpenetrationModule(model)

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        """``(M, V, 3)`` meshes -> ``(M,)`` bool, True where two parts of the body pass through each other."""
        import torch

        return np.array([bool((self._module.detect_self_intersections(torch.as_tensor(v, dtype=torch.float32)) >= 0).any())
                         for v in np.asarray(vertices)], dtype=bool)


def interpenetrating(dataset: MeshDataset) -> np.ndarray:
    """``(N,)`` bool: which meshes of an anny ``humans`` or ``hands`` dataset have a penetration between
    parts of the body that share no bone (anny's ``SelfInterpenetrationModule``, triangle against
    triangle, every skinning bone its own group but the toes, eyes and tongue)."""
    if not isinstance(dataset.generator, _Generator) or dataset.generator.kind == "faces":
        raise ValueError(f"{dataset.name}: interpenetration is tested on anny's posed bodies (humans, hands)")
    return _Collisions(dataset.generator.model)(dataset.vertices)


class _Generator:
    """Builds the anny model on first use (a cached dataset needs none until ``generate``)."""

    def __init__(self, kind: str, topology: str):
        self.kind, self.topology, self._model = kind, topology, None

    @property
    def model(self):
        if self._model is None:
            self._model = _build_model(self.kind, self.topology)
        return self._model

    def __call__(self, shape_params, pose_params) -> np.ndarray:
        import roma
        import torch

        m = self.model
        out = np.empty((len(shape_params), m.template_vertices.shape[0], 3), dtype=np.float32)
        for s in range(0, len(shape_params), CHUNK):
            phen = torch.as_tensor(np.asarray(shape_params[s : s + CHUNK], dtype=np.float64))
            pose = np.asarray(pose_params[s : s + CHUNK], dtype=np.float64)
            kwargs = dict(phenotype_kwargs=phen)
            if self.kind == "faces":
                kwargs["facial_actions"] = torch.as_tensor(pose)
            else:
                names = _joint_arrays(self.kind)[0]
                R = roma.rotvec_to_rotmat(torch.as_tensor(pose.reshape(len(pose), len(names), 3)))
                T = torch.eye(4, dtype=torch.float64).repeat(len(pose), len(names), 1, 1)
                T[..., :3, :3] = R
                kwargs["pose_parameters"] = {n: T[:, i] for i, n in enumerate(names)}
            with torch.no_grad():
                v = m(**kwargs)["vertices"].numpy()
            out[s : s + len(v)] = centre(v)
        return out


def _redraw_interpenetrating(gen, shape_params, pose_params, verts, rng, quiet) -> None:
    """Draw the poses of interpenetrating bodies again, in place, until none is left (each subject keeps
    its shape; the redraws continue ``rng``, so the data stays a function of the seed)."""
    collide = _Collisions(gen.model)
    bad = np.flatnonzero(collide(verts))
    with tqdm(total=len(bad), desc="humans: redrawing interpenetrating bodies", disable=quiet) as bar:
        for _ in range(MAX_REDRAWS):
            if not len(bad):
                return
            pose_params[bad] = _sample_poses("humans", len(bad), rng).reshape(len(bad), -1).astype(np.float32)
            for s in range(0, len(bad), CHUNK):
                rows = bad[s : s + CHUNK]
                verts[rows] = gen(shape_params[rows], pose_params[rows])
            still = collide(verts[bad])
            bar.update(int((~still).sum()))
            bad = bad[still]
    raise RuntimeError(f"humans: {len(bad)} bodies still interpenetrate after {MAX_REDRAWS} redraws of their poses")


def _load(kind: str, split: str, num_shapes, num_poses, topology, seed, test_fraction, cache, quiet) -> MeshDataset:
    _anny()  # fail early, with the install hint
    _, default_topology, sizes, what = _SOURCES[kind]
    topology = default_topology if topology is None else topology
    num_shapes = sizes["num_shapes"] if num_shapes is None else int(num_shapes)
    num_poses = sizes["num_poses"] if num_poses is None else int(num_poses)
    if num_shapes < 2 or num_poses < 2:
        raise ValueError(f"{kind}: need at least 2 subjects and 2 poses, got {num_shapes} x {num_poses}")
    gen = _Generator(kind, topology)
    import anny

    def build():
        with tqdm(total=1, desc=f"{kind}: building the anny model (first time: minutes)", disable=quiet) as bar:
            model = gen.model
            bar.update()
        labels = list(model.phenotype_labels)
        phen = _sample_phenotypes(labels, num_shapes, np.random.default_rng([seed, 1])).astype(np.float32)
        rng = np.random.default_rng([seed, 2])
        arrays = dict(faces=model.get_triangular_faces().numpy().astype(np.int64))
        if kind == "faces":
            au = list(model.facial_action_labels)
            ramp = np.linspace(0.0, 1.0, num_poses)
            rows, classes = [], []
            for _ in range(num_shapes):
                for c, units in enumerate(EXPRESSIONS.values()):
                    peak = rng.uniform(*PEAK_RANGE)
                    w = np.zeros((num_poses, len(au)))
                    w[:, [au.index(u) for u in units]] = (peak * ramp)[:, None]
                    rows.append(w)
                    classes.append(np.full(num_poses, c))
            pose = np.concatenate(rows)
            arrays["expressions"] = np.concatenate(classes).astype(np.int64)
            per_subject = len(EXPRESSIONS) * num_poses
        else:
            pose = _sample_poses(kind, num_shapes * num_poses, rng).reshape(num_shapes * num_poses, -1)
            per_subject = num_poses
        shape_params = np.repeat(phen, per_subject, axis=0)
        pose_params = pose.astype(np.float32)
        verts = np.empty((len(pose_params), model.template_vertices.shape[0], 3), dtype=np.float32)
        with tqdm(total=len(pose_params), desc=f"{kind}: posing", disable=quiet) as bar:
            for s in range(0, len(pose_params), CHUNK):
                verts[s : s + CHUNK] = gen(shape_params[s : s + CHUNK], pose_params[s : s + CHUNK])
                bar.update(len(verts[s : s + CHUNK]))
        if kind == "humans":
            _redraw_interpenetrating(gen, shape_params, pose_params, verts, rng, quiet)
        arrays.update(vertices=verts, subjects=np.repeat(np.arange(num_shapes, dtype=np.int64), per_subject),
                      shape_params=shape_params, pose_params=pose_params, phenotype_labels=np.array(labels))
        return arrays

    key = (ANNY_VERSION, anny.__version__, kind, topology, num_shapes, num_poses, seed)
    a = cached_arrays(f"anny-{kind}", key, build, use_cache=cache)
    per = f"{len(EXPRESSIONS)} expressions x {num_poses} frames" if kind == "faces" else f"{num_poses} poses"
    ds = MeshDataset(
        name=kind,
        description=f"{what} (anny {anny.__version__}, topology {topology}): {num_shapes} phenotypes x {per}, "
                    f"{a['vertices'].shape[1]} vertices",
        vertices=a["vertices"], faces=a["faces"], subjects=a["subjects"],
        shape_params=a["shape_params"], pose_params=a["pose_params"],
        expressions=a.get("expressions"), expression_names=tuple(EXPRESSIONS) if kind == "faces" else (),
        options=dict(num_shapes=num_shapes, num_poses=num_poses, topology=topology, seed=seed,
                     test_fraction=test_fraction, phenotype_labels=[str(s) for s in a["phenotype_labels"]],
                     pose_bones=list(_joint_arrays(kind)[0]) if kind != "faces" else [],
                     ),
        generator=gen,
    )
    return split_dataset(ds, split, test_fraction, seed)


def _loader(kind: str):
    def load(split: str = "train", *, num_shapes: int | None = None, num_poses: int | None = None,
             topology: str | None = None, seed: int = 0, test_fraction: float = DEFAULT_TEST_FRACTION,
             cache: bool = True, quiet: bool | None = None) -> MeshDataset:
        return _load(kind, split, num_shapes, num_poses, topology, seed, test_fraction, cache, quiet)

    load.__name__ = f"load_{kind}"
    load.__doc__ = f"""The ``{kind}`` dataset (see :mod:`warpshape.datasets.anny_sets`).

    Args:
        split: ``"train"``, ``"test"`` or ``"all"`` (by subject).
        num_shapes: subjects (phenotypes; default {_SOURCES[kind][2]['num_shapes']}).
        num_poses: {'frames per expression' if kind == 'faces' else 'poses per subject'} (default {_SOURCES[kind][2]['num_poses']}).
        topology: anny topology (default ``{_SOURCES[kind][1]}``).
        seed, test_fraction, cache, quiet: as for every dataset.

    Raises:
        ImportError: if anny is not installed ({INSTALL_HINT}).
    """
    return load


load_humans = _loader("humans")
load_hands = _loader("hands")
load_faces = _loader("faces")
