"""Headless, shaded PNG pictures of meshes, and the ``warpshape-render`` command.

Meshes are drawn with matplotlib's Agg backend as flat-shaded triangles under an orthographic camera;
every figure of several meshes shares one metric scale, so a small cat next to a horse looks small.

Figures (after the paper's):

- :func:`pose_transfer_grid` (Fig. 5): rows are shape sources, columns pose sources, cell ``(r, c)``
  the shape of ``r`` in the pose of ``c``; optionally coloured by per-vertex error in mm.
- :func:`model_pose_transfer_grid`: that grid for a trained model on dataset meshes, with the
  generator's ground truth, centred as ``warpshape-eval`` measures (``Trainer.draw`` and
  ``warpshape-render --checkpoint``).
- :func:`interpolation_strip` (Fig. 6): one or more rows of meshes along a latent path.
- :func:`retrieval_rows` (Fig. 4): each query, then its nearest neighbours.
- :func:`mesh_row`: any meshes side by side (each with its own topology).
- :func:`registration_figure`: an input mesh, the template registered onto it, residual colours.
- :func:`training_curves`: the losses of ``metrics.jsonl`` per epoch.

Conventions: vertices ``(..., V, 3)`` in metres (arrays or tensors), faces ``(F, 3)`` integers.
The camera's frame comes from :class:`View`: the model's up and forward axes, an azimuth about up and
an elevation above the ground. :data:`VIEWS` holds one per built-in dataset, and :func:`dataset_view` picks a dataset's own.

Modules: :mod:`.camera` (views), :mod:`.raster` (one mesh into an Axes: shading, depth order, shadow),
:mod:`.layout` (sheets of panels, shared scale, PNG writing), :mod:`.figures` (the figure layouts),
:mod:`.model_grid` (a model's grid on a dataset), :mod:`.curves` (training curves), :mod:`.style`
(colours and sizes); the ``warpshape-render`` command is :mod:`warpshape.cli.render`.
"""

from .camera import VIEWS, View, dataset_view
from .curves import training_curves
from .figures import interpolation_strip, mesh_row, pose_transfer_grid, registration_figure, retrieval_rows
from .model_grid import grid_indices, model_pose_transfer_grid, strip_indices, transfer_cells
from .raster import Drawn, render_mesh
from .style import DPI, MARGIN_COLOR, PANEL_COLOR, PANEL_INCHES, RESULT_COLOR, SOURCE_COLOR

__all__ = [
    "View",
    "VIEWS",
    "dataset_view",
    "Drawn",
    "render_mesh",
    "mesh_row",
    "pose_transfer_grid",
    "model_pose_transfer_grid",
    "grid_indices",
    "strip_indices",
    "transfer_cells",
    "interpolation_strip",
    "retrieval_rows",
    "registration_figure",
    "training_curves",
    "DPI",
    "PANEL_INCHES",
    "PANEL_COLOR",
    "MARGIN_COLOR",
    "SOURCE_COLOR",
    "RESULT_COLOR",
]
