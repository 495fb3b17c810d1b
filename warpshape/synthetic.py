"""Synthetic inputs for benchmarks, profiling and tests: closed meshes of exact size, ARAP batches,
anchors, and a timing-only dataset.

None of this is data to learn from; it makes inputs of controlled size that look like a registered
template (varied valences and edge lengths) and proxies that look like decoded meshes.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["ANCHOR_FRACTION", "body_model_arrays", "closed_mesh", "deformed_batch", "random_anchors", "remeshed",
           "smpl_family_parents", "subdivided", "synthetic_dataset", "write_amass_sequence", "write_body_model"]

ANCHOR_FRACTION = 0.05  # share of anchors per sample in the ARAP inputs (training draws 1-10 %)


# --------------------------------------------------------------------------------------------------
def closed_mesh(num_vertices: int = 6890, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A closed, bumpy genus-0 triangle mesh with exactly ``num_vertices`` vertices.

    An icosphere a little finer than needed, bumped and jittered so valences and edge lengths vary as on
    a registered body template, then simplified by quadric collapses (``fast_simplification``) to
    ``F = 2V - 4`` faces. The benchmarks use it too.

    Returns:
        vertices ``(V, 3)`` float64, about 1 unit across; faces ``(2V - 4, 3)`` int64.
    """
    import fast_simplification
    import trimesh

    if num_vertices < 12:
        raise ValueError(f"num_vertices: need at least 12, got {num_vertices}")
    level = max(1, math.ceil(math.log(max(num_vertices - 2, 1) / 10, 4)))
    sphere = trimesh.creation.icosphere(subdivisions=level)
    v = np.asarray(sphere.vertices)
    v = v * (1 + 0.05 * np.sin(5 * v[:, :1]) * np.cos(3 * v[:, 1:2]))
    v = v + 0.002 * np.random.default_rng(seed).standard_normal(v.shape)
    target = 2 * num_vertices - 4  # closed genus 0: F = 2V - 4
    if target >= len(sphere.faces):
        return v, np.asarray(sphere.faces, dtype=np.int64)
    vs, fs = fast_simplification.simplify(
        v.astype(np.float32), np.asarray(sphere.faces, np.int32), target_reduction=1.0 - target / len(sphere.faces)
    )
    return vs.astype(np.float64), fs.astype(np.int64)


def deformed_batch(vertices: np.ndarray, batch: int, seed: int = 0,
                   dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest meshes and ARAP guesses: ``(B, V, 3)`` of ``dtype`` each.

    The rest is the mesh itself; each guess is it bent and twisted by a random amount along its height,
    plus noise of 0.5 % of its size: a proxy that is close to, but not, a rigid motion of the rest.
    """
    g = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(vertices, dtype=dtype).expand(batch, -1, -1).contiguous()
    h = (x[..., 2] - x[..., 2].min()) / (x[..., 2].max() - x[..., 2].min())  # 0..1 along z
    twist = 1.5 * (torch.rand(batch, 1, generator=g, dtype=dtype) - 0.5) * h
    bend = 0.8 * (torch.rand(batch, 1, generator=g, dtype=dtype) - 0.5) * h
    y = x.clone()
    c, s = torch.cos(twist), torch.sin(twist)
    y[..., 0], y[..., 1] = c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]
    c, s = torch.cos(bend), torch.sin(bend)
    y0, y2 = y[..., 0].clone(), y[..., 2].clone()
    y[..., 0], y[..., 2] = c * y0 + s * y2, -s * y0 + c * y2
    y += 0.005 * torch.randn(y.shape, generator=g, dtype=dtype)
    return x, y


def random_anchors(batch: int, num_vertices: int, fraction: float = ANCHOR_FRACTION, seed: int = 0) -> torch.Tensor:
    """``(B, K)`` int64 anchors, ``K = max(1, round(fraction V))`` distinct vertices per sample."""
    g = torch.Generator().manual_seed(seed)
    k = max(1, int(round(fraction * num_vertices)))
    return torch.rand((batch, num_vertices), generator=g).argsort(dim=1)[:, :k]


def synthetic_dataset(vertices: np.ndarray, faces: np.ndarray, subjects: int, poses: int, seed: int = 0):
    """A :class:`~warpshape.datasets.MeshDataset` of ``subjects x poses`` meshes on one template.

    Subject ``s`` is the template scaled per axis (its "shape"), pose ``p`` a bend and twist along z (as in
    :func:`deformed_batch`). Meshes are float32, centred; enough for timing a training step, not for
    learning anything.
    """
    from warpshape.datasets import MeshDataset

    rng = np.random.default_rng(seed)
    out = np.empty((subjects * poses, len(vertices), 3), dtype=np.float32)
    for s in range(subjects):
        shaped = vertices * rng.uniform(0.8, 1.2, size=3)
        _, posed = deformed_batch(shaped, poses, seed=seed + 1 + s)
        out[s * poses : (s + 1) * poses] = posed.numpy()
    out -= out.mean(axis=1, keepdims=True)
    return MeshDataset(
        name="synthetic",
        description=f"{subjects} scaled copies of a closed {len(vertices)}-vertex mesh x {poses} bends/twists",
        vertices=out,
        faces=np.asarray(faces, dtype=np.int64),
        subjects=np.repeat(np.arange(subjects, dtype=np.int64), poses),
        split="train",
        options={"subjects": subjects, "poses": poses, "vertices": len(vertices), "seed": seed},
    )


# --------------------------------------------------------------------------------------------------
# SMPL-family model files and AMASS sequences of the real structure, with made-up contents
# --------------------------------------------------------------------------------------------------
# SMPL's 24 joints; SMPL+H keeps its first 22 (to the wrists) and adds 15 per hand; SMPL-X puts the jaw
# and eyes (children of the head, 15) before the hands.
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
REAL_VERTICES = {"smpl": 6890, "smplh": 6890, "smplx": 10475, "mano": 778}
REAL_BETAS = {"smpl": 10, "smplh": 16, "smplx": 400, "mano": 10}


def _hand(wrist: int, first: int) -> list[int]:
    """Five fingers of three joints each, every finger's first joint a child of the wrist."""
    return [p for f in range(5) for p in (wrist, first + 3 * f, first + 3 * f + 1)]


def smpl_family_parents(kind: str) -> np.ndarray:
    """``(J,)`` int64 parents of the real kinematic tree of ``kind`` (smpl, smplh, smplx, mano)."""
    body = list(SMPL_PARENTS[:22])
    parents = {
        "smpl": list(SMPL_PARENTS),
        "smplh": body + _hand(20, 22) + _hand(21, 37),
        "smplx": body + [15, 15, 15] + _hand(20, 25) + _hand(21, 40),
        "mano": [-1] + _hand(0, 1),
    }[kind]
    return np.array(parents, dtype=np.int64)


def body_model_arrays(kind: str = "smplh", num_vertices: int | None = None, num_betas: int | None = None,
                      seed: int = 0, hand_poses: int = 64) -> dict:
    """The arrays of an SMPL-family model file of ``kind``, keys, shapes and dtypes as the real files
    have them, with made-up contents: a closed ``num_vertices`` mesh (default the real count), joints
    inside it along the real kinematic tree, skinning weights falling off with the distance to each
    joint, a joint regressor over each joint's nearest vertices, smooth shape blend shapes and small
    pose correctives, (SMPL+H, SMPL-X, MANO) a hand-pose PCA with ``hand_poses`` training coefficients,
    and (SMPL-X) facial landmarks; SMPL-X's ``num_betas`` columns are its shape and expression
    directions together, as its files pack them (default 400: v1.1's 300 + 100).

    Returns:
        ``{name: array}`` (metres), ready for :func:`write_body_model`.
    """
    rng = np.random.default_rng([seed, 41])
    v, f = closed_mesh(num_vertices or REAL_VERTICES[kind])  # one topology for every seed (gender)
    v = v * np.array([0.35, 0.85, 0.2]) * rng.uniform(0.95, 1.05, 3)  # about a body's proportions, metres
    parents = smpl_family_parents(kind)
    J = len(parents)
    num_betas = num_betas or REAL_BETAS[kind]
    anchors = v[rng.choice(len(v), J, replace=False)]
    joints = 0.6 * anchors
    d2 = ((v[:, None] - joints[None]) ** 2).sum(-1)
    weights = np.exp(-(d2 - d2.min(axis=1, keepdims=True)) / 0.01)
    weights /= weights.sum(axis=1, keepdims=True)
    near = np.argsort(((v[None] - anchors[:, None]) ** 2).sum(-1), axis=1)[:, :8]
    J_regressor = np.zeros((J, len(v)))
    np.put_along_axis(J_regressor, near, rng.random(near.shape) + 0.5, axis=1)
    J_regressor /= J_regressor.sum(axis=1, keepdims=True)
    fields = rng.standard_normal((num_betas, 4, 3))  # smooth: linear fields of the position, per component
    shapedirs = 0.02 * np.einsum("bkc,vk->vcb", fields, np.concatenate([v, np.ones((len(v), 1))], axis=1))
    posedirs = 2e-3 * rng.standard_normal((len(v), 3, 9 * (J - 1)))
    kintree = np.stack([np.where(parents < 0, 2**32 - 1, parents), np.arange(J)]).astype(np.int64)
    out = dict(v_template=v, f=f.astype(np.uint32), shapedirs=shapedirs, posedirs=posedirs, J_regressor=J_regressor,
               weights=weights, kintree_table=kintree, J=J_regressor @ v, bs_style=np.array("lbs"),
               bs_type=np.array("lrotmin"))

    def pca():
        components = np.linalg.qr(rng.standard_normal((45, 45)))[0].T
        coeffs = rng.standard_normal((hand_poses, 45)) * np.linspace(0.8, 0.05, 45)
        return components, 0.1 * rng.standard_normal(45), coeffs

    if kind == "mano":
        out["hands_components"], out["hands_mean"], out["hands_coeffs"] = pca()
    elif kind in ("smplh", "smplx"):
        for side in "lr":
            out[f"hands_components{side}"], out[f"hands_mean{side}"], out[f"hands_coeffs{side}"] = pca()
    if kind == "smplx":  # the facial landmarks' triangles and barycentric coordinates (51 static, 79 x 17 dynamic)
        bary = lambda *shape: (lambda w: w / w.sum(-1, keepdims=True))(rng.random(shape + (3,)) + 0.1)  # noqa: E731
        out.update(lmk_faces_idx=rng.integers(0, len(f), 51).astype(np.int64), lmk_bary_coords=bary(51),
                   dynamic_lmk_faces_idx=rng.integers(0, len(f), (79, 17)).astype(np.int64),
                   dynamic_lmk_bary_coords=bary(79, 17))
    return out


def write_body_model(path, arrays: dict, chumpy=None) -> None:
    """Write ``arrays`` as a model file: ``.npz`` (as AMASS ships SMPL+H) or a protocol-2 ``.pkl`` whose
    ``J_regressor`` is a ``scipy.sparse`` matrix, as in the released pickles; ``chumpy``, a class, wraps
    ``v_template``, ``shapedirs``, ``posedirs`` and ``weights`` in it (for the pickles that hold chumpy
    objects)."""
    import pickle
    from pathlib import Path

    import scipy.sparse as sp

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npz":
        np.savez(path, **arrays)
        return
    data = dict(arrays)
    data["J_regressor"] = sp.csc_matrix(data["J_regressor"])
    for k in ("bs_style", "bs_type"):
        data[k] = str(data[k])
    if chumpy is not None:
        for k in ("v_template", "shapedirs", "posedirs", "weights"):
            data[k] = chumpy(data[k])
    path.write_bytes(pickle.dumps(data, protocol=2))


def write_amass_sequence(path, num_frames: int, gender: str = "male", layout: str = "smplh", seed: int = 0,
                         betas=None, pose_std: float = 0.3) -> dict:
    """One AMASS sequence file with the keys of the ``layout`` release (``"smplh"``: ``*_poses.npz``
    with ``poses (T, 156)``, ``dmpls``, ``mocap_framerate``; ``"smplx"``: ``*_stageii.npz`` with
    ``poses (T, 165)``, ``surface_model_type``, ``mocap_frame_rate`` and the per-part poses), smooth
    random motion of ``pose_std`` radians, a random root orientation and translation. Stored
    uncompressed, as AMASS's are. Returns the arrays written."""
    from pathlib import Path

    rng = np.random.default_rng([seed, 43])
    width = {"smplh": 156, "smplx": 165}[layout]
    t = np.linspace(0, 2 * np.pi, num_frames)[:, None]
    phase, speed = rng.uniform(0, 2 * np.pi, width), rng.uniform(0.5, 2, width)
    poses = pose_std * np.sin(speed * t + phase) * rng.uniform(0.3, 1, width)
    poses[:, :3] = rng.uniform(-np.pi, np.pi, 3)  # the global orientation, removed by the reader
    betas = rng.standard_normal(16) if betas is None else np.asarray(betas, dtype=np.float64)
    arrays = dict(poses=poses, betas=betas, trans=rng.standard_normal((num_frames, 3)), gender=np.array(gender))
    if layout == "smplh":
        arrays.update(mocap_framerate=np.array(120.0), dmpls=np.zeros((num_frames, 8)))
    else:
        arrays.update(surface_model_type=np.array("smplx"), mocap_frame_rate=np.array(120.0),
                      root_orient=poses[:, :3], pose_body=poses[:, 3:66], pose_jaw=poses[:, 66:69],
                      pose_eye=poses[:, 69:75], pose_hand=poses[:, 75:])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return arrays


def _shuffled_noisy(vertices: np.ndarray, faces: np.ndarray, noise: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Vertices in a random order (faces renumbered to match) plus Gaussian noise of std ``noise``."""
    perm = rng.permutation(len(vertices))
    inverse = np.argsort(perm)
    v = vertices[perm] + rng.normal(0.0, noise, (len(vertices), 3))
    return v, inverse[faces]


def _simplified(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric simplification to about ``target_faces`` faces, without the fins it can leave where a thin
    part collapses (a face and its reverse on the same three vertices, or more faces on one edge: edges
    that are not manifold), whose faces are removed as a user would repair them, nor the vertices no
    face uses any more."""
    import fast_simplification

    vs, fs = fast_simplification.simplify(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                                          target_count=int(target_faces))
    while True:  # removing a fin can leave another edge with too many faces only where fins touch
        e = np.sort(np.concatenate([fs[:, [0, 1]], fs[:, [1, 2]], fs[:, [2, 0]]]), axis=1)
        _, inverse, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        bad = (counts[inverse.reshape(-1)] > 2).reshape(3, -1).any(axis=0)
        if not bad.any():
            break
        fs = fs[~bad]
    used = np.unique(fs)
    renumber = np.full(len(vs), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    return vs[used], renumber[fs]


def remeshed(vertices: np.ndarray, faces: np.ndarray, seed: int = 0, reduction: float = 0.5,
             noise: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """A mesh of another topology over the same surface: what a registration is tested on.

    Quadric simplification (``fast_simplification``) to ``1 - reduction`` of the faces (the fins it can
    leave removed, see :func:`_simplified`), the vertices shuffled, and Gaussian noise of std ``noise``
    (the vertices' units) added per coordinate.

    Args:
        vertices: ``(V, 3)``; faces: ``(F, 3)`` int, a manifold mesh.

    Returns:
        vertices ``(N, 3)`` float32, faces ``(M, 3)`` int64, a manifold mesh (boundaries where fins were).
    """
    rng = np.random.default_rng([seed, 41])
    v, f = _simplified(vertices, faces, round((1.0 - float(reduction)) * len(faces)))
    v, f = _shuffled_noisy(v, f, noise, rng)
    return v.astype(np.float32), f.astype(np.int64)


def subdivided(vertices: np.ndarray, faces: np.ndarray, num_vertices: int = 10_000, seed: int = 0,
               noise: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """A finer mesh over the same surface, of about ``num_vertices`` vertices: midpoint subdivision (each
    face into four) until it has more, quadric simplification down to ``2 num_vertices - 4`` faces (a
    closed genus-0 mesh of that many vertices), then shuffled, with Gaussian noise of std ``noise``.

    Returns:
        vertices ``(N, 3)`` float32, faces ``(M, 3)`` int64.
    """
    import trimesh

    rng = np.random.default_rng([seed, 43])
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    while len(v) < num_vertices:
        v, f = trimesh.remesh.subdivide(v, f)
    v, f = _simplified(v, f, 2 * num_vertices - 4)
    v, f = _shuffled_noisy(v, f, noise, rng)
    return v.astype(np.float32), f.astype(np.int64)
