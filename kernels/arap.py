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
    k = indptr[i]
    while k < indptr[i + 1]:  # ``while``, not ``range`` (whose any-sign step costs on the CPU; kernels/sparse.py)
        j = indices[k]
        s += wp.outer(rest[b, j] - xi, guess[b, j] - yi)
        k += 1
    return s


@wp.func
def svd_rotation(s: Any):
    """The proper rotation ``R = V U^T`` closest to the covariance ``S = U diag(sigma) V^T``, by ``wp.svd3``
    (the fallback of :func:`polar_rotation` on rank-1 or strongly reflected cells).

    ``wp.svd3`` returns ``U`` and ``V`` with determinant +1 and puts the sign of ``det S`` on the
    smallest singular value, which is exactly the textbook reflection fix (flip ``U``'s column of the
    smallest singular value where ``det(V U^T) < 0``) already applied, so ``V U^T`` is always a
    rotation.

    ``wp.svd3`` diagonalises ``S^T S`` by a fixed number of Jacobi sweeps, which squares the condition
    number: in float32 its backward error reaches 1e-4..4e-3 of ``|S|`` on nearly flat or nearly
    collinear one-rings (``sigma_3 / sigma_1`` below ~1e-3), which moves ``R`` by up to 2e-2 (rescaling
    ``S`` does not help). Where the factors do not reproduce ``S`` to 1e-6 the SVD is redone in float64
    (a sizeable share of the cells of smooth float32 meshes); in float64 the check never fires. For
    ``S = 0`` (a cell collapsed to a point) ``wp.svd3`` returns an arbitrary rotation; the identity is
    returned instead, never NaN.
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


@wp.func
def cofactor33(a: Any):
    """``cof(A) = det(A) A^{-T}``, rows ``a1 x a2, a2 x a0, a0 x a1``; exact for singular ``A`` too."""
    return wp.matrix_from_rows(wp.cross(a[1], a[2]), wp.cross(a[2], a[0]), wp.cross(a[0], a[1]))


@wp.func
def polar_rotation(s: Any):
    """The proper rotation maximising ``tr(R S)`` (= ``V U^T`` of the signed SVD ``S = U diag(s) V^T``)
    as the orthogonal polar factor of ``A' = A + cof(A)``, ``A = S^T / |S|``, by scaled Newton.

    With ``U``, ``V`` proper and ``s3`` carrying the sign of ``det S`` (|s_i| <= 1 after the
    normalisation), ``cof(A) = U diag(s2 s3, s1 s3, s1 s2) V^T``: ``A'`` has the singular vectors of
    ``A`` and the values ``(s1 + s2 s3, s2 + s1 s3, s3 + s1 s2)``. The first two are never negative;
    the third is ``>= s1 s2 > 0`` whenever ``det S >= 0`` and stays positive for mild reflections, so
    the polar factor of ``A'`` is exactly the reflection-fixed rotation, also for rank-2 ``S`` (flat
    one-rings, ``s3 = 0``), and ``A'`` is conditioned like ``s1 / s2`` instead of ``s1 / s3``.
    Newton ``X <- (g X + X^{-T} / g) / 2`` (Frobenius scaling ``g``, ``X^{-T} = cof(X) / det X``)
    then converges in 3-5 steps on every test family; it stops when a step moves ``X`` by less than
    1e-2 (float32) / 1e-4 (float64) and one unscaled step more squares the remaining error.
    Where ``det A' <= 1e-6`` (rank <= 1, or a strong reflection ``|s3| >= s1 s2``: <0.05 % of mesh
    cells) it falls back to :func:`svd_rotation`. ``S = 0`` gives the
    identity. Where ``|S|^2`` would under- or overflow, ``S`` is first scaled by its largest entry, so
    every finite ``S`` (float32: 1e-38..3e38) gives a rotation.
    """
    one = s.dtype(1.0)
    sn = s
    n2 = wp.ddot(s, s)
    if not (n2 >= s.dtype(1.0e-30) and n2 <= s.dtype(1.0e30)):  # S = 0, |S|^2 under/overflowing (rare)
        m = wp.max(wp.max(wp.max(wp.abs(s[0])), wp.max(wp.abs(s[1]))), wp.max(wp.abs(s[2])))
        if m == s.dtype(0.0):
            return wp.identity(n=3, dtype=s.dtype)
        k = one  # the 1e30 pre-scale keeps 1/m finite for a denormal m
        if m < s.dtype(1.0e-30):
            k = s.dtype(1.0e30)
        sn = (s * k) * (one / (m * k))  # entries in [-1, 1]
        n2 = wp.ddot(sn, sn)
    a = wp.transpose(sn) * (one / wp.sqrt(n2))
    x = a + cofactor33(a)
    c = cofactor33(x)
    d = wp.dot(x[0], c[0])
    if d <= s.dtype(1.0e-6):
        return svd_rotation(sn)
    tol2 = s.dtype(1.0e-4)  # |step|^2: error after the last unscaled step ~ (tol2 / 2)^2
    if one + s.dtype(1.0e-10) != one:  # float64 (folded at compile time): converge to its precision
        tol2 = s.dtype(1.0e-8)
    for _k in range(12):
        g = wp.sqrt(wp.sqrt(wp.ddot(c, c) / wp.ddot(x, x)) / d)
        xn = s.dtype(0.5) * (g * x + c * (one / (g * d)))
        e = xn - x
        x = xn
        c = cofactor33(x)
        d = wp.dot(x[0], c[0])
        if wp.ddot(e, e) < tol2:
            break
    return s.dtype(0.5) * (x + c * (one / d))


@wp.func
def rotation_from_covariance(s: Any):
    """The proper rotation ``R`` maximising ``tr(R S)`` for a one-ring covariance ``S`` (mat33, float32 or
    float64), as the local step uses it: :func:`polar_rotation` computed in float64 for both dtypes.

    In float64 arithmetic the polar fit reproduces the NumPy SVD reference to the rounding of the output
    on smooth, noisy, flat, collinear and reflected one-rings alike, and on the CPU it is still faster
    than ``wp.svd3`` in float32 with its float64 re-runs (``benchmarks/RESULTS.md``); on a GPU with slow
    float64 units :func:`polar_rotation` in float32 is the alternative.
    """
    return type(s)(polar_rotation(wp.mat33d(s)))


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
    k = indptr[i]
    while k < indptr[i + 1]:  # ``while``, not ``range``: see edge_covariance
        j = indices[k]
        acc += (ri + rotations[b, j]) * (xi - rest[b, j])
        k += 1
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
