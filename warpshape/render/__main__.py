"""``python -m warpshape.render``: the ``warpshape-render`` command."""

import sys

from .cli import main

sys.exit(main())
