"""What every warpshape command-line tool shares: the parser that reports a bad argument in one line.

The checks of arguments made before any work (a device this machine does not have, an output that
cannot be written or that is one of the inputs, numbers out of range) are in :mod:`warpshape.checks`;
each raises ``ValueError`` with the message the tools print (``parser.error``: one line, exit code 2).
"""

from __future__ import annotations

import argparse


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line, not its usage block, and exits with code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def os_error_message(exc: OSError) -> str:
    """One line for a failed read or write: ``PATH: reason``."""
    if exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return str(exc)
