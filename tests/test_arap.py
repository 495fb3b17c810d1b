"""ARAP: the Warp and torch backends against the NumPy/SciPy reference, and the properties ARAP must have."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from warpshape.arap import ARAPSolver, arap, arap_energy

# Differences allowed between the Warp (CG to tol=1e-6) and the reference (direct) backends, as
# fractions of the bounding-box diagonal: float64 to the accuracy ARAP is used at (1e-4); float32 carries ~1e-7 rounding
# through S_i and ~50 CG iterations (the rotations themselves are fitted in float64 arithmetic, see
# kernels/arap.py), and measures ~2e-6 here.
TOL64 = 1e-4
TOL32 = 2e-5


def _rot(axis: int, angle):
    """(..., 3, 3) rotation about a coordinate axis by ``angle`` (tensor of any shape)."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    a, b = [(1, 2), (2, 0), (0, 1)][axis]
    m = [[None] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(3):
            m[i][j] = one if (i == j == axis) else zero
    m[a][a], m[a][b], m[b][a], m[b][b] = c, -s, s, c
    return torch.stack([torch.stack(row, -1) for row in m], -2)


def _deform(v: torch.Tensor, kind: str, seed: int = 0) -> torch.Tensor:
    """A bent, twisted or noisy version of ``v`` (V, 3); noise is relative to the mesh size."""
    g = torch.Generator().manual_seed(seed)
    h = v[:, 2:3] - v[:, 2].min()
    size = float((v.max(0).values - v.min(0).values).norm())
    if kind == "bend":
        return (_rot(1, 0.8 * h[:, 0] / size) @ v[:, :, None])[:, :, 0]
    if kind == "twist":
        return (_rot(2, 2.0 * h[:, 0] / size) @ v[:, :, None])[:, :, 0]
    if kind == "noise":
        return v + 0.02 * size * torch.randn(v.shape, generator=g, dtype=v.dtype)
    raise AssertionError(kind)


def _batch(mesh, dtype, kinds=("bend", "twist", "noise")):
    v, f = mesh
    v = torch.as_tensor(v, dtype=dtype)
    rest = v.expand(len(kinds), *v.shape).contiguous()
    guess = torch.stack([_deform(v, k, seed=i) for i, k in enumerate(kinds)])
    # Noise on every guess too, so no sample is an exact isometry of the rest mesh.
    g = torch.Generator().manual_seed(7)
    size = float((v.max(0).values - v.min(0).values).norm())
    guess = guess + 0.003 * size * torch.randn(guess.shape, generator=g, dtype=dtype)
    return rest, guess, torch.as_tensor(f), size


def _anchors(num_vertices, batch, per_sample, fraction=0.05, seed=0):
    g = torch.Generator().manual_seed(seed)
    k = max(1, int(fraction * num_vertices))
    if not per_sample:
        return torch.randperm(num_vertices, generator=g)[:k]
    return torch.stack([torch.randperm(num_vertices, generator=g)[:k] for _ in range(batch)])


@pytest.fixture(params=["sphere", "capsule"])
def mesh(request):
    return request.getfixturevalue(request.param)


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("per_sample", [False, True])
def test_cg_backends_match_reference(mesh, dtype, per_sample, backend):
    rest, guess, faces, size = _batch(mesh, dtype)
    anchors = _anchors(rest.shape[1], rest.shape[0], per_sample)
    out = arap(rest, guess, faces, anchors, backend=backend)
    ref = arap(rest, guess, faces, anchors, backend="numpy")
    assert out.shape == guess.shape and out.dtype == dtype and ref.dtype == dtype
    err = float((out.double() - ref.double()).norm(dim=-1).max()) / size
    assert err < (TOL64 if dtype == torch.float64 else TOL32), err
    # The comparison means something only if ARAP moved the vertices well beyond that bound.
    moved = float((ref.double() - guess.double()).norm(dim=-1).max()) / size
    assert moved > 100 * TOL64
    assert out.arap_stats.converged and out.arap_stats.cg_iterations.max() > 0


def test_ell_adjacency_holds_the_one_ring(capsule):
    """The CG's fixed-width gather: the capsule's poles (degree 16) exercise the overflow part."""
    from warpshape.kernels.cg import ell_adjacency
    from warpshape.mesh import Template

    t = Template.from_faces(capsule[1], len(capsule[0]))
    assert t.degrees.max() > 8
    ell, ell_diag, extra_ptr, extra_idx = ell_adjacency(t.adj_indptr, t.adj_indices, 8)
    for i in range(t.num_vertices):
        slots = ell[:, i]
        pads = int((slots == i).sum())
        got = sorted([int(j) for j in slots if j != i] + list(extra_idx[extra_ptr[i] : extra_ptr[i + 1]]))
        assert got == sorted(t.neighbours(i).tolist())
        assert ell_diag[i] == t.degrees[i] + pads


def test_rotations_are_proper_and_match_numpy():
    """wp.svd3's sign convention: ``V U^T`` must be the reflection-fixed Kabsch rotation."""
    import warp as wp

    from warpshape import warp_runtime as _warp
    from warpshape.kernels.arap import fit_rotations

    _warp.init()
    rng = np.random.default_rng(3)
    s = rng.standard_normal((1, 64, 3, 3))
    s[0, ::2] *= -1.0  # half of them with det < 0
    s[0, 1] = 0.0  # a collapsed cell
    out = wp.zeros((1, 64), dtype=wp.mat33d)
    wp.launch(fit_rotations, 64, inputs=[0, wp.array(s, dtype=wp.mat33d)], outputs=[out])
    r = out.numpy()[0]
    assert np.all(np.isfinite(r))
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    np.testing.assert_allclose(r[1], np.eye(3), atol=1e-12)
    u, _, vt = np.linalg.svd(s[0])
    d = np.sign(np.linalg.det(np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)))
    u[:, :, 2] *= d[:, None]
    ref = np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)
    np.testing.assert_allclose(np.delete(r, 1, 0), np.delete(ref, 1, 0), atol=1e-6)


@pytest.mark.parametrize("backend", ["warp", "torch", "numpy"])
def test_rigid_motion_is_kept(sphere, backend):
    v = torch.as_tensor(sphere[0])
    q = _rot(0, torch.tensor(0.7, dtype=v.dtype)) @ _rot(2, torch.tensor(-1.1, dtype=v.dtype))
    guess = (v @ q.T + torch.tensor([0.3, -2.0, 1.0], dtype=v.dtype))[None].repeat(2, 1, 1)
    out = arap(v[None].repeat(2, 1, 1), guess, sphere[1], _anchors(len(v), 2, True), backend=backend)
    assert float((out - guess).abs().max()) < 1e-6


@pytest.mark.parametrize("backend", ["warp", "torch", "numpy"])
def test_one_iteration_does_not_raise_energy(capsule, backend):
    rest, guess, faces, _ = _batch(capsule, torch.float64)
    out = arap(rest, guess, faces, _anchors(rest.shape[1], 3, True), backend=backend)
    before, after = arap_energy(rest, guess, faces), arap_energy(rest, out, faces)
    assert torch.all(after <= before * (1 + 1e-9)), (before, after)
    assert torch.all(after < 0.9 * before)


def test_iterations_converge_to_reference(capsule):
    rest, guess, faces, size = _batch(capsule, torch.float64)
    anchors = _anchors(rest.shape[1], 3, True)
    ref = arap(rest, guess, faces, anchors, iterations=30, backend="numpy")
    energies, dists = [], []
    y = guess
    for _ in range(8):
        y = arap(rest, y, faces, anchors, tol=1e-9)
        energies.append(arap_energy(rest, y, faces))
        dists.append(float((y - ref).norm(dim=-1).max()) / size)
    energies = torch.stack(energies)
    assert torch.all(energies[1:] <= energies[:-1] * (1 + 1e-9)), energies
    # ARAP with 5 % anchors converges slowly (first order), but steadily towards the fixed point.
    assert all(b < a for a, b in zip(dists, dists[1:])) and dists[-1] < 0.7 * dists[0], dists
    # Several iterations in one call are the same as chained calls, and agree with the reference.
    many = arap(rest, guess, faces, anchors, iterations=30, tol=1e-9)
    assert float((many - ref).norm(dim=-1).max()) / size < TOL64


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("backend", ["warp", "torch", "numpy"])
def test_anchors_exact_and_output_like_guess(sphere, dtype, backend):
    rest, guess, faces, _ = _batch(sphere, dtype)
    guess.requires_grad_(True)
    anchors = _anchors(rest.shape[1], 3, True)
    out = arap(rest, guess, faces, anchors, backend=backend)
    assert out.shape == guess.shape and out.dtype == guess.dtype and out.device == guess.device
    assert not out.requires_grad and out.data_ptr() != guess.data_ptr()
    for b in range(3):
        assert torch.equal(out[b, anchors[b]], guess.detach()[b, anchors[b]])
    # A single mesh (V, 3) with (K,) anchors works the same.
    one = arap(rest[0], guess[0], faces, anchors[0], backend=backend)
    assert one.shape == guess.shape[1:]
    assert torch.allclose(one, out[0], atol=1e-6 if dtype == torch.float64 else 1e-4)


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_batch_equals_per_sample(capsule, backend):
    rest, guess, faces, _ = _batch(capsule, torch.float64)
    anchors = _anchors(rest.shape[1], 3, True)
    out = arap(rest, guess, faces, anchors, backend=backend)
    for b in range(3):
        single = arap(rest[b : b + 1], guess[b : b + 1], faces, anchors[b : b + 1], backend=backend)
        # Each mesh is an independent set of CG systems: the same arithmetic, batch or not.
        assert torch.allclose(single[0], out[b], atol=1e-12, rtol=0)


def test_solver_reuse_and_stats(sphere):
    rest, guess, faces, _ = _batch(sphere, torch.float32)
    solver = ARAPSolver(faces, rest.shape[1], "cpu")
    a = solver(rest, guess, _anchors(rest.shape[1], 3, True, seed=1))
    b = solver(rest, guess, _anchors(rest.shape[1], 3, True, seed=2))
    assert not torch.equal(a, b)  # different anchors, different result, same buffers
    st = solver.last_stats
    assert st.cg_iterations.shape == (1, 3, 3) and st.residuals.shape == (1, 3, 3)
    assert np.all(st.residuals <= 1e-6) and np.all(st.cg_iterations > 0)
    # The unfused local step (S stored, then the SVD kernel) computes the same thing.
    solver.fused_local_step = False
    c = solver(rest, guess, _anchors(rest.shape[1], 3, True, seed=2))
    assert torch.allclose(b, c, atol=1e-6, rtol=0)


def test_torch_backend_is_the_warp_cg_in_torch(capsule):
    """Same systems, same stopping rule: in float64 the torch backend takes Warp's iteration counts, in
    every ARAP iteration, and lands on Warp's answer to rounding. A system that kept iterating after it
    converged (or stopped early) would move the answer by far more than that."""
    rest, guess, faces, size = _batch(capsule, torch.float64)
    anchors = _anchors(rest.shape[1], 3, True)
    w = arap(rest, guess, faces, anchors, iterations=3)
    t = arap(rest, guess, faces, anchors, iterations=3, backend="torch")
    assert t.arap_stats.cg_iterations.shape == (3, 3, 3) and t.arap_stats.converged
    assert np.array_equal(t.arap_stats.cg_iterations, w.arap_stats.cg_iterations)
    assert len(np.unique(w.arap_stats.cg_iterations[0])) > 1  # systems stop at different iterations
    assert float((t - w).abs().max()) < 1e-12 * size
    np.testing.assert_allclose(t.arap_stats.residuals, w.arap_stats.residuals, rtol=1e-6)


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_nonconvergence_warns(capsule, backend):
    rest, guess, faces, _ = _batch(capsule, torch.float64)
    with pytest.warns(RuntimeWarning, match=r"did not reach relative residual 1e-06 within 1 iterations"):
        out = arap(rest, guess, faces, _anchors(rest.shape[1], 3, False), max_iter=1, backend=backend)
    assert not out.arap_stats.converged and torch.isfinite(out).all()


@pytest.mark.parametrize("backend", ["warp", "torch", "numpy"])
def test_degenerate_cells_give_no_nan(sphere, backend):
    v, f = sphere
    rest = torch.as_tensor(v).clone()
    guess = _deform(rest, "bend")
    # A collapsed cell in the guess (one-ring on one point), a flat patch in the rest mesh, and a
    # whole guess collapsed to a point: S_i = 0, rank-deficient S_i, every S_i = 0.
    ring = np.unique(f[np.any(f == 0, axis=1)])
    guess[ring] = guess[0].clone()
    rest[:, 2] = torch.where(rest[:, 2] > 0.8, 0.8, rest[:, 2])
    anchors = _anchors(len(v), 1, False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = arap(rest, guess, f, anchors, backend=backend)
    assert torch.isfinite(out).all()
    point = torch.zeros_like(guess)
    out = arap(rest, point, f, anchors, backend=backend)
    assert torch.isfinite(out).all()


def _bad_inputs(sphere):
    v, f = sphere
    rest = torch.as_tensor(v)
    guess = rest + 0.01
    V = len(v)
    ok = torch.arange(0, V, 20)
    nan = guess.clone()
    nan[5, 1] = float("nan")
    inf = rest.clone()
    inf[3, 0] = float("inf")
    return {
        "shape mismatch": (rest, guess[:-1], f, ok, r"differ in shape"),
        "batch vs single": (rest[None], guess, f, ok, r"differ in shape"),
        "not xyz": (rest[:, :2], guess[:, :2], f, ok, r"expected shape"),
        "dtype mismatch": (rest.float(), guess, f, ok, r"differ in dtype"),
        "integer points": (rest.long(), guess.long(), f, ok, r"float32 or float64"),
        "too few vertices": (rest[:-3], guess[:-3], f, ok, r"out of range"),
        "V not matching faces": (rest, guess, f[:, ::-1] + V, ok, r"out of range"),
        "nan guess": (rest, nan, f, ok, r"guess: contains NaN"),
        "inf rest": (inf, guess, f, ok, r"rest: contains NaN"),
        "anchor out of range": (rest, guess, f, torch.tensor([0, V]), r"out of range"),
        "negative anchor": (rest, guess, f, torch.tensor([-1, 4]), r"out of range"),
        "repeated anchor": (rest, guess, f, torch.tensor([3, 9, 3]), r"vertex 3 repeated"),
        "empty anchors": (rest, guess, f, torch.tensor([], dtype=torch.long), r"empty anchor set"),
        "float anchors": (rest, guess, f, ok.double(), r"integer vertex indices"),
        "anchors batch mismatch": (rest[None].repeat(2, 1, 1), guess[None].repeat(2, 1, 1), f,
                                   ok[None].repeat(3, 1), r"does not match a batch"),
        "bad faces": (rest, guess, f[:, :2], ok, r"faces"),
    }


@pytest.mark.parametrize("backend", ["warp", "torch", "numpy"])
def test_bad_input_raises(sphere, backend):
    for name, (r, g, f, a, msg) in _bad_inputs(sphere).items():
        with pytest.raises(ValueError, match=msg):
            arap(r, g, f, a, backend=backend)
            pytest.fail(f"no ValueError for {name}")
    v = torch.as_tensor(sphere[0])
    for kwargs, msg in (({"iterations": 0}, "iterations"), ({"tol": -1.0}, "tol"), ({"max_iter": 0}, "max_iter"),
                        ({"backend": "cholmod"}, "backend")):
        with pytest.raises(ValueError, match=msg):
            arap(v, v, sphere[1], torch.arange(4), **{"backend": backend, **kwargs})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [1, 3, 5])
@pytest.mark.parametrize("rows_per_block", [None, 37])
def test_result_does_not_depend_on_the_thread_count(capsule, dtype, batch, rows_per_block, monkeypatch):
    """CPU launches split over cells (kernels/launch.py; the CG's over (row block, mesh), kernels/cg.py):
    any thread count gives the same bits, for B = 1, B not divisible by the threads, more threads than
    meshes, and row blocks of the default size or of 37 rows (blocks of unequal length, cells not
    divisible by the threads); CG iterations too."""
    from warpshape.kernels import cg as C
    from warpshape.kernels import launch as L

    monkeypatch.setattr(L, "MIN_CHUNK_WORK", 1)  # split even these small launches
    if rows_per_block:
        monkeypatch.setattr(C, "ROWS_PER_BLOCK", rows_per_block)
    rest, guess, faces, _ = _batch(capsule, dtype, kinds=("bend", "twist", "noise", "bend", "twist")[:batch])
    anchors = _anchors(rest.shape[1], batch, True)
    solver = ARAPSolver(faces, rest.shape[1])
    assert solver.row_blocks(batch) == (-(-rest.shape[1] // rows_per_block) if rows_per_block else
                                        C.row_blocks(rest.shape[1], 1))
    threads = torch.get_num_threads()
    runs = []
    try:
        for n in (1, 2, 3, 7):
            torch.set_num_threads(n)
            out = solver(rest, guess, anchors, iterations=2)
            runs.append((out, solver.last_stats.cg_iterations.copy()))
    finally:
        torch.set_num_threads(threads)
    for out, its in runs[1:]:
        assert torch.equal(out, runs[0][0])
        assert np.array_equal(its, runs[0][1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_row_blocks_change_only_the_rounding(capsule, dtype, monkeypatch):
    """The CG's row blocks change the order of its sums, not its answer: one block per mesh and blocks
    of 29 rows give the same meshes to the CG's tolerance, each converged."""
    from warpshape.kernels import cg as C

    rest, guess, faces, _ = _batch(capsule, dtype, kinds=("bend", "twist", "noise"))
    anchors = _anchors(rest.shape[1], 3, True)
    outs = []
    for rows in (10**9, 29):
        monkeypatch.setattr(C, "ROWS_PER_BLOCK", rows)
        solver = ARAPSolver(faces, rest.shape[1])
        outs.append(solver(rest, guess, anchors, tol=1e-7 if dtype == torch.float64 else 1e-5))
        assert solver.last_stats.converged
    assert ARAPSolver(faces, rest.shape[1]).row_blocks(3) > 1
    scale = float((rest.amax(1) - rest.amin(1)).norm(dim=-1).max())
    assert float((outs[0] - outs[1]).abs().max()) < (1e-5 if dtype == torch.float64 else 1e-3) * scale


def _two_spheres(sphere):
    v, f = sphere
    verts = np.concatenate([v, v + np.array([3.0, 0.0, 0.0])])
    faces = np.concatenate([f, f + len(v)])
    return verts, faces


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_component_without_anchor_keeps_the_guess_centroid(sphere, dtype):
    """Two spheres, anchors on the first only: the second's translation is free. Both backends hold one
    of its vertices, then move it so its centroid is the guess's, and agree; the stats say so."""
    verts, faces = _two_spheres(sphere)
    n = len(sphere[0])
    v = torch.as_tensor(verts, dtype=dtype)
    guess = torch.stack([_deform(v, "bend"), _deform(v, "noise", seed=2)])
    g = torch.Generator().manual_seed(1)
    anchors = torch.stack([torch.randperm(n, generator=g)[:20] for _ in range(2)])
    anchors[1, :10] += n  # sample 1 anchors both spheres
    rest = v.expand(2, -1, -1)
    warp_out = arap(rest, guess, faces, anchors, backend="warp")
    torch_out = arap(rest, guess, faces, anchors, backend="torch")
    ref = arap(rest, guess, faces, anchors, backend="numpy")
    for out in (warp_out, torch_out, ref):
        assert torch.isfinite(out).all()
        assert out.arap_stats.unanchored_components.tolist() == [1, 0]
        torch.testing.assert_close(out[0, n:].double().mean(0), guess[0, n:].double().mean(0), atol=1e-5, rtol=0)
    size = float((v.max(0).values - v.min(0).values).norm())
    tol = TOL64 if dtype == torch.float64 else TOL32
    assert float((warp_out - ref).abs().max()) < tol * size
    assert float((torch_out - ref).abs().max()) < tol * size
    # The free component is solved, not left at the guess: its ARAP energy drops.
    e0 = arap_energy(v[n:], guess[0, n:], sphere[1])
    for out in (warp_out, torch_out):
        assert float(arap_energy(v[n:], out[0, n:], sphere[1])) < 0.5 * float(e0)


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("scale", [1e11, 1e-12])
def test_far_out_of_range_coordinates_are_solved_in_float32(sphere, scale, backend):
    """ARAP commutes with scaling: float32 meshes of 1e11 (whose squares overflow float32) or 1e-12 units
    give the scaled float64 reference answer, finite and converged."""
    v = torch.as_tensor(sphere[0])
    guess = _deform(v, "bend")[None]
    anchors = _anchors(len(v), 1, True)
    ref = arap(v[None], guess, sphere[1], anchors, backend="numpy")
    out = arap((v * scale).float()[None], (guess * scale).float(), sphere[1], anchors, backend=backend)
    assert torch.isfinite(out).all() and out.arap_stats.converged
    assert float((out.double() / scale - ref).abs().max()) < TOL32 * 2


def test_non_finite_result_is_never_converged(sphere):
    """Whatever makes an iterate non-finite, its mesh reports an inf residual: never converged."""
    v = torch.as_tensor(sphere[0], dtype=torch.float32)
    guess = torch.stack([_deform(v, "bend"), _deform(v, "twist")])
    solver = ARAPSolver(sphere[1], len(v))
    work = solver.workspace(v.expand(2, -1, -1), guess, _anchors(len(v), 2, True))
    work.solve(1)
    its, res = work.cg_finish(int(work.stats.cg_iterations.max()))
    assert np.all(res <= 1e-6)
    work.y[1, 5, 0] = float("nan")
    its, res = work.cg_finish(int(work.stats.cg_iterations.max()))
    assert np.all(res[0] <= 1e-6) and np.all(np.isinf(res[1]))
    stats = work.stats
    stats.residuals = res[None]
    with pytest.warns(RuntimeWarning, match="not finite"):
        from warpshape.arap.common import warn_unconverged

        warn_unconverged(stats)


def test_anchors_only_on_unused_vertices_leave_the_mesh_unanchored(sphere):
    """An anchor on a vertex no face uses holds nothing: the mesh is one unanchored component, in both
    backends alike (held at its lowest vertex, then recentred on the guess)."""
    v, f = sphere
    verts = np.concatenate([v, [[5.0, 5.0, 5.0]]])  # one vertex no face uses
    x = torch.as_tensor(verts)
    guess = _deform(x, "bend")[None]
    anchors = torch.tensor([[len(verts) - 1]])
    outs = [arap(x[None], guess, f, anchors, backend=b) for b in ("numpy", "warp", "torch")]
    for out in outs:
        assert out.arap_stats.unanchored_components.tolist() == [1]
        torch.testing.assert_close(out[0, :-1].mean(0), guess[0, :-1].mean(0), atol=1e-9, rtol=0)
        assert float((out - outs[0]).abs().max()) < TOL64


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("dtype, tiny", [(torch.float32, 1e-39), (torch.float64, 1e-310)])
def test_subnormal_coordinates_give_a_finite_answer(sphere, dtype, tiny, backend):
    v = torch.as_tensor(sphere[0])
    guess = _deform(v, "bend")[None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the CG on such inputs may not converge
        out = arap((v * tiny).to(dtype)[None], (guess * tiny).to(dtype), sphere[1], _anchors(len(v), 1, True),
                   backend=backend)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_anchors_stay_bit_exact_when_the_mesh_is_rescaled(sphere, backend):
    """A far-out vertex makes the solver rescale by a power of two; an anchor tiny enough to go subnormal
    on the way must still come back bit-exact."""
    v = torch.as_tensor(sphere[0], dtype=torch.float32)
    guess = _deform(v, "bend")[None].clone()
    guess[0, 0] = 1e30
    guess[0, 1] = 1.2345e-9
    anchors = torch.tensor([[0, 1, 2, 3]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = arap(v[None], guess, sphere[1], anchors, backend=backend)
    assert torch.equal(out[0, :4], guess[0, :4])
