"""The ``smal`` dataset: animals in random poses, as the paper's SMAL set (100 shapes x 160 poses).

With the real SMAL model (``smal_model=`` / ``$WARPSHAPE_SMAL_MODEL``), meshes come from SMAL itself:
shapes drawn from the five family clusters of ``smal_CVPR2017_data.pkl`` (``N(mean_f, cov_f)``, families
in turn; without that file ``beta ~ N(0, I)``), poses as 3D-CODED made them (root 0, other axis-angle
components ``0.2 N(0, 1)``). Without it, meshes come from warpshape's own quadruped
(:mod:`warpshape.datasets.quadruped`), which is SMAL-like but is not SMAL; the dataset says so in its
``name`` and ``description``.

Subject ``s`` owns meshes ``s * num_poses ... (s + 1) * num_poses - 1``; every mesh has its own pose.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .base import DEFAULT_TEST_FRACTION, MeshDataset, cached_arrays, split_dataset
from .quadruped import SHAPE_PARAMS, Quadruped
from .smal_model import ENV_MODEL

QUADRUPED_VERSION = 1  # bump when the quadruped model changes, so old caches are not reused
PRESETS = {
    # sized for a laptop CPU. 160 subjects rather than 40: on 36 training subjects the held-out error
    # was worse at the same steps, and 16 held-out subjects (not 4) make a steadier test split
    # (docs/learning_curves.md); the meshes are made once and cached
    "small": dict(num_shapes=160, num_poses=24, vertices=2500),
    # the paper's SMAL set: 100 shapes x 160 poses; SMAL's own template has 3889 vertices
    "paper": dict(num_shapes=100, num_poses=160, vertices=3889),
}
DEFAULT_PRESET = "small"
POSE_STD = 0.2  # 3D-CODED's SMAL recipe
CHUNK = 64  # meshes generated per step (bounds the temporaries to ~100 MB)


def _chunked(generate, shape_params, pose_params, desc=None, quiet=None) -> np.ndarray:
    """Run ``generate`` over chunks of rows; returns ``(M, V, 3)`` float32 (filled in place, so the
    paper-sized set needs its 0.75 GB once, not twice). A progress bar (``tqdm``) shows under ``desc``
    unless ``desc`` is None or ``quiet`` is True; ``quiet=None``: only on a terminal or in a notebook."""
    out = None
    with tqdm(total=len(shape_params), desc=desc, disable=True if desc is None else quiet) as bar:
        for s in range(0, len(shape_params), CHUNK):
            chunk = generate(shape_params[s : s + CHUNK], pose_params[s : s + CHUNK])
            if out is None:
                out = np.empty((len(shape_params),) + chunk.shape[1:], dtype=np.float32)
            out[s : s + len(chunk)] = chunk
            bar.update(len(chunk))
    return out


def load_smal(
    split: str = "train",
    *,
    preset: str | None = None,
    num_shapes: int | None = None,
    num_poses: int | None = None,
    vertices: int | None = None,
    seed: int = 0,
    pose_std: float = POSE_STD,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    smal_model: str | os.PathLike | None = None,
    smal_data: str | os.PathLike | None = None,
    cache: bool = True,
    quiet: bool | None = None,
) -> MeshDataset:
    """The ``smal`` dataset (see the module docstring).

    Args:
        split: ``"train"``, ``"test"`` or ``"all"``; by subject (see :func:`~.base.held_out_subjects`).
        preset: ``"small"`` (default: 160 shapes x 24 poses, 2500 vertices) or ``"paper"`` (100 x 160,
            3889 vertices); ``num_shapes``, ``num_poses``, ``vertices`` override it.
        num_shapes: number of subjects (shapes), families in turn.
        num_poses: poses per subject.
        vertices: template vertex count of the quadruped (ignored for real SMAL, which has its own).
        seed: seeds shapes, poses and the split.
        pose_std: std of the non-root axis-angle components (radians).
        test_fraction: share of subjects held out for ``"test"``.
        smal_model: path to ``smal_CVPR2017.pkl``; default ``$WARPSHAPE_SMAL_MODEL`` (:data:`.smal_model.ENV_MODEL`);
            unset = quadruped.
        smal_data: path to ``smal_CVPR2017_data.pkl``; default: beside the model file, if there.
        cache: read and write the on-disk cache.
        quiet: progress bars: ``None`` = only on a terminal (or in a notebook), ``True`` never, ``False`` always.
    """
    preset = DEFAULT_PRESET if preset is None else preset
    if preset not in PRESETS:
        raise ValueError(f"smal: unknown preset {preset!r} (one of {', '.join(PRESETS)})")
    p = dict(PRESETS[preset])
    for k, v in (("num_shapes", num_shapes), ("num_poses", num_poses), ("vertices", vertices)):
        if v is not None:
            p[k] = int(v)
    if p["num_shapes"] < 2 or p["num_poses"] < 2:
        raise ValueError(f"smal: need at least 2 shapes and 2 poses, got {p['num_shapes']} x {p['num_poses']}")
    if p["vertices"] < 4:
        raise ValueError(f"smal: vertices must be >= 4 (a closed template), got {p['vertices']}")
    if (isinstance(pose_std, (bool, np.bool_)) or not isinstance(pose_std, numbers.Real)
            or not (math.isfinite(pose_std) and pose_std > 0)):
        raise ValueError(f"smal: pose_std must be a finite number of radians > 0, got {pose_std!r}")
    pose_std = float(pose_std)
    smal_model = smal_model if smal_model is not None else os.environ.get(ENV_MODEL) or None
    if smal_model is not None:
        ds = _real_smal(p["num_shapes"], p["num_poses"], seed, pose_std, Path(smal_model), smal_data, cache, quiet)
    else:
        ds = _quadruped(p["num_shapes"], p["num_poses"], p["vertices"], seed, pose_std, cache, quiet)
    ds.options = dict(preset=preset, **p, seed=seed, pose_std=pose_std, test_fraction=test_fraction,
                      smal_model=None if smal_model is None else str(smal_model),
                      smal_data=None if smal_data is None else str(smal_data))
    return split_dataset(ds, split, test_fraction, seed)


def _check_size(num_shapes: int, num_poses: int, num_vertices: int) -> None:
    """Refuse, before anything is made, data that would not fit in memory (float32 meshes, made and kept)."""
    from ..resources import format_bytes, memory_bytes

    need = 2 * num_shapes * num_poses * num_vertices * 3 * 4
    have = memory_bytes()
    if have is not None and need > have:
        raise ValueError(f"smal: {num_shapes} shapes x {num_poses} poses of {num_vertices} vertices would need "
                         f"{format_bytes(need)} to make, more than this machine's memory ({format_bytes(have)}); "
                         "ask for fewer shapes, poses or vertices")


def _quadruped(num_shapes, num_poses, vertices, seed, pose_std, cache, quiet) -> MeshDataset:
    from .quadruped import FAMILIES

    _check_size(num_shapes, num_poses, vertices)

    def build():
        with tqdm(total=1, desc="smal-quadruped: template", disable=quiet) as bar:
            model = Quadruped(vertices)
            bar.update()
        # separate streams, so that changing the number of poses keeps the shapes and vice versa
        beta, family = Quadruped.sample_shapes(num_shapes, np.random.default_rng([seed, 1]))
        n = num_shapes * num_poses
        theta = Quadruped.sample_poses(n, np.random.default_rng([seed, 2]), pose_std).reshape(n, -1)
        # parameters are stored as float32: make the meshes from exactly the stored values
        shape_params = np.repeat(beta.astype(np.float32), num_poses, axis=0)
        pose_params = theta.astype(np.float32)
        verts = _chunked(model.generate, shape_params, pose_params, "smal-quadruped: posing", quiet)
        return dict(vertices=verts, faces=model.faces, rest_vertices=model.rest_vertices,
                    subjects=np.repeat(np.arange(num_shapes, dtype=np.int64), num_poses),
                    families=np.repeat(family, num_poses), shape_params=shape_params, pose_params=pose_params)

    key = (QUADRUPED_VERSION, num_shapes, num_poses, vertices, seed, pose_std)
    a = cached_arrays("smal-quadruped", key, build, use_cache=cache)
    model = Quadruped(template=(a["rest_vertices"], a["faces"]))
    return MeshDataset(
        name="smal-quadruped",
        description=(
            f"warpshape quadruped (SMAL-like stand-in, not SMAL): {num_shapes} shapes from "
            f"{len(FAMILIES)} families ({', '.join(FAMILIES)}-like) x {num_poses} random poses, "
            f"{model.num_vertices} vertices, {Quadruped.num_joints} joints, {len(SHAPE_PARAMS)} shape parameters"
        ),
        vertices=a["vertices"], faces=a["faces"], subjects=a["subjects"],
        shape_params=a["shape_params"], pose_params=a["pose_params"],
        families=a["families"], family_names=tuple(FAMILIES),
        generator=lambda b, t: _chunked(model.generate, b, t),
    )


def _real_smal(num_shapes, num_poses, seed, pose_std, model_path, data_path, cache, quiet) -> MeshDataset:
    from .smal_model import DATA_FILE, SMAL_FAMILIES, SMALModel, load_family_clusters

    model_path = model_path.expanduser()
    if data_path is None and (model_path.parent / DATA_FILE).is_file():
        data_path = model_path.parent / DATA_FILE
    data_path = None if data_path is None else Path(data_path).expanduser()
    files = [model_path] + ([data_path] if data_path is not None else [])
    for f in files:
        if not f.is_file():
            raise ValueError(
                f"{f}: no such file. The SMAL model is a registered download from https://smal.is.tue.mpg.de "
                "(smal_CVPR2017.pkl, optionally smal_CVPR2017_data.pkl beside it); unset --smal-model / "
                "WARPSHAPE_SMAL_MODEL to use warpshape's own quadruped instead."
            )
    model = SMALModel(model_path)
    _check_size(num_shapes, num_poses, len(model.v_template))
    stamp = [(str(f.resolve()), f.stat().st_mtime_ns, f.stat().st_size) for f in files]

    def build():
        rng = np.random.default_rng([seed, 1])
        if data_path is not None:
            means, cov = load_family_clusters(data_path)
            family = np.arange(num_shapes) % len(means)
            beta = np.stack([
                rng.multivariate_normal(means[f], cov[f]) if cov is not None else means[f] for f in family
            ])
        else:
            beta = rng.standard_normal((num_shapes, model.num_betas))
            family = np.full(num_shapes, -1)
        n = num_shapes * num_poses
        theta = pose_std * np.random.default_rng([seed, 2]).standard_normal((n, model.num_joints * 3))
        theta[:, :3] = 0.0  # root orientation 0, as 3D-CODED
        shape_params = np.repeat(beta.astype(np.float32), num_poses, axis=0)
        pose_params = theta.astype(np.float32)
        verts = _chunked(model.generate, shape_params, pose_params, "smal: posing", quiet)
        return dict(vertices=verts, subjects=np.repeat(np.arange(num_shapes, dtype=np.int64), num_poses),
                    families=np.repeat(family.astype(np.int64), num_poses),
                    shape_params=shape_params, pose_params=pose_params)

    a = cached_arrays("smal", (stamp, num_shapes, num_poses, seed, pose_std), build, use_cache=cache)
    clusters = "family clusters" if data_path is not None else "N(0, I) shapes (no family data)"
    return MeshDataset(
        name="smal",
        description=f"SMAL ({model_path.name}): {num_shapes} shapes from {clusters} x {num_poses} random poses "
                    "(3D-CODED recipe)",
        vertices=a["vertices"], faces=model.faces, subjects=a["subjects"],
        shape_params=a["shape_params"], pose_params=a["pose_params"],
        families=a["families"] if data_path is not None else None,
        family_names=SMAL_FAMILIES if data_path is not None else (),
        generator=lambda b, t: _chunked(model.generate, b, t),
    )
