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
