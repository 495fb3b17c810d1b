"""Closest points on triangle meshes through Warp's BVH (``wp.Mesh``), for a batch of meshes at once.

The registration (``warpshape/register/``) needs, every iteration, the closest point on one surface
to every vertex of another, in both directions: the input's vertices on each decoded template mesh of
a batch of starts, and each decoded mesh's vertices on the input. A query returns the face and the
barycentric coordinates of the closest point, not its position, so that the caller can rebuild the
position from the vertices it differentiates (torch indexing) and hold the correspondence itself fixed
for one iteration: the standard iterative-closest-point gradient.

Layout: queries are ``points (B, N)`` of ``vec3f``, one row per mesh of the batch; ``meshes (B,)``
holds the ``wp.Mesh`` id each row is queried against (the same id repeated for one surface shared by
all rows). ``wp.Mesh`` stores float32 points, so the queries are float32. A launch is
one-dimensional over the ``B * N`` queries, from ``start`` (see ``kernels/launch.py``: CPU launches
are split in chunks over threads), so consecutive threads take consecutive points of one row; each
thread writes its own outputs, with no atomics, so results do not depend on scheduling. The BVH
traversal itself is Warp's (``wp.mesh_query_point_no_sign``), on the CPU and on CUDA alike.
"""

from __future__ import annotations

import warp as wp


@wp.kernel(enable_backward=False)
def closest_points(
    start: int,
    meshes: wp.array(dtype=wp.uint64),
    points: wp.array2d(dtype=wp.vec3f),
    max_dist: float,
    faces: wp.array2d(dtype=wp.int32),
    bary: wp.array2d(dtype=wp.vec3f),
):
    """Face and barycentric coordinates of the closest point on mesh ``meshes[b]`` to ``points[b, i]``.

    ``bary[b, i] = (u, v, 1 - u - v)`` weighs the face's three corners in the order of its index
    triple, so the closest point is ``sum_c bary[b, i][c] * x[face[c]]``. Where no face lies closer than
    ``max_dist``, ``faces[b, i] = -1`` and ``bary[b, i] = 0``.
    """
    n = wp.tid() + start  # the first query of this launch chunk (kernels/launch.py)
    num = points.shape[1]
    b = n / num
    i = n - b * num
    hit = wp.mesh_query_point_no_sign(meshes[b], points[b, i], max_dist)
    if hit.result:
        faces[b, i] = hit.face
        bary[b, i] = wp.vec3f(hit.u, hit.v, 1.0 - hit.u - hit.v)
    else:
        faces[b, i] = -1
        bary[b, i] = wp.vec3f(0.0, 0.0, 0.0)
