"""humans / hands / faces from the optional anny model. Skipped without anny; tiny sizes, since anny's
first model build takes minutes (it is cached by anny afterwards)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from warpshape.datasets import load


def test_missing_anny_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "anny", None)  # makes `import anny` fail
    with pytest.raises(ImportError, match=r'pip install "warpshape\[anny\]"'):
        load("humans")


@pytest.mark.parametrize("kind", ["humans", "hands", "faces"])
def test_anny_datasets(kind):
    pytest.importorskip("anny")
    from warpshape.datasets import anny_sets

    ds = load(kind, split="all", num_shapes=3, num_poses=2)
    per_subject = 2 * (len(anny_sets.EXPRESSIONS) if kind == "faces" else 1)
    assert ds.name == kind and "anny" in ds.description and len(ds) == 3 * per_subject
    assert ds.vertices.dtype == np.float32 and ds.faces.dtype == np.int64 and ds.subjects.dtype == np.int64
    assert np.abs(ds.vertices.mean(axis=1)).max() < 1e-6
    np.testing.assert_array_equal(ds.subjects, np.repeat(np.arange(3), per_subject))
    idx = np.array([0, len(ds) - 1])
    np.testing.assert_allclose(ds.generate(ds.shape_params[idx], ds.pose_params[idx]), ds.vertices[idx], atol=1e-6)
    height = np.ptp(ds.vertices[..., 2 if kind == "humans" else 1], axis=1)
    assert {"humans": (1.2, 2.2), "hands": (0.1, 0.3), "faces": (0.15, 0.4)}[kind][0] < height.min()
    if kind == "faces":
        assert len(ds.expression_names) == 12
        np.testing.assert_array_equal(np.bincount(ds.expressions), np.full(12, 3 * 2))
        neutral = ds.pose_params.reshape(3, 12, 2, -1)[:, :, 0]
        assert np.all(neutral == 0) and np.all(ds.pose_params.reshape(3, 12, 2, -1)[:, :, 1].max(-1) >= 0.7)
    else:
        _, lo, hi = anny_sets._joint_arrays(kind)
        theta = ds.pose_params.reshape(len(ds), *lo.shape)
        assert np.all(theta >= lo - 1e-6) and np.all(theta <= hi + 1e-6)
    test = load(kind, split="test", num_shapes=3, num_poses=2)
    assert test.num_subjects == 1 and not set(test.subjects) & set(load(kind, num_shapes=3, num_poses=2).subjects)


def test_humans_redraw_bodies_whose_parts_pass_through_each_other():
    """Drawn joint by joint, some bodies put a hand through the head or an arm through the chest; the
    humans data draws those poses again, so none of its bodies interpenetrates."""
    pytest.importorskip("anny")
    from warpshape.datasets import anny_sets

    ds = load("humans", split="all", num_shapes=4, num_poses=8)
    assert not anny_sets.interpenetrating(ds).any()
    np.testing.assert_allclose(ds.generate(ds.shape_params, ds.pose_params), ds.vertices, atol=1e-6)
    # the same subjects in poses drawn as before, without the redraw: the test does find penetrations
    raw = anny_sets._sample_poses("humans", len(ds), np.random.default_rng(3)).reshape(len(ds), -1)
    posed = ds.subset(np.arange(len(ds)))
    posed.vertices = ds.generate(ds.shape_params, raw)
    assert anny_sets.interpenetrating(posed).sum() >= 2
    with pytest.raises(ValueError, match="humans, hands"):
        anny_sets.interpenetrating(load("faces", split="all", num_shapes=3, num_poses=2))
