"""The ``mano`` dataset: MANO hands (Romero et al., SIGGRAPH Asia 2017) as the paper trains on them, right
hands and mirrored left hands.

Files (registered downloads from mano.is.tue.mpg.de, never shipped with warpshape): ``MANO_RIGHT.pkl``
(``model=``) and optionally ``MANO_LEFT.pkl`` (``left_model=``), read without chumpy
(:mod:`.body_model`): 778 vertices, 16 joints, ``shapedirs (778, 3, 10)``, ``posedirs``, and the pose PCA
``hands_components (45, 45)``, ``hands_mean (45,)``, ``hands_coeffs (K, 45)`` (the coefficients of the
registered training poses).

MANO's training set has fewer than 2,000 poses, so, as the paper does, it is augmented by Gaussian draws:
each subject is a shape ``beta ~ N(0, I)`` over the model's shape components (MANO's prior); of its
``num_poses`` poses, even ones are training poses (rows of ``hands_coeffs`` drawn uniformly), odd ones
draws from ``N(mean, cov)`` of those coefficients. A pose's 45 joint angles are
``hands_mean + coeffs @ hands_components`` (MANO's own convention), the global orientation 0. With a left
model, odd subjects are left hands: their poses drawn from the left model's own pose PCA, posed by the
left model, then mirrored in x, so that every mesh is a right hand of the right model's topology.

Parameters: ``shape_params (N, B + 1)`` (the betas, then the side: 0 right, 1 left; ``model_index_columns``
1), ``pose_params (N, 48)`` (axis-angle of the root and the 15 hand joints). Every pose is kept in the
right hand's frame: a left hand's pose, drawn in the left model's frame, is stored mirrored (each joint's
axis-angle ``(x, y, z) -> (x, -y, -z)``) and mirrored back when the left model poses it
(:class:`~.parametric.ModelMeshes`). So one pose row is one pose of either hand: ``generate(shape of a
left hand, pose of a right hand)`` is the left hand's shape, made a right hand, in that pose, as Table 1's
pairs across sides need, and retrieval compares the poses of both sides in one frame.
:attr:`MeshDataset.vertices` makes the meshes on demand.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import DEFAULT_TEST_FRACTION, MeshDataset, check_integer, split_dataset
from .body_model import REGISTERED_AT, BodyModel, read_model_file
from .parametric import ModelMeshes

SIDES = ("right", "left")
NUM_SHAPES, NUM_POSES = 100, 64


def read_mano(path, side: str = "right") -> BodyModel:
    """A MANO model file as a :class:`~.body_model.BodyModel` with its pose PCA.

    Raises:
        ValueError: naming the file: missing (and where it is registered for), not a 16-joint model, or
            without ``hands_components`` / ``hands_coeffs``.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise ValueError(f"{path}: no such file; MANO (MANO_RIGHT.pkl, MANO_LEFT.pkl) is a registered download from "
                         f"{REGISTERED_AT['mano']}")
    d = read_model_file(path, "mano")
    for key in ("hands_components", "hands_coeffs"):
        if key not in d:
            raise ValueError(f"{path}: no {key!r}; not a MANO {side}-hand model file (MANO_{side.upper()}.pkl "
                             f"from {REGISTERED_AT['mano']})")
    model = BodyModel(path, kind="mano", arrays=d)
    if model.num_joints != 16:
        raise ValueError(f"{path}: {model.num_joints} joints; a MANO hand has 16")
    hands = 3 * (model.num_joints - 1)
    if model.hands_components.shape != (hands, hands) or model.hands_coeffs.ndim != 2 \
            or model.hands_coeffs.shape[1] > hands or len(model.hands_coeffs) < 2:
        raise ValueError(f"{path}: hands_components {model.hands_components.shape} / hands_coeffs "
                         f"{model.hands_coeffs.shape}: expected ({hands}, {hands}) and (K >= 2, <= {hands})")
    if model.hands_mean is None:
        model.hands_mean = np.zeros(hands)
    return model


def _fix_left_shapedirs(left: BodyModel, right: BodyModel) -> None:
    """As released, MANO_LEFT.pkl's x shape directions equal the right hand's instead of being their
    mirror: where they do, mirror them, so that a mirrored left hand of a shape is that shape's right
    hand."""
    if left.shapedirs.shape == right.shapedirs.shape and np.abs(left.shapedirs[:, 0] - right.shapedirs[:, 0]).sum() < 1:
        left.shapedirs = left.shapedirs.copy()
        left.shapedirs[:, 0] *= -1


def pca_pose(model: BodyModel, coeffs) -> np.ndarray:
    """MANO's pose of PCA coefficients: ``hands_mean + coeffs @ hands_components[:K]`` for the 15 hand
    joints, the root 0 (what smplx's MANO computes with ``use_pca=True, flat_hand_mean=False``).

    Args:
        model: a MANO model (:func:`read_mano`); coeffs: ``(M, K)`` coefficients, ``K <= 45``.

    Returns:
        ``(M, 48)`` float64 axis-angle (radians) in ``model``'s own frame.
    """
    c = np.asarray(coeffs, dtype=np.float64)
    pose = np.zeros((len(c), 3 * model.num_joints))
    pose[:, 3:] = model.hands_mean + c @ model.hands_components[: c.shape[1]]
    return pose


def _poses(model: BodyModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 48)`` float64 axis-angle in ``model``'s own frame: training poses at even rows, draws of
    their Gaussian at odd rows."""
    coeffs = model.hands_coeffs
    k = coeffs.shape[1]
    c = np.empty((n, k))
    c[0::2] = coeffs[rng.integers(0, len(coeffs), (n + 1) // 2)]
    c[1::2] = rng.multivariate_normal(coeffs.mean(axis=0), np.cov(coeffs, rowvar=False), n // 2, method="eigh")
    return pca_pose(model, c)


def load_mano(
    split: str = "train",
    *,
    model: str | None = None,
    left_model: str | None = None,
    num_shapes: int = NUM_SHAPES,
    num_poses: int = NUM_POSES,
    seed: int = 0,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    cache: bool = True,
    quiet: bool | None = None,
) -> MeshDataset:
    """The ``mano`` dataset (see the module docstring).

    Args:
        split: ``"train"``, ``"test"`` or ``"all"``; by subject (:func:`~.base.held_out_subjects`).
        model: ``MANO_RIGHT.pkl``.
        left_model: ``MANO_LEFT.pkl``, or ``None`` for right hands only.
        num_shapes: subjects (left and right in turn with a left model).
        num_poses: poses per subject.
        seed: seeds the shapes, poses and split.
        test_fraction: share of subjects held out.
        cache, quiet: accepted as by every source; the parameters are drawn in moments and the meshes
            made on demand, so nothing is cached.
    """
    if model is None:
        raise ValueError(f"mano: needs model= (--mano-model: MANO_RIGHT.pkl, a registered download from "
                         f"{REGISTERED_AT['mano']})")
    num_shapes = check_integer("mano", "num_shapes", num_shapes, 2)
    num_poses = check_integer("mano", "num_poses", num_poses, 2)
    right = read_mano(model, "right")
    models, mirror = [right], [False]
    if left_model is not None:
        left = read_mano(left_model, "left")
        # the same triangles (MANO_LEFT.pkl keeps the right hand's winding, which mirroring makes outward again)
        if left.num_vertices != right.num_vertices or not np.array_equal(np.sort(left.faces, 1), np.sort(right.faces, 1)):
            raise ValueError(f"{left_model}: its topology differs from {model}'s; expected MANO's left and right hands")
        _fix_left_shapedirs(left, right)
        models.append(left)
        mirror.append(True)
    side = np.arange(num_shapes) % len(models)
    beta = np.random.default_rng([seed, 1]).standard_normal((num_shapes, right.num_betas))
    rng = np.random.default_rng([seed, 2])
    # in the right hand's frame: a left hand's pose (the left model's PCA) mirrored, per joint
    flip = np.tile([1.0, -1.0, -1.0], right.num_joints)
    pose = np.concatenate([_poses(models[s], num_poses, rng) * (flip if mirror[s] else 1.0) for s in side])
    shape_params = np.repeat(np.concatenate([beta, side[:, None]], axis=1), num_poses, axis=0).astype(np.float32)
    meshes = ModelMeshes(models, shape_params, pose.astype(np.float32), mirror)
    hands = "right hands and mirrored left hands in turn" if left_model is not None else "right hands"
    ds = MeshDataset(
        name="mano",
        description=(f"MANO ({Path(model).name}{', ' + Path(left_model).name if left_model else ''}): {num_shapes} "
                     f"shapes ({hands}) x {num_poses} poses, half the model's registered training poses and half "
                     f"Gaussian draws of them, {right.num_vertices} vertices"),
        vertices=meshes, faces=right.faces, subjects=np.repeat(np.arange(num_shapes, dtype=np.int64), num_poses),
        shape_params=shape_params, pose_params=meshes.pose_params, model_index_columns=1,
        families=np.repeat(side.astype(np.int64), num_poses) if left_model is not None else None,
        family_names=SIDES if left_model is not None else (),
        options=dict(model=str(Path(model).expanduser().resolve()),
                     left_model=None if left_model is None else str(Path(left_model).expanduser().resolve()),
                     num_shapes=num_shapes, num_poses=num_poses, seed=seed, test_fraction=test_fraction),
        generator=lambda b, t: meshes.make(b, t).numpy(),
    )
    return split_dataset(ds, split, test_fraction, seed)
