"""The orthographic camera: a model's up and forward axes, an azimuth about up, an elevation.

:class:`View` turns world points into camera coordinates (screen right, screen up, depth towards the
eye); :data:`VIEWS` holds one per built-in dataset. Azimuth 0 looks at the model's right side
(``forward x up``, so its forward axis points right on screen), 90 at its front.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_AXES = {"x": 0, "y": 1, "z": 2}


def axis_vector(name: str, what: str) -> np.ndarray:
    """The unit vector of an axis name such as ``"y"``, ``"+z"`` or ``"-x"`` (``what`` names it in errors)."""
    s = str(name).strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXES:
        raise ValueError(f"{what}: expected an axis such as 'y', '+z' or '-x', got {name!r}")
    v = np.zeros(3)
    v[_AXES[s]] = sign
    return v


@dataclass(frozen=True)
class View:
    """An orthographic camera around a model standing on the ground.

    Attributes:
        azimuth: degrees about the up axis; 0 looks at the model's right side (``forward x up``; its
            forward axis points right on screen), 90 looks at its front, -90 at its back.
        elevation: degrees above the ground plane (0: eye level, 90: from above).
        up: the model's up axis, e.g. ``"y"`` or ``"-z"``.
        forward: the model's forward (facing) axis, perpendicular to ``up``.
    """

    azimuth: float = 35.0
    elevation: float = 15.0
    up: str = "y"
    forward: str = "x"

    def basis(self) -> np.ndarray:
        """``(3, 3)`` rows: screen right, screen up, towards the camera (world coordinates)."""
        up = axis_vector(self.up, "view up")
        fwd = axis_vector(self.forward, "view forward")
        if abs(float(up @ fwd)) > 0.5:
            raise ValueError(f"view: forward {self.forward!r} must be perpendicular to up {self.up!r}")
        if not (math.isfinite(self.azimuth) and math.isfinite(self.elevation)) or abs(self.elevation) > 89.9:
            raise ValueError(f"view: elevation must lie in (-90, 90) degrees, got {self.elevation}")
        model_right = np.cross(fwd, up)
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        toward = math.cos(el) * (math.cos(az) * model_right + math.sin(az) * fwd) + math.sin(el) * up
        right = np.cross(up, toward)
        right /= np.linalg.norm(right)
        return np.stack([right, np.cross(toward, right), toward])

    def project(self, vertices: np.ndarray) -> np.ndarray:
        """``(..., 3)`` world points -> ``(..., 3)`` camera coordinates (right, up, depth towards the eye)."""
        return np.asarray(vertices, dtype=np.float64) @ self.basis().T


#: Views for the built-in datasets: the quadruped (``+x`` forward, ``+y`` up) from its front-right
#: three-quarter side, anny's people and hands (``+z`` up, facing ``-y``) from the front-right.
VIEWS = {
    "smal": View(),
    "humans": View(azimuth=60.0, elevation=10.0, up="z", forward="-y"),
    "hands": View(azimuth=60.0, elevation=20.0, up="z", forward="-y"),
    "faces": View(azimuth=70.0, elevation=10.0, up="z", forward="-y"),
}


def resolve_view(view) -> View:
    """A :class:`View` from ``None`` (the default view), a :class:`View`, or a :data:`VIEWS` name."""
    if view is None:
        return View()
    if isinstance(view, View):
        return view
    if isinstance(view, str):
        key = view.lower()
        if key in VIEWS:
            return VIEWS[key]
        raise ValueError(f"view: unknown preset {view!r} (choose from {', '.join(VIEWS)})")
    raise ValueError(f"view: expected a View or a preset name, got {type(view).__name__}")


def dataset_view(name) -> View:
    """The camera of a dataset, by the name it is loaded or was trained under.

    ``name``: a :data:`VIEWS` key (``"smal"``, ``"humans"``, ``"hands"``, ``"faces"``), the quadruped
    stand-in's ``"smal-quadruped"``, or anything else (a user's folder or file), which gets the default
    view. Every picture of a dataset or of a model trained on one uses this, so that anny's people (``+z``
    up) stand upright instead of lying on their backs in the quadruped's ``+y``-up frame.
    """
    key = str(name).lower() if name is not None else ""
    if key == "smal-quadruped":
        key = "smal"
    return VIEWS.get(key, View())
