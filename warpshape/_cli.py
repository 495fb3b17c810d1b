"""What every warpshape command-line tool shares."""

from __future__ import annotations

import argparse


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line, not its usage block, and exits with code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")
