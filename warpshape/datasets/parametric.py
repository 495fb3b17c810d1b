"""Meshes kept as body-model parameters and made on demand: an ``(N, V, 3)`` array-like for data sets too
large to hold as vertices (AMASS at the paper's protocol: 10^5 meshes of 6,890 vertices, 8 GB as float32).

:class:`ModelMeshes` holds, per mesh, a row of shape parameters whose last column picks one of a few body
models (AMASS: the gender's; MANO: the side's) and a row of pose parameters. Reading it
(``meshes[i]``, ``meshes[a:b]``, ``meshes[index_array]``, ``np.asarray(meshes[...])``) poses those rows
with torch on the CPU; :meth:`ModelMeshes.on` gives the same meshes on a training device, posed there
batch by batch. Both go through :meth:`ModelMeshes.make`, so the trainer on the CPU sees the arrays the
evaluation reads, to float32 rounding (a mesh made alone and the same mesh made in a batch may differ in
the last bits of a float32). Every mesh is centred (vertex mean subtracted), float32, in metres.

A model may be mirrored in x (MANO's left hand, whose meshes are made right hands). Pose rows are kept in
the frame of the unmirrored models for every model, so that a row is one pose whichever model poses it
(``generate(left shape, right hand's pose)`` is that shape in that pose): before a mirrored model poses a
row, each joint's axis-angle is mirrored as the rotation is, ``(x, y, z) -> (x, -y, -z)`` (the rotation
conjugated by the reflection), and its mesh is mirrored after.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

CHUNK = 256  # meshes posed at once when reading many (bounds the temporaries)


class ModelMeshes:
    """``(N, V, 3)`` float32 meshes made from parameters by body models.

    Args:
        models: the body models (:class:`~.body_model.BodyModel`), all of one topology; an entry may be
            ``None`` if no row uses it.
        shape_params: ``(N, B + 1)`` float32: shape coefficients, then the index of the row's model.
        pose_params: ``(N, 3 J)`` float32 axis-angle per joint (radians), in the frame of the unmirrored
            models (see the module docstring).
        mirror: per model, whether its meshes are mirrored in x (MANO's left hands made right hands).

    Raises:
        ValueError: if the rows and the models do not agree (counts, a row naming a model not given).
    """

    dtype = np.dtype(np.float32)
    ndim = 3

    def __init__(self, models: Sequence, shape_params: np.ndarray, pose_params: np.ndarray,
                 mirror: Sequence[bool] | None = None):
        self.models = list(models)
        self.shape_params = np.asarray(shape_params, dtype=np.float32)
        self.pose_params = np.asarray(pose_params, dtype=np.float32)
        self.mirror = [False] * len(self.models) if mirror is None else [bool(m) for m in mirror]
        first = next(m for m in self.models if m is not None)
        self.num_vertices = first.num_vertices
        if len(self.shape_params) != len(self.pose_params):
            raise ValueError(f"{len(self.shape_params)} shape rows but {len(self.pose_params)} pose rows")
        bad = ~(np.isfinite(self.shape_params).all(axis=1) & np.isfinite(self.pose_params).all(axis=1))
        if bad.any():
            raise ValueError(f"parameter rows {np.flatnonzero(bad)[:5].tolist()} hold values that are not finite")
        codes = np.unique(self.shape_params[:, -1]).astype(np.int64) if len(self.shape_params) else []
        for c in codes:
            if not 0 <= c < len(self.models) or self.models[c] is None:
                raise ValueError(f"shape parameters name model {c}, which is not given")
        self._moments = None

    # ----------------------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self.shape_params), self.num_vertices, 3)

    def __len__(self) -> int:
        return len(self.shape_params)

    def __repr__(self) -> str:
        return f"ModelMeshes(shape={self.shape}, made on demand)"

    def make(self, shape_params, pose_params, device=None):
        """Meshes for parameter rows, posed on ``device``.

        Args:
            shape_params: ``(M, B + 1)`` as :attr:`shape_params` (NumPy or a tensor).
            pose_params: ``(M, 3 J)`` axis-angle (radians), in the unmirrored models' frame.
            device: torch device (default: the CPU, or the tensors' device).

        Returns:
            ``(M, V, 3)`` float32 torch tensor on ``device``, centred per mesh, metres.

        Raises:
            ValueError: if a row names a model that is not given (or none), its model takes poses of
                another width, or more shape coefficients than it has shape directions.
        """
        import torch

        b = torch.as_tensor(shape_params, dtype=torch.float32, device=device)
        t = torch.as_tensor(pose_params, dtype=torch.float32, device=b.device)
        if b.ndim != 2 or t.ndim != 2 or len(b) != len(t):
            raise ValueError(f"expected (M, B + 1) and (M, P) parameters, got {tuple(b.shape)} and {tuple(t.shape)}")
        codes = b[:, -1].round().long()
        if len(codes) and (int(codes.min()) < 0 or int(codes.max()) >= len(self.models)):
            raise ValueError(f"shape parameters' last column must name one of {len(self.models)} models")
        for c, model in enumerate(self.models):
            if model is None and bool((codes == c).any()):  # else those rows would stay uninitialised memory
                raise ValueError(f"shape parameters name model {c}, which is not given")
        out = torch.empty((len(b), self.num_vertices, 3), dtype=torch.float32, device=b.device)
        for c, model in enumerate(self.models):
            if model is None:
                continue
            rows = (codes == c).nonzero()[:, 0]
            if len(rows) == 0:
                continue
            if t.shape[1] != 3 * model.num_joints:
                raise ValueError(f"{model.path}: {model.name} takes poses of {3 * model.num_joints} numbers, got {t.shape[1]}")
            pose = t[rows]
            if self.mirror[c]:  # the row's pose, mirrored into this model's frame
                pose = pose * _mirrored_axis_angle(model.num_joints, pose)
            v = model.pose(b[rows, :-1], pose)
            if self.mirror[c]:
                v = v * torch.tensor([-1.0, 1.0, 1.0], dtype=v.dtype, device=v.device)
            out[rows] = v
        return out - out.mean(dim=1, keepdim=True)

    def _rows(self, key) -> np.ndarray:
        """``(M,)`` int64 row indices of an index, slice, index array or boolean mask."""
        if isinstance(key, slice):
            return np.arange(*key.indices(len(self)), dtype=np.int64)
        if np.ndim(key) == 0:  # one row (checked by the caller): no arange of every row
            return np.array([int(key) % max(len(self), 1)], dtype=np.int64)
        return np.atleast_1d(np.arange(len(self))[key])

    def __getitem__(self, key) -> np.ndarray:
        """``meshes[i]`` ``(V, 3)``; ``meshes[slice | index array | bool mask]`` ``(M, V, 3)``: float32."""
        if isinstance(key, tuple):  # meshes[i, ...]: the meshes first, then the rest of the key on them
            first, rest = key[0], key[1:]
            many = isinstance(first, slice) or np.ndim(first) > 0
            return self[first][((slice(None),) if many else ()) + rest]
        single = np.ndim(key) == 0 and not isinstance(key, slice)
        if single:
            key = int(key)
            if not -len(self) <= key < len(self):
                raise IndexError(f"mesh {key} out of range for {len(self)} meshes")
        rows = self._rows(key)
        out = np.empty((len(rows), self.num_vertices, 3), dtype=np.float32)
        for s in range(0, len(rows), CHUNK):
            r = rows[s : s + CHUNK]
            out[s : s + len(r)] = self.make(self.shape_params[r], self.pose_params[r]).numpy()
        return out[0] if single else out

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out if dtype is None else out.astype(dtype)

    def __iter__(self):
        for s in range(0, len(self), CHUNK):
            yield from self[s : s + CHUNK]

    def rows(self, indices) -> "ModelMeshes":
        """The meshes at ``indices`` (index array or boolean mask), still made on demand."""
        idx = self._rows(np.asarray(indices))
        return ModelMeshes(self.models, self.shape_params[idx], self.pose_params[idx], self.mirror)

    # ----------------------------------------------------------------------------------------------
    def moments(self, device=None) -> tuple[np.ndarray, float]:
        """``(mean (V, 3), rms)`` float64 over all meshes: the per-vertex mean, and the root mean square
        of every coordinate's deviation from it (metres).

        One pass over the meshes, made :data:`CHUNK` at a time on ``device`` (default the CPU; the
        trainer's device, so a GPU run does not pose the set on the CPU first), summing per vertex the
        coordinates and their squares in float64: ``rms^2 = sum_v (S2_v - S_v^2 / N) / (3 N V)``, which
        float64 keeps exact to far below float32 rounding for metre-sized meshes. Kept: a later call,
        on any device, returns the same numbers.

        Raises:
            ValueError: if a mesh made holds values that are not finite.
        """
        if self._moments is None:
            import torch

            dev = torch.device(device) if device is not None else torch.device("cpu")
            b = torch.as_tensor(self.shape_params, device=dev)
            t = torch.as_tensor(self.pose_params, device=dev)
            total = torch.zeros((self.num_vertices, 3), dtype=torch.float64, device=dev)
            square = torch.zeros_like(total)
            for s in range(0, len(self), CHUNK):
                x = self.make(b[s : s + CHUNK], t[s : s + CHUNK], dev).double()
                total += x.sum(dim=0)
                square += x.square().sum(dim=0)
            if not bool(torch.isfinite(total).all() and torch.isfinite(square).all()):
                raise ValueError("meshes made from the body-model parameters hold values that are not finite")
            n = max(len(self), 1)
            mean = total / n
            deviation = (square - total * mean).sum().clamp_min(0.0) / max(len(self) * self.num_vertices * 3, 1)
            self._moments = (mean.cpu().numpy(), float(deviation.sqrt()))
        return self._moments

    def mean(self, axis=0) -> np.ndarray:
        """The mean mesh ``(V, 3)`` float64 (only ``axis=0``)."""
        if axis != 0:
            raise ValueError("meshes made on demand average over meshes only (axis=0)")
        return self.moments()[0]

    def on(self, device) -> "DeviceMeshes":
        """These meshes, made on ``device`` when indexed (for the training loop)."""
        return DeviceMeshes(self, device)


class DeviceMeshes:
    """:class:`ModelMeshes` on a torch device: ``meshes[index_tensor]`` poses the rows there.

    Supports what the training loop needs of a tensor of all meshes: ``len``, indexing by an index
    tensor (or array) giving ``(B, V, 3)`` float32 on the device, and ``split(n)``; and
    :meth:`make_rows`, one row's shape in another's pose.
    """

    def __init__(self, meshes: ModelMeshes, device):
        import torch

        self.meshes = meshes
        self.device = torch.device(device)
        self.shape_params = torch.as_tensor(meshes.shape_params, device=self.device)
        self.pose_params = torch.as_tensor(meshes.pose_params, device=self.device)
        self.shape = meshes.shape

    def __len__(self) -> int:
        return len(self.meshes)

    def __getitem__(self, index):
        import torch

        index = torch.as_tensor(index, device=self.device)
        return self.meshes.make(self.shape_params[index], self.pose_params[index], self.device)

    def make_rows(self, shape_rows, pose_rows):
        """The shapes of rows ``shape_rows (M,)`` in the poses of rows ``pose_rows (M,)`` (index arrays or
        tensors), made on the device: ``(M, V, 3)`` float32, centred, metres (the generator's meshes, to
        float32 rounding; the supervised variant's targets)."""
        import torch

        a = torch.as_tensor(shape_rows, device=self.device)
        b = torch.as_tensor(pose_rows, device=self.device)
        return self.meshes.make(self.shape_params[a], self.pose_params[b], self.device)

    def split(self, size: int):
        import torch

        for s in range(0, len(self), size):
            yield self[torch.arange(s, min(s + size, len(self)), device=self.device)]


def _mirrored_axis_angle(num_joints: int, like):
    """``(3 J,)`` factors ``(1, -1, -1)`` per joint: an axis-angle times them is its mirror in x (a
    tensor of ``like``'s dtype and device)."""
    import torch

    return torch.tensor([1.0, -1.0, -1.0], dtype=like.dtype, device=like.device).repeat(num_joints)


def on_device(vertices, device):
    """``vertices`` for the training loop on ``device``.

    Args:
        vertices: ``(N, V, 3)`` float32 meshes: an array (or tensor), or a :class:`ModelMeshes`.
        device: a torch device.

    Returns:
        a ``(N, V, 3)`` float32 tensor on ``device`` of an array's meshes (as before), or the
        :class:`DeviceMeshes` that makes meshes kept as parameters there, batch by batch.
    """
    if isinstance(vertices, ModelMeshes):
        return vertices.on(device)
    import torch

    return torch.as_tensor(vertices, device=device)
