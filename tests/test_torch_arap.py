"""The plain-torch ARAP counterpart that the profiler times the kernels against must itself be right."""

from __future__ import annotations

import numpy as np
import torch

from warpshape.arap import arap, reference_operators, reference_rhs, reference_rotations
from warpshape.synthetic import closed_mesh, deformed_batch, random_anchors
from warpshape.arap import TorchARAP


def test_each_step_and_the_whole_iteration_match_the_reference():
    v, f = closed_mesh(400)
    rest, guess = deformed_batch(v, 3, dtype=torch.float64)
    anchors = random_anchors(3, len(v))
    t = TorchARAP(f, len(v), "cpu")
    _, src, dst, scatter = reference_operators(f, len(v))
    s = t.covariances(rest, guess)
    rot = t.rotations(s.reshape(-1, 3, 3)).reshape(3, len(v), 3, 3)
    for b in range(3):
        x, y = rest[b].numpy(), guess[b].numpy()
        ref_rot = reference_rotations(x, y, src, dst, scatter)
        np.testing.assert_allclose(rot[b].numpy(), ref_rot, atol=1e-8)
        np.testing.assert_allclose(t.rhs(rest, rot)[b].numpy(), reference_rhs(x, ref_rot, src, dst, scatter), atol=1e-10)
    # The CG in float32, like the Warp float32 path.
    out = t.step(rest.float(), guess.float(), anchors)
    ref = arap(rest, guess, f, anchors, backend="numpy")
    size = float((rest[0].max(0).values - rest[0].min(0).values).norm())
    assert float((out.double() - ref).abs().max()) < 2e-5 * size
    assert torch.equal(torch.gather(out, 1, anchors[..., None].expand(-1, -1, 3)),
                       torch.gather(guess.float(), 1, anchors[..., None].expand(-1, -1, 3)))


def test_the_earlier_import_path_is_the_same_code():
    import warpshape.arap as arap_package
    import warpshape.torch_arap as earlier

    assert earlier.TorchARAP is arap_package.TorchARAP
