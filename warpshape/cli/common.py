"""What every warpshape command-line tool shares: the parser, the conventions of its options, and the
one way a command turns a bad input into one line and an exit code.

* A bad argument is one line on stderr and exit code 2 (:class:`ArgumentParser`), before any work; the
  checks made up front (a device this machine does not have, an output that cannot be written or that
  is one of the inputs, numbers out of range) are in :mod:`warpshape.checks`.
* ``--help`` shows every option's default and a few examples (:class:`HelpFormatter`, ``examples=``).
* ``--device`` defaults to the best device this machine has (:func:`add_device_argument`,
  :func:`warpshape.checks.best_device`); ``-o/--output`` always names a file and ``--out`` a folder;
  an option spelled as another command spells a different one is refused with the spelling to use
  (:func:`refuse_option`).
* A command's work is a function of its parsed arguments run by :func:`run`: a ``ValueError`` (the
  checks' and the library's one-line messages, :class:`UsageError` among them), an ``ImportError`` (an
  optional package missing) or an ``OSError`` becomes ``PROG: error: MESSAGE`` and exit code 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEVICE_HELP = "cpu, cuda, cuda:1 ... (default: cuda if this machine has it, else cpu)"
CHECKPOINT_HELP = ("checkpoint.pt written by warpshape-train (or its folder), or a shipped model's name: smal, "
                   "humans, hands, faces (warpshape-models lists them; a path that exists wins)")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the line breaks of the description and the examples, and shows every option's default.

    An option whose help already says its default (``"(default: the preset's)"``), or whose default is
    ``None`` or ``False`` (not given, a flag), is shown as written; any other gets ``(default: X)``.
    """

    def _get_help_string(self, action):
        text = action.help or ""
        # identity, not ==: a default of 0 equals False and must still be shown
        if ("default" in text or action.default is None or action.default is False
                or action.default is argparse.SUPPRESS or action.required):
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        return text + " (default: %(default)s)"


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line, not its usage block, and exits with code 2.

    Args:
        examples: command lines shown under ``examples:`` at the end of ``--help``.
        Other arguments as for :class:`argparse.ArgumentParser` (the formatter defaults to
        :class:`HelpFormatter`).
    """

    def __init__(self, *args, examples=(), **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        if examples and "epilog" not in kwargs:
            kwargs["epilog"] = "examples:\n" + "".join(f"  {line}\n" for line in examples)
        super().__init__(*args, **kwargs)

    def parse_args(self, args=None, namespace=None):
        from .. import messages

        messages.program(self.prog)  # messages about the input name the command that runs
        return super().parse_args(args, namespace)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_device_argument(parser) -> None:
    """``--device`` as every command has it: default ``None``, which :func:`device_from` turns into
    :func:`warpshape.checks.best_device`."""
    parser.add_argument("--device", default=None, help=DEVICE_HELP)


def device_from(spec, option: str = "--device"):
    """``--device`` as given, checked against this machine (:func:`warpshape.checks.parse_device`),
    else :func:`warpshape.checks.best_device`; ``ValueError`` for a device this machine lacks."""
    from ..checks import best_device, parse_device

    return parse_device(spec, option) if spec else best_device()


class _Refused(argparse.Action):
    """An option spelling that is refused, in one line naming the spelling to use."""

    def __init__(self, option_strings, dest, message: str = "", **kwargs):
        kwargs.update(nargs="?", help=argparse.SUPPRESS, default=argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)
        self.message = message

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string}: {self.message}")


def refuse_option(parser, *flags: str, message: str) -> None:
    """Make ``flags`` (hidden from ``--help``) an error: ``PROG: error: FLAG: message``, exit code 2."""
    parser.add_argument(*flags, action=_Refused, message=message, dest=f"_refused_{flags[-1].lstrip('-')}")


def os_error_message(exc: OSError) -> str:
    """One line for a failed read or write: ``PATH: reason``."""
    if exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return str(exc)


class UsageError(ValueError):
    """A bad argument or input file; :func:`run` prints it on one line and exits with code 2."""


def run(parser: argparse.ArgumentParser, body, argv) -> int:
    """Parse ``argv`` with ``parser`` and return ``body(args)``'s exit code (``None``: 0), turning a
    ``ValueError``, ``ImportError`` or ``OSError`` into one line on stderr and exit code 2."""
    args = parser.parse_args(argv)
    try:
        return body(args) or 0
    except (ValueError, ImportError) as exc:  # UsageError included
        parser.error(str(exc) or type(exc).__name__)
    except OSError as exc:
        parser.error(os_error_message(exc))


def model_parser(prog: str, description: str, examples) -> ArgumentParser:
    """The parser of a command that uses a trained model: ``--checkpoint`` (required) and ``--device``."""
    p = ArgumentParser(prog=prog, description=description, examples=examples)
    p.add_argument("--checkpoint", required=True, help=CHECKPOINT_HELP)
    add_device_argument(p)
    return p


def load_trained(args):
    """``--checkpoint`` read once on ``--device`` (:func:`warpshape.checkpoint.load_trained`)."""
    from ..checkpoint import load_trained as load

    return load(args.checkpoint, device=device_from(args.device))


def checkpoint_files(args) -> list[Path]:
    """The checkpoint as given and, for a run folder, the file in it (inputs no output may replace)."""
    return [Path(args.checkpoint), Path(args.checkpoint) / "checkpoint.pt"]


def check_outputs(files, inputs, folder=None) -> None:
    """Refuse, before any work, output ``files`` ``[(option, path or None), ...]`` (and an output
    ``folder`` ``(option, path)``) that cannot be written, or files that are among the ``inputs``."""
    from ..checks import check_writable, refuse_overwriting_inputs, refuse_same_outputs

    if folder is not None:
        check_writable(folder[1], folder[0], folder=True)
    files = [(option, path) for option, path in files if path is not None]
    refuse_same_outputs(files)
    for option, path in files:
        check_writable(path, option)
    refuse_overwriting_inputs([path for _, path in files], inputs)


def check_mesh_output(path) -> Path:
    """``-o`` of a command that writes a mesh: a :data:`~warpshape.mesh.MESH_SUFFIXES` file name."""
    from ..mesh import MESH_SUFFIXES

    out = Path(path)
    if out.suffix.lower() not in MESH_SUFFIXES:
        raise UsageError(f"{out}: output must end in one of {', '.join(MESH_SUFFIXES)}")
    return out


def mesh_inputs(spec: list[str]) -> list[Path]:
    """Mesh files from a list of files and/or folders (folders: all meshes inside, sorted)."""
    from ..mesh import MESH_SUFFIXES, list_mesh_files

    out: list[Path] = []
    for s in spec:
        path = Path(s)
        if path.is_dir():
            found = list_mesh_files(path)
            if not found:
                raise UsageError(f"{path}: no {'/'.join(MESH_SUFFIXES)} files in this folder")
            out += found
        elif path.is_file():
            out.append(path)
        else:
            raise UsageError(f"{path}: no such file or folder")
    return out


def add_registration_arguments(p: argparse.ArgumentParser) -> None:
    """``--scale``, ``--up`` and ``--oriented``: how a command reads meshes of another topology."""
    from ..checks import unit_scale

    p.add_argument("--scale", type=unit_scale, default=1.0,
                   help="factor from the files' units to metres (default 1: metres; 0.001 for millimetres)")
    p.add_argument("--up", default=None,
                   help="meshes of another topology are upright with this axis up (x, y, z, -x, ...): only turns "
                        "about the vertical are searched when registering them (default: any orientation)")
    p.add_argument("--oriented", action="store_true",
                   help="meshes of another topology are oriented as the model's training meshes (from the same "
                        "source, say): their orientation is kept as the model's frame instead of searched")


def check_axis(args) -> None:
    """Refuse a bad ``--up`` before any work."""
    if args.up is not None:
        from ..render.camera import axis_vector

        try:
            axis_vector(args.up, "--up")
        except ValueError as exc:
            raise UsageError(str(exc)) from None


def registration_options(args, trained) -> dict:
    """The keyword arguments of :func:`warpshape.inputs.as_model_mesh` from ``--scale``, ``--up`` and
    ``--oriented``; the template's up axis is the view of ``trained``'s dataset."""
    return dict(scale=args.scale, up=args.up, model_up=trained.view.up if args.up else "y", oriented=args.oriented)


def read_mesh(path, trained, args):
    """The mesh file ``path`` as ``trained``'s model takes it (:func:`warpshape.inputs.read_model_mesh`)
    with the command line's registration options: ``(mesh (V, 3), registration or None)``."""
    from ..inputs import read_model_mesh

    return read_model_mesh(path, trained.model, **registration_options(args, trained))


def wrote_png(path, draw) -> None:
    """Draw a picture to ``path`` with ``draw(path)`` and say so, as every command does."""
    draw(Path(path))
    print(f"wrote {path}")
