"""ARAP local step and right-hand side (Sorkine & Alexa 2007; paper Eq. 5-7), uniform weights.

Arrays are batched ``(B, V)`` of ``vec3``/``mat33`` in float32 or float64 (``vec3f``/``vec3d``); the
kernels are generic (``typing.Any``) with both overloads declared below, so the module builds ahead of
time for CUDA as well. A launch is one-dimensional over the ``B * V`` cells, from ``start`` (see
``kernels/launch.py``: CPU launches are split in chunks over threads), so consecutive threads touch
consecutive vertices of one mesh (coalesced on CUDA). The one-ring comes from a CSR adjacency (``indptr (V + 1,)``, ``indices (2E,)``, int32): each
thread gathers over its own row, so no atomics are needed and the result does not depend on
scheduling.
"""

from __future__ import annotations

from typing import Any

import warp as wp


@wp.func
def cell(n: int, num_vertices: int):
    """``(b, i)`` of the flat cell index ``n = b * V + i``."""
    b = n / num_vertices
    return b, n - b * num_vertices


@wp.func
def edge_covariance(
    rest: wp.array2d(dtype=Any),
    guess: wp.array2d(dtype=Any),
    indptr: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    b: int,
    i: int,
):
    """``S_i = sum_j (x_j - x_i)(y_j - y_i)^T`` over the one-ring of ``i`` in mesh ``b``."""
    xi = rest[b, i]
    yi = guess[b, i]
    s = wp.outer(xi - xi, yi - yi)  # a zero matrix of the arrays' own dtype
    for k in range(indptr[i], indptr[i + 1]):
        j = indices[k]
        s += wp.outer(rest[b, j] - xi, guess[b, j] - yi)
    return s


@wp.func
def rotation_from_covariance(s: Any):
    """The proper rotation ``R = V U^T`` closest to the covariance ``S = U diag(sigma) V^T``.

    ``wp.svd3`` returns ``U`` and ``V`` with determinant +1 and puts the sign of ``det S`` on the
    smallest singular value, which is exactly the textbook reflection fix (flip ``U``'s column of the
    smallest singular value where ``det(V U^T) < 0``) already applied, so ``V U^T`` is always a
    rotation.

    ``wp.svd3`` diagonalises ``S^T S`` by a fixed number of Jacobi sweeps, which squares the condition
    number: in float32 its backward error reaches 1e-4..4e-3 of ``|S|`` on nearly flat or nearly
    collinear one-rings (``sigma_3 / sigma_1`` below ~1e-3), which moves ``R`` by up to 2e-2 (rescaling
    ``S`` does not help). Where the factors do not reproduce ``S`` to 1e-6 the SVD is redone in float64:
    ~1 % of the cells of the noisy test meshes, ~20 % of a smooth 6,890-vertex mesh; in float64 the
    check never fires. Always running it in float64 would cost twice as much on the CPU. For ``S = 0`` (a cell collapsed to a point) ``wp.svd3`` returns an
    arbitrary rotation; the identity is returned instead, never NaN.
    """
    n2 = wp.ddot(s, s)
    if n2 == s.dtype(0.0):
        return wp.identity(n=3, dtype=s.dtype)
    u = type(s)()
    sigma = wp.get_diag(s)
    v = type(s)()
    wp.svd3(s, u, sigma, v)
    e = u * wp.diag(sigma) * wp.transpose(v) - s
    if wp.ddot(e, e) > s.dtype(1.0e-12) * n2:
        ud = wp.mat33d()
        sd = wp.vec3d()
        vd = wp.mat33d()
        wp.svd3(wp.mat33d(s), ud, sd, vd)
        return type(s)(vd * wp.transpose(ud))
    return v * wp.transpose(u)


@wp.kernel(enable_backward=False)
def accumulate_covariances(
    start: int,
    rest: wp.array2d(dtype=Any),
    guess: wp.array2d(dtype=Any),
    indptr: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    covariances: wp.array2d(dtype=Any),
):
    """``covariances[b, i] = S_i`` of rest ``(B, V)`` vec3 and guess ``(B, V)`` vec3."""
    b, i = cell(wp.tid() + start, covariances.shape[1])
    covariances[b, i] = edge_covariance(rest, guess, indptr, indices, b, i)


@wp.kernel(enable_backward=False)
def fit_rotations(start: int, covariances: wp.array2d(dtype=Any), rotations: wp.array2d(dtype=Any)):
    """``rotations[b, i]`` = the reflection-safe SVD rotation of ``covariances[b, i]`` (both mat33)."""
    b, i = cell(wp.tid() + start, rotations.shape[1])
    rotations[b, i] = rotation_from_covariance(covariances[b, i])


@wp.kernel(enable_backward=False)
def fit_rotations_fused(
    start: int,
    rest: wp.array2d(dtype=Any),
    guess: wp.array2d(dtype=Any),
    indptr: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    rotations: wp.array2d(dtype=Any),
):
    """:func:`accumulate_covariances` then :func:`fit_rotations` in one pass, without storing ``S``."""
    b, i = cell(wp.tid() + start, rotations.shape[1])
    rotations[b, i] = rotation_from_covariance(edge_covariance(rest, guess, indptr, indices, b, i))


@wp.kernel(enable_backward=False)
def assemble_rhs(
    start: int,
    rest: wp.array2d(dtype=Any),
    rotations: wp.array2d(dtype=Any),
    indptr: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    rhs: wp.array2d(dtype=Any),
):
    """``rhs[b, i] = sum_j 1/2 (R_i + R_j)(x_i - x_j)``, the global step's right-hand side (vec3)."""
    b, i = cell(wp.tid() + start, rhs.shape[1])
    xi = rest[b, i]
    ri = rotations[b, i]
    acc = xi - xi
    for k in range(indptr[i], indptr[i + 1]):
        j = indices[k]
        acc += (ri + rotations[b, j]) * (xi - rest[b, j])
    rhs[b, i] = acc * xi.dtype(0.5)


# Both precisions, declared: Warp then builds every kernel of the module without a first launch, and
# ``wp.compile_aot_module`` can build it for CUDA on a machine without a GPU (tests/test_kernels.py).
for _vec, _mat in ((wp.vec3f, wp.mat33f), (wp.vec3d, wp.mat33d)):
    _points, _cells = wp.array2d(dtype=_vec), wp.array2d(dtype=_mat)
    _csr = {"indptr": wp.array(dtype=wp.int32), "indices": wp.array(dtype=wp.int32)}
    wp.overload(accumulate_covariances, {"start": int, "rest": _points, "guess": _points, **_csr, "covariances": _cells})
    wp.overload(fit_rotations, {"start": int, "covariances": _cells, "rotations": _cells})
    wp.overload(fit_rotations_fused, {"start": int, "rest": _points, "guess": _points, **_csr, "rotations": _cells})
    wp.overload(assemble_rhs, {"start": int, "rest": _points, "rotations": _cells, **_csr, "rhs": _points})
