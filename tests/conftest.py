"""Shared test set-up: an isolated cache folder and small closed meshes."""

from __future__ import annotations

import os

import numpy as np
import pytest



def pytest_configure(config):
    # Tests never write into the user's cache; a session-wide folder keeps rebuilds cheap within a run.
    import tempfile

    os.environ["WARPSHAPE_CACHE"] = tempfile.mkdtemp(prefix="warpshape-test-cache-")


@pytest.fixture(scope="session")
def sphere():
    """Closed icosphere (642 vertices): ``(vertices float64 (V,3), faces int64 (F,3))``."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@pytest.fixture(scope="session")
def capsule():
    """Closed elongated capsule (bendable like a limb): ``(vertices float64, faces int64)``."""
    import trimesh

    m = trimesh.creation.capsule(height=2.0, radius=0.4, count=[16, 16])
    m.merge_vertices()
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
