"""``python -m warpshape.train`` (and ``torchrun ... -m warpshape.train``): the ``warpshape-train`` command."""

import sys

from warpshape.cli.train import main

sys.exit(main())
