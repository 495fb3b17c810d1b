"""Colours and sizes that every warpshape picture shares.

Sources (the inputs a figure is about) are a cool blue-grey, outputs a warm clay, so the eye separates
them at a glance; panels sit on a light grey that a shadow can darken. Sizes are in inches, so a
figure grows with its rows and columns and text keeps its size.
"""

from __future__ import annotations

SOURCE_COLOR = (0.56, 0.66, 0.80)
RESULT_COLOR = (0.82, 0.66, 0.50)
PANEL_COLOR = (0.955, 0.955, 0.95)
MARGIN_COLOR = (0.90, 0.92, 0.95)
ERROR_CMAP = "inferno_r"

PANEL_INCHES = 1.7  # width of one mesh panel
LABEL_INCHES = 0.24  # room for a caption under a panel
DPI = 110
