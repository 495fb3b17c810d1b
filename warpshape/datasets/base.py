"""The dataset container, the subject split and the on-disk cache shared by every source."""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..cache import cache_dir, hash_key, load_npz, save_npz
from ..mesh import Template

SPLITS = ("train", "test", "all")


class EmptySplit(ValueError):
    """A split that the data's own division leaves empty (AMASS without its validation sub-datasets)."""
DEFAULT_TEST_FRACTION = 0.1  # the paper's 9:1 split


@dataclass(eq=False)
class MeshDataset:
    """Registered meshes sharing one topology, with a subject per mesh.

    Attributes:
        name: short name of the source (``"smal-quadruped"``, ``"smal"``, ``"humans"``, a path, ...).
        description: what the data honestly is, for logs and docs.
        vertices: ``(N, V, 3)`` float32, metres, centred per mesh (vertex mean subtracted): an array, or
            for data kept as body-model parameters a :class:`~.parametric.ModelMeshes` that makes the
            meshes when indexed (``len``, ``meshes[i]``, ``meshes[a:b]``, ``meshes[index_array]``).
        faces: ``(F, 3)`` int64 shared by all meshes.
        subjects: ``(N,)`` int64; equal ids = same subject (same shape / identity).
        split: ``"train"``, ``"test"`` or ``"all"``.
        shape_params: ``(N, B)`` float32 parameters that made each mesh's shape, or ``None``; the last
            ``model_index_columns`` of them name the body model a shape is made with.
        pose_params: ``(N, P)`` float32 parameters that made each mesh's pose, or ``None``.
        expressions: ``(N,)`` int64 expression class (faces), or ``None``.
        expression_names: names of the expression classes, indexed by ``expressions``.
        families: ``(N,)`` int64 shape family of each mesh (animals), or ``None``.
        family_names: names of the families, indexed by ``families``.
        subject_names: name of each subject id (folder names for user data), or ``()``.
        paths: source file of each mesh (user folders), or ``()``.
        options: the options that produced the dataset (all of them, defaults filled in).
        model_index_columns: how many trailing columns of ``shape_params`` are not shape coefficients
            but the index of the body model that poses the shape (AMASS: the gender's, MANO: the
            side's; 0 elsewhere). They are part of a shape, so :meth:`generate` gets them with every row;
            metrics of shape (retrieval's ``E_beta``) read :attr:`shape_coefficients` instead.
    """

    name: str
    description: str
    vertices: np.ndarray
    faces: np.ndarray
    subjects: np.ndarray
    split: str = "all"
    shape_params: np.ndarray | None = None
    pose_params: np.ndarray | None = None
    expressions: np.ndarray | None = None
    expression_names: tuple[str, ...] = ()
    families: np.ndarray | None = None
    family_names: tuple[str, ...] = ()
    subject_names: tuple[str, ...] = ()
    paths: tuple[str, ...] = ()
    options: dict = field(default_factory=dict)
    generator: Callable | None = field(default=None, repr=False)
    model_index_columns: int = 0

    def __len__(self) -> int:
        return int(self.vertices.shape[0])

    def __repr__(self) -> str:
        return (
            f"MeshDataset({self.name!r}, split={self.split!r}, meshes={len(self)}, "
            f"vertices={self.num_vertices}, subjects={self.num_subjects})"
        )

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[1])

    @property
    def num_subjects(self) -> int:
        return int(np.unique(self.subjects).size)

    @property
    def template(self) -> Template:
        """The shared topology (:class:`warpshape.mesh.Template`)."""
        return Template.from_faces(self.faces, self.num_vertices)

    @property
    def shape_coefficients(self) -> np.ndarray | None:
        """``(N, B - model_index_columns)`` float32: :attr:`shape_params` without the model index, the
        shape's own coefficients (``None`` without shape parameters)."""
        if self.shape_params is None or not self.model_index_columns:
            return self.shape_params
        return self.shape_params[:, : self.shape_params.shape[1] - self.model_index_columns]

    @property
    def parametric(self) -> bool:
        """Whether :meth:`generate` can rebuild meshes from parameters (pseudo-ground truth)."""
        return self.generator is not None

    def generate(self, shape_params, pose_params) -> np.ndarray:
        """Meshes from parameters, exactly as the stored ones were made.

        Args:
            shape_params: ``(M, B)`` shape parameters (rows of :attr:`shape_params`, or mixed).
            pose_params: ``(M, P)`` pose parameters.
        Returns:
            ``(M, V, 3)`` float32, metres, centred per mesh.
        """
        if self.generator is None:
            raise ValueError(f"{self.name}: not a parametric dataset, it cannot generate meshes")
        shape_params = np.asarray(shape_params, dtype=np.float32)
        pose_params = np.asarray(pose_params, dtype=np.float32)
        if shape_params.ndim != 2 or pose_params.ndim != 2 or len(shape_params) != len(pose_params):
            raise ValueError(
                f"{self.name}: expected shape_params (M, B) and pose_params (M, P), got "
                f"{shape_params.shape} and {pose_params.shape}"
            )
        for have, want, what in ((shape_params, self.shape_params, "shape"), (pose_params, self.pose_params, "pose")):
            if want is not None and have.shape[1] != want.shape[1]:
                raise ValueError(f"{self.name}: {what}_params need {want.shape[1]} columns, got {have.shape[1]}")
        return self.generator(shape_params, pose_params)

    def subset(self, indices, split: str | None = None) -> "MeshDataset":
        """The meshes at ``indices`` (an index array or boolean mask), same topology and generator."""
        idx = np.asarray(indices)
        take = lambda a: None if a is None else a[idx]  # noqa: E731
        return dataclasses.replace(
            self,
            vertices=self.vertices.rows(idx) if hasattr(self.vertices, "rows") else self.vertices[idx],
            subjects=self.subjects[idx],
            split=self.split if split is None else split,
            shape_params=take(self.shape_params),
            pose_params=take(self.pose_params),
            expressions=take(self.expressions),
            families=take(self.families),
            paths=tuple(np.asarray(self.paths, dtype=object)[idx]) if self.paths else (),
        )


def check_integer(source: str, name: str, value, minimum: int) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) ``>= minimum``; else ``ValueError``
    ``"<source>: <name> must be an integer >= <minimum>, got <value>"``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{source}: {name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_share(source: str, name: str, value) -> float:
    """``value`` as a ``float`` if it is a real number in ``(0, 1]``; else ``ValueError`` naming it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0.0 < value <= 1.0:
        raise ValueError(f"{source}: {name} must be a share in (0, 1], got {value!r}")
    return float(value)


def held_out_subjects(subjects: np.ndarray, test_fraction: float = DEFAULT_TEST_FRACTION, seed: int = 0) -> np.ndarray:
    """The subject ids held out for testing.

    Rule: the distinct subject ids, sorted, are shuffled by ``numpy.random.default_rng([seed, 7])``;
    the first ``max(1, round(test_fraction * S))`` of them are the test subjects (``S`` = number of
    subjects, at least 2). The same subjects and seed always give the same split.

    Returns:
        ``(T,)`` int64 sorted test subject ids.
    """
    ids = np.unique(np.asarray(subjects, dtype=np.int64))
    if len(ids) < 2:
        raise ValueError(f"a train/test split needs at least 2 subjects, got {len(ids)}")
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    num_test = min(max(1, int(round(test_fraction * len(ids)))), len(ids) - 1)
    perm = np.random.default_rng([seed, 7]).permutation(len(ids))
    return np.sort(ids[perm[:num_test]])


def split_dataset(ds: MeshDataset, split: str, test_fraction: float = DEFAULT_TEST_FRACTION, seed: int = 0) -> MeshDataset:
    """The ``"train"``, ``"test"`` or ``"all"`` part of ``ds`` (by subject, see :func:`held_out_subjects`)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if split == "all":
        return dataclasses.replace(ds, split="all")
    held_out = np.isin(ds.subjects, held_out_subjects(ds.subjects, test_fraction, seed))
    return ds.subset(np.flatnonzero(held_out if split == "test" else ~held_out), split=split)


def cached_arrays(kind: str, key_items: tuple, build: Callable[[], dict], use_cache: bool = True) -> dict:
    """Arrays from the cache entry keyed by ``(kind, *key_items)``, building and storing them if absent.

    The entry is written atomically (a reader never sees half a file) and an unreadable one is deleted
    by :func:`warpshape.cache.load_npz` and rebuilt here.
    """
    if not use_cache:
        return build()
    path = cache_dir("datasets") / f"{kind}-{hash_key(kind, *key_items)}.npz"
    arrays = load_npz(path)
    if arrays is not None:
        return arrays
    arrays = build()
    save_npz(path, **arrays)
    return arrays


def cache_path(kind: str, key_items: tuple):
    """Where :func:`cached_arrays` keeps the entry of ``(kind, *key_items)`` (for tests and tools)."""
    return cache_dir("datasets") / f"{kind}-{hash_key(kind, *key_items)}.npz"


def centre(vertices: np.ndarray) -> np.ndarray:
    """``(N, V, 3)`` minus each mesh's vertex mean, float32."""
    v = np.asarray(vertices, dtype=np.float64)
    return (v - v.mean(axis=-2, keepdims=True)).astype(np.float32)
