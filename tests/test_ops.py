"""warpshape.ops / warpshape.layers: Warp kernels against torch references, gradients, bad input (the quiet
start is checked in test_kernels.py's fresh processes)."""

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from warpshape.hierarchy import build_hierarchy
from warpshape.layers import Pool, SpiralConv, selected_rows
from warpshape.ops import CSR, sparse_matmul, spiral_gather, spiral_index
from warpshape.spirals import build_spirals


@pytest.fixture(scope="module")
def spirals(sphere):
    v, f = sphere
    return build_spirals(f, len(v), 9)


@pytest.fixture(scope="module")
def padded_spirals():
    """A small table with padding entries (index V = 6); vertex 3 is read only by its own spiral."""
    v = 6
    s = torch.tensor([[0, 1, 2], [1, 2, 6], [2, 0, 1], [3, 6, 6], [4, 0, 6], [5, 4, 0]])
    return s, v


@pytest.mark.parametrize("channels", [5, 2, 10, 3, 6, 8])  # scalar, vec2 (x1, x5), vec3 (x1, x2), vec4
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gather_matches_index_select(spirals, dtype, channels):
    x = torch.randn(3, spirals.shape[0], channels, dtype=dtype)
    a = spiral_gather(x, spirals)
    b = spiral_gather(x, spirals, backend="torch")
    assert a.shape == (3, spirals.shape[0], 9 * channels) and a.dtype == dtype
    # A gather copies values, so both backends agree bit for bit.
    assert torch.equal(a, b)
    # And the layout is out[b, v, l*C + c] = x[b, s[v, l], c].
    torch.testing.assert_close(a.reshape(3, -1, 9, channels)[1, 17, 4], x[1, spirals[17, 4]], rtol=0, atol=0)


@pytest.mark.parametrize("channels", [3, 6, 4])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gather_backward_matches_torch(spirals, dtype, channels):
    x1 = torch.randn(2, spirals.shape[0], channels, dtype=dtype, requires_grad=True)
    x2 = x1.detach().clone().requires_grad_(True)
    g = torch.randn(2, spirals.shape[0], 9 * channels, dtype=dtype)
    spiral_gather(x1, spirals).backward(g)
    spiral_gather(x2, spirals, backend="torch").backward(g)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    torch.testing.assert_close(x1.grad, x2.grad, rtol=tol, atol=tol)


def test_gather_gradcheck(padded_spirals):
    s, v = padded_spirals
    x = torch.randn(2, v, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: spiral_gather(t, s), (x,))
    assert torch.autograd.gradgradcheck(lambda t: spiral_gather(t, s) ** 2, (x,))


@pytest.mark.parametrize("channels", [1, 2, 4])
def test_padding_gives_zeros_and_no_gradient(padded_spirals, channels):
    s, v = padded_spirals
    x = torch.randn(1, v, channels, dtype=torch.float64, requires_grad=True)
    y = spiral_gather(x, s)
    out = y.reshape(1, v, 3, channels)
    assert torch.all(out[0, 3, 1:] == 0) and torch.all(out[0, 1, 2] == 0)
    # The gradient of x[u] counts exactly how often u is read, padding never.
    y.sum().backward()
    counts = torch.bincount(s.reshape(-1), minlength=v + 1)[:v].to(torch.float64)
    torch.testing.assert_close(x.grad[0, :, 0], counts)


def test_gather_bad_input(spirals):
    x = torch.randn(2, spirals.shape[0], 3)
    with pytest.raises(ValueError, match="indices must lie"):
        spiral_gather(x, torch.full_like(spirals, spirals.shape[0] + 1))
    with pytest.raises(ValueError, match="indices must lie"):
        spiral_gather(x, spirals - 1)
    with pytest.raises(ValueError, match="vertices|rows"):
        spiral_gather(x[:, :-1], spirals)
    with pytest.raises(ValueError, match="shape"):
        spiral_gather(x[0], spirals)
    with pytest.raises(ValueError, match="dtype"):
        spiral_gather(x.to(torch.int32), spirals)
    with pytest.raises(ValueError, match="integer"):
        spiral_gather(x, spirals.float())
    with pytest.raises(ValueError, match="backend"):
        spiral_gather(x, spirals, backend="numpy")


def _random_sparse(rows, cols, nnz_per_row, seed=0):
    rng = np.random.default_rng(seed)
    r = np.repeat(np.arange(rows), nnz_per_row)
    c = rng.integers(0, cols, size=len(r))
    return sp.csr_matrix((rng.standard_normal(len(r)), (r, c)), shape=(rows, cols))


@pytest.mark.parametrize("channels", [5, 2, 10, 3, 6, 8])  # scalar, vec2 (x1, x5), vec3 (x1, x2), vec4
@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_sparse_matmul_matches_scipy(backend, channels):
    m = _random_sparse(40, 30, 3)
    x = torch.randn(2, 30, channels, dtype=torch.float64)
    y = sparse_matmul(x, CSR.from_scipy(m, torch.float64), backend=backend)
    expected = np.stack([m @ x[i].numpy() for i in range(2)])
    np.testing.assert_allclose(y.numpy(), expected, rtol=1e-12, atol=1e-12)



@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sparse_matmul_loop_orders_give_the_same_bits(dtype):
    # A row of one vector element (C = 4: one vec4) sums in a register, a wider row (C = 5: five
    # scalars; C = 8: two vec4) with the nonzeros outside the channels; each output is the same
    # sequence of roundings either way, so the shared channels agree to the bit.
    m = _random_sparse(50, 40, 4, seed=3).tolil()
    m[7, :] = 0  # an empty row in both orders
    m = m.tocsr()
    m.eliminate_zeros()
    a = CSR.from_scipy(m, dtype)
    x = torch.randn(3, 40, 8, dtype=dtype)
    y4 = sparse_matmul(x[..., :4], a)
    for wide in (x[..., :5], x):
        assert torch.equal(sparse_matmul(wide, a)[..., :4], y4)
    assert torch.all(y4[:, 7] == 0)

def test_sparse_matmul_gradcheck_and_empty_rows():
    m = _random_sparse(12, 9, 2).tolil()
    m[4, :] = 0  # an empty row must give zeros
    m = m.tocsr()
    m.eliminate_zeros()
    a = CSR.from_scipy(m, torch.float64)
    x = torch.randn(2, 9, 3, dtype=torch.float64, requires_grad=True)
    assert torch.all(sparse_matmul(x, a)[:, 4] == 0)
    assert torch.autograd.gradcheck(lambda t: sparse_matmul(t, a), (x,))
    with pytest.raises(ValueError, match="rows"):
        sparse_matmul(torch.randn(2, 8, 3), a)


@pytest.mark.parametrize("c_in,c_out", [(3, 8), (8, 3)])
def test_spiral_conv_forms_agree(spirals, c_in, c_out):
    torch.manual_seed(0)
    gather = SpiralConv(c_in, c_out, spirals, form="gather").double()
    gsum = SpiralConv(c_in, c_out, spirals, form="gather-sum").double()
    ref = SpiralConv(c_in, c_out, spirals, backend="torch").double()
    gsum.load_state_dict(gather.state_dict())
    ref.load_state_dict(gather.state_dict())
    x = torch.randn(2, spirals.shape[0], c_in, dtype=torch.float64, requires_grad=True)
    ys = [m(x) for m in (gather, gsum, ref)]
    for y in ys[1:]:
        torch.testing.assert_close(y, ys[0], rtol=1e-12, atol=1e-12)
    grads = [torch.autograd.grad(y.square().sum(), [x, m.layer.weight]) for y, m in zip(ys, (gather, gsum, ref))]
    for g in grads[1:]:
        for a, b in zip(g, grads[0]):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    assert SpiralConv(c_in, c_out, spirals).form == ("gather-sum" if c_out < c_in else "gather")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("backend,form", [("warp", "gather"), ("warp", "gather-sum"), ("torch", "gather")])
@pytest.mark.parametrize("c_in,c_out", [(3, 8), (8, 3)])
def test_spiral_conv_at_some_rows_is_the_conv_then_those_rows(spirals, backend, form, c_in, c_out, dtype):
    torch.manual_seed(1)
    v = spirals.shape[0]
    rows = torch.randperm(v)[: v // 4]  # in any order, as a selection's kept vertices come
    full = SpiralConv(c_in, c_out, spirals, backend=backend, form=form).to(dtype)
    part = SpiralConv(c_in, c_out, spirals, backend=backend, form=form, rows=rows).to(dtype)
    part.load_state_dict(full.state_dict())  # same persistent state: old checkpoints load
    x = torch.randn(3, v, c_in, dtype=dtype, requires_grad=True)
    y = part(x)
    assert y.shape == (3, len(rows), c_out) and y.dtype == dtype
    # The same numbers a whole-mesh conv gives at those rows. The gather-sum form sums each row in the
    # same order either way, so its bits are the same; the gather form's Linear over fewer rows may
    # round differently in another BLAS.
    tol = 1e-13 if dtype == torch.float64 else 1e-6
    if form == "gather-sum":
        assert torch.equal(y, full(x)[:, rows])
    else:
        torch.testing.assert_close(y, full(x)[:, rows], rtol=tol, atol=tol)
    g = torch.randn_like(y)
    gx, gw = torch.autograd.grad(y, [x, part.layer.weight], g)
    # Its gradients are the whole conv's with the other rows' output gradients zero.
    g_full = torch.zeros(3, v, c_out, dtype=dtype)
    g_full[:, rows] = g
    fx, fw = torch.autograd.grad(full(x), [x, full.layer.weight], g_full)
    # float32: the weight gradient sums 3 R rows here and 3 V rows (zeros among them) there, in blocks
    # that depend on the row count and the thread count.
    tol = 1e-12 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(gx, fx, rtol=tol, atol=tol)
    torch.testing.assert_close(gw, fw, rtol=tol, atol=tol)
    assert f"rows={len(rows)} of {v}" in repr(part)


def test_auto_form_weighs_the_rows_against_the_inputs(spirals):
    v = spirals.shape[0]
    quarter = torch.arange(0, v, 4)
    # A whole mesh: gather-sum where C_out < C_in. A quarter of the rows: the gather form moves
    # R * L * C_in numbers where gather-sum still multiplies all V inputs, V * L * C_out.
    assert SpiralConv(8, 3, spirals).form == "gather-sum"
    assert SpiralConv(8, 3, spirals, rows=quarter).form == "gather"
    assert SpiralConv(16, 3, spirals, rows=quarter).form == "gather-sum"


def test_spiral_conv_at_some_rows_with_padding(padded_spirals):
    s, v = padded_spirals
    rows = torch.tensor([5, 1, 3])  # 3's spiral is mostly padding
    for form in ("gather", "gather-sum"):
        torch.manual_seed(2)
        full = SpiralConv(3, 2, s, form=form).double()
        conv = SpiralConv(3, 2, s, form=form, rows=rows).double()
        conv.load_state_dict(full.state_dict())
        x = torch.randn(2, v, 3, dtype=torch.float64, requires_grad=True)
        torch.testing.assert_close(conv(x), full(x)[:, rows], rtol=1e-13, atol=1e-13)
        assert torch.autograd.gradcheck(conv, (x,))
        assert torch.autograd.gradgradcheck(lambda t: conv(t) ** 2, (x,))


def test_spiral_rows_bad_input(spirals):
    v = spirals.shape[0]
    for rows, message in [(torch.tensor([0, v]), rf"rows: index {v} out of range \[0, {v}\)"),
                          (torch.tensor([-1]), rf"rows: index -1 out of range \[0, {v}\)"),
                          (torch.tensor([[0, 1]]), "rows: expected a 1-D tensor"),
                          (torch.tensor([0.0]), "rows: expected integers")]:
        with pytest.raises(ValueError, match=message):
            SpiralConv(3, 4, spirals, rows=rows)
    x = torch.randn(2, v, 3)
    # A plain table of fewer rows is another mesh's, not a subset: only a SpiralIndex says which V it reads.
    with pytest.raises(ValueError, match="rows, x has"):
        spiral_gather(x, spirals[:10])
    index = spiral_index(spirals[:10], num_vertices=v)
    assert spiral_gather(x, index).shape == (2, 10, 9 * 3)
    with pytest.raises(ValueError, match="vertices|rows"):
        spiral_gather(x[:, :-1], index)
    with pytest.raises(ValueError, match="indices must lie"):
        spiral_index(spirals[:10], num_vertices=v - 100)


def test_selected_rows_reads_a_selection_only(sphere):
    v, f = sphere
    levels = build_hierarchy(v, f, factors=(4,))
    down = CSR.from_scipy(levels[1].down, torch.float64)
    keep = selected_rows(down)
    assert keep is not None and torch.equal(keep, torch.as_tensor(levels[1].down.indices).long())
    assert selected_rows(CSR.from_scipy(levels[1].up, torch.float64)) is None  # barycentric rows
    scaled = CSR(down.indptr, down.indices, down.values * 2, down.shape)
    assert selected_rows(scaled) is None
    n = down.shape[0]  # an empty row, and a row of two ones, are not selections either
    empty = CSR.from_coo(torch.arange(1, n), down.indices.long()[1:], torch.ones(n - 1), down.shape, torch.float64)
    two = CSR.from_coo(torch.cat([torch.arange(n), torch.zeros(1, dtype=torch.long)]),
                       torch.cat([down.indices.long(), (down.indices[:1].long() + 1) % down.shape[1]]),
                       torch.ones(n + 1), down.shape, torch.float64)
    assert selected_rows(empty) is None and selected_rows(two) is None


def test_spiral_conv_gradcheck(padded_spirals):
    s, v = padded_spirals
    for form in ("gather", "gather-sum"):
        conv = SpiralConv(3, 2, s, form=form).double()
        x = torch.randn(2, v, 3, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(conv, (x,))
    with pytest.raises(ValueError, match="expected input"):
        conv(torch.randn(2, v, 4, dtype=torch.float64))
    assert "seq_length=3" in repr(conv)


def test_pool_matches_hierarchy(sphere):
    v, f = sphere
    levels = build_hierarchy(v, f, factors=(4,))
    x = torch.randn(2, len(v), 3, dtype=torch.float64)
    down, up = Pool(levels[1].down), Pool(levels[1].up)
    xd = down(x)
    np.testing.assert_allclose(xd[1].numpy(), levels[1].down @ x[1].numpy(), rtol=1e-12)
    np.testing.assert_allclose(up(xd)[0].numpy(), levels[1].up @ xd[0].numpy(), rtol=1e-12)
    torch.testing.assert_close(Pool(levels[1].up, backend="torch")(xd), up(xd))
    # Buffers travel with state_dict.
    assert {"a_indptr", "a_indices", "a_values"} <= set(down.state_dict())
