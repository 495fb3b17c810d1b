"""Registered triangle meshes: reading, writing and the shared :class:`Template` topology (their checks,
:func:`check_faces`, :func:`check_vertices` and :func:`check_manifold`, live in :mod:`warpshape.checks`).

Conventions used throughout warpshape: ``V`` vertices ``(V, 3)`` float32 in metres, ``F`` faces
``(F, 3)`` int64 indexing into them, counter-clockwise seen from outside.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import messages
from .checks import check_faces, check_manifold, check_vertices  # noqa: F401  (warpshape.mesh's names too)

MESH_SUFFIXES = (".obj", ".ply", ".off")


# --------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------
def _declared_counts(path: Path) -> tuple[int | None, int | None]:
    """Vertex and face counts as the file itself declares them (before any triangulation)."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        nv = nf = 0
        with open(path, "rb") as fh:
            for line in fh:
                if line.startswith(b"v ") or line.startswith(b"v\t"):
                    nv += 1
                elif line.startswith(b"f ") or line.startswith(b"f\t"):
                    nf += 1
        return nv, nf
    if suffix == ".off":
        with open(path, "rb") as fh:
            tokens: list[bytes] = []
            for line in fh:
                line = line.split(b"#", 1)[0].strip()
                if not line:
                    continue
                tokens += line.split()
                if len(tokens) >= 3 and tokens[0].upper().endswith(b"OFF"):
                    if len(tokens) >= 4:
                        return int(tokens[1]), int(tokens[2])
                elif len(tokens) >= 2 and not tokens[0].upper().endswith(b"OFF"):
                    return int(tokens[0]), int(tokens[1])
        return None, None
    if suffix == ".ply":
        nv = nf = None
        with open(path, "rb") as fh:
            for line in fh:
                words = line.split()
                if words[:2] == [b"element", b"vertex"]:
                    nv = int(words[2])
                elif words[:2] == [b"element", b"face"]:
                    nf = int(words[2])
                elif line.strip() == b"end_header":
                    break
        return nv, nf
    return None, None


def _obj_index_zero(path: Path) -> bool:
    """Whether an OBJ file's faces name vertex 0: OBJ counts from 1 (negative numbers count back from
    the end), so such a file was written 0-based, and a reader would put every corner on the wrong
    vertex (0 read as the last) without a word."""
    with open(path, "rb") as fh:
        for line in fh:
            if line.startswith((b"f ", b"f\t")):
                for corner in line.split()[1:]:
                    if corner.split(b"/", 1)[0] == b"0":
                        return True
    return False


def load_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from ``.obj``, ``.ply`` or ``.off``, keeping the file's vertices exactly.

    No vertex is merged, reordered or dropped (unreferenced vertices stay), so meshes registered to one
    template keep their correspondence.

    Args:
        path: file path.

    Returns:
        vertices: ``(V, 3)`` float32, in the file's units and order.
        faces: ``(F, 3)`` int64.

    Raises:
        ValueError: naming the file, for an unreadable or empty file, an unknown suffix, faces that
            are not triangles, NaN/inf coordinates, out-of-range face indices or an OBJ written with
            0-based face indices.
    """
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r} (use one of {', '.join(MESH_SUFFIXES)})")
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        declared_v, declared_f = _declared_counts(path)
    except (OSError, ValueError, IndexError) as exc:
        raise ValueError(f"{path}: unreadable mesh header ({exc})") from exc
    if path.suffix.lower() == ".obj" and _obj_index_zero(path):
        raise ValueError(f"{path}: a face names vertex 0, but OBJ counts vertices from 1: the file was written with "
                         "0-based face indices (an exporter's bug); add 1 to every face index")
    try:
        mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh", skip_materials=True)
    except IndexError as exc:
        raise ValueError(f"{path}: face index out of range ({exc})") from exc
    except Exception as exc:  # trimesh raises many types for broken files; one clear error for users
        raise ValueError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from exc
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        if declared_v and not declared_f:
            raise ValueError(f"{path}: has {declared_v} vertices and no faces (a point cloud); a triangle mesh "
                             "is needed (its surface and faces are what the tools use)")
        raise ValueError(f"{path}: no vertices or no faces could be read (an empty mesh)")
    if declared_v is not None and declared_v != len(vertices):
        raise ValueError(
            f"{path}: the file declares {declared_v} vertices but {len(vertices)} were read "
            "(per-corner attributes split vertices; export positions only)"
        )
    if declared_f is not None and declared_f != len(faces):
        raise ValueError(
            f"{path}: faces are not all triangles ({declared_f} faces in the file, {len(faces)} triangles)"
        )
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{path}: contains NaN or inf vertex coordinates")
    try:
        faces = check_faces(faces, len(vertices))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return vertices.astype(np.float32), faces


def save_mesh(path, vertices, faces) -> None:
    """Write a triangle mesh (``.obj``, ``.ply`` or ``.off``), atomically, in the given vertex order.

    Args:
        path: destination; its suffix picks the format. Parent folders are created.
        vertices: ``(V, 3)`` array or tensor, written as float (metres by convention).
        faces: ``(F, 3)`` integer array or tensor.
    """
    import trimesh

    from .files import atomic_write

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r} (use one of {', '.join(MESH_SUFFIXES)})")
    v = np.asarray(vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else vertices, dtype=np.float64)
    check_vertices(v, name=str(path))
    if v.ndim != 2:
        raise ValueError(f"{path}: expected one mesh of shape (V, 3), got {v.shape}")
    f = check_faces(faces, len(v), name=str(path))
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False)
    data = trimesh.exchange.export.export_mesh(mesh, file_obj=None, file_type=suffix[1:])
    if isinstance(data, str):
        data = data.encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as fh:
        fh.write(data)


def list_mesh_files(root) -> list[Path]:
    """All mesh files under ``root`` (recursively), in sorted path order.

    Hidden files and folders (a name starting with ``.``, as the ``._name.ply`` files that macOS copies
    leave beside each file, or ``.ipynb_checkpoints``) are skipped with one warning that counts them and
    names the first: they are never the user's meshes, and read as meshes they would stop the load or,
    worse, be trained on.
    """
    root = Path(root)
    found = sorted(p for p in root.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    hidden = [p for p in found if any(part.startswith(".") for part in p.relative_to(root).parts)]
    if hidden:
        plural = "s" if len(hidden) > 1 else ""
        messages.warn(f"{root}: skipped {len(hidden)} hidden file{plural} (a name starting with '.'), not read as "
                      f"meshes: {hidden[0]}" + (" ..." if len(hidden) > 1 else ""))
        skip = set(hidden)
        found = [p for p in found if p not in skip]
    return found


# --------------------------------------------------------------------------------------------------
# topology
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Template:
    """The topology shared by all meshes of a dataset.

    Attributes:
        faces: ``(F, 3)`` int64.
        num_vertices: ``V``.
        edges: ``(E, 2)`` int64 unique undirected edges, ``i < j``, sorted.
        adj_indptr: ``(V + 1,)`` int64 CSR row pointer of the one-ring adjacency.
        adj_indices: ``(2E,)`` int64 neighbours of each vertex, ascending.
        key: hex digest of the topology; equal templates have equal keys (used for caching).
    """

    faces: np.ndarray
    num_vertices: int
    edges: np.ndarray = field(repr=False)
    adj_indptr: np.ndarray = field(repr=False)
    adj_indices: np.ndarray = field(repr=False)
    key: str = field(repr=False)

    @staticmethod
    def from_faces(faces, num_vertices: int | None = None) -> "Template":
        """Build (or fetch from the in-process cache) the template of ``faces``.

        Args:
            faces: ``(F, 3)`` integer array or tensor.
            num_vertices: ``V``; defaults to ``faces.max() + 1``. Vertices no face uses are allowed
                (they have an empty one-ring).
        """
        f = check_faces(faces)
        n = int(f.max()) + 1 if num_vertices is None else int(num_vertices)
        f = check_faces(f, n)
        return _template_cached(f.tobytes(), f.shape[0], n)

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def degrees(self) -> np.ndarray:
        """``(V,)`` int64 number of one-ring neighbours of each vertex."""
        return np.diff(self.adj_indptr)

    def neighbours(self, i: int) -> np.ndarray:
        """One-ring of vertex ``i``, ascending."""
        return self.adj_indices[self.adj_indptr[i] : self.adj_indptr[i + 1]]

    def adjacency(self, dtype=np.float64):
        """The one-ring as a symmetric ``(V, V)`` SciPy CSR matrix of ones (no diagonal), of ``dtype``."""
        import scipy.sparse as sp

        data = np.ones(len(self.adj_indices), dtype=dtype)
        return sp.csr_matrix((data, self.adj_indices, self.adj_indptr), shape=(self.num_vertices,) * 2)

    def check(self, vertices, name: str = "vertices") -> None:
        """Raise ``ValueError`` unless ``vertices`` is ``(..., V, 3)``, finite, with this template's ``V``."""
        check_vertices(vertices, self.num_vertices, name)

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other) -> bool:
        return isinstance(other, Template) and other.key == self.key


@functools.lru_cache(maxsize=32)
def _template_cached(face_bytes: bytes, num_faces: int, num_vertices: int) -> Template:
    faces = np.frombuffer(face_bytes, dtype=np.int64).reshape(num_faces, 3).copy()
    faces.setflags(write=False)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    edges = np.unique(e, axis=0)
    both = np.concatenate([edges, edges[:, ::-1]])
    order = np.lexsort((both[:, 1], both[:, 0]))
    both = both[order]
    indptr = np.zeros(num_vertices + 1, dtype=np.int64)
    np.add.at(indptr, both[:, 0] + 1, 1)
    indptr = np.cumsum(indptr)
    indices = np.ascontiguousarray(both[:, 1])
    digest = hashlib.sha256(face_bytes + num_vertices.to_bytes(8, "little")).hexdigest()
    for a in (edges, indptr, indices):
        a.setflags(write=False)
    return Template(faces, num_vertices, edges, indptr, indices, digest)


def has_template_topology(vertices: np.ndarray, faces: np.ndarray, model) -> bool:
    """Whether a mesh ``(V, 3)``, ``(F, 3)`` int has ``model``'s template topology: its vertex count and
    the same faces in the same order (the one test of it; every other topology is registered).

    ``model``: anything with ``num_vertices`` and ``faces`` (a ``(F, 3)`` tensor), as
    :class:`~warpshape.model.ShapePoseAutoencoder`."""
    expect = model.faces.cpu().numpy()
    return len(vertices) == model.num_vertices and faces.shape == expect.shape and np.array_equal(faces, expect)
