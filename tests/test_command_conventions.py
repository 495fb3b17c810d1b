"""One convention for every warpshape command: --device defaults to the best device, -o/--output is a
file and --out a folder, every default shows in --help, every --help ends in examples that parse, and
the descriptions are plain text."""

from __future__ import annotations

import argparse
import importlib
import shlex

import pytest
import torch

from warpshape.checks import best_device
from warpshape.cli import COMMANDS
from warpshape.cli import interpolate as interpolate_cli, render as render_cli
from warpshape.cli.common import DEVICE_HELP, device_from

PARSERS = {prog: importlib.import_module(f"warpshape.cli.{module}").build_parser for prog, module in COMMANDS.items()}
# Commands that run no model: pictures on the CPU, files written, cards listed.
NO_DEVICE = ("warpshape-render", "warpshape-export", "warpshape-models")


def test_every_installed_command_is_a_module_of_the_command_layer():
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib")  # Python 3.11 on

    scripts = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {prog: f"warpshape.cli.{module}:main" for prog, module in COMMANDS.items()}


def _options(parser):
    return {flag: action for action in parser._actions for flag in action.option_strings}


@pytest.mark.parametrize("prog", [prog for prog in PARSERS if prog not in NO_DEVICE])
def test_device_defaults_to_the_best_device_everywhere(prog):
    device = _options(PARSERS[prog]())["--device"]
    assert device.default is None and device.help == DEVICE_HELP
    assert device_from(None) == best_device() == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert device_from("cpu") == torch.device("cpu")


@pytest.mark.parametrize("prog", PARSERS)
def test_every_default_shows_in_the_help(prog):
    parser = PARSERS[prog]()
    formatter = parser._get_formatter()
    for action in parser._actions:
        # identity, not ==: a default of 0 equals False and is shown like any other
        if (action.help in (None, argparse.SUPPRESS) or action.default is None or action.default is False
                or action.default is argparse.SUPPRESS):
            continue
        if action.required or isinstance(action, argparse._HelpAction):
            continue
        text = formatter._expand_help(action)
        assert "default" in text, (prog, action.option_strings, text)
        if not isinstance(action.default, (list, tuple)):
            assert str(action.default) in text or "(default" in text, (prog, action.option_strings, text)
    assert "examples:" in parser.format_help()


@pytest.mark.parametrize("prog", PARSERS)
def test_the_examples_of_every_help_parse(prog):
    parser = PARSERS[prog]()
    assert parser.epilog.startswith("examples:\n")
    lines = [line.strip() for line in parser.epilog.splitlines()[1:] if line.strip()]
    assert len(lines) >= 1
    for line in lines:
        words = shlex.split(line)
        if ">" in words:  # the shell's redirection, no argument
            words = words[: words.index(">")]
        if words[0] == "torchrun":  # torchrun ... -m warpshape.train ARGS
            words = words[words.index("warpshape.train"):]
        else:
            assert words[0] == prog, line
        parser.parse_args(words[1:])  # exits (code 2, one line) if an example went out of date


@pytest.mark.parametrize("prog", PARSERS)
def test_descriptions_are_plain_text(prog):
    description = PARSERS[prog]().description
    assert description and not any(mark in description for mark in ("``", ":func:", ":class:", ":mod:", "**"))


@pytest.mark.parametrize("prog", PARSERS)
def test_o_names_a_file_and_out_a_folder(prog):
    options = _options(PARSERS[prog]())
    if "-o" in options and options["-o"].help is not argparse.SUPPRESS:
        assert options["-o"] is options["--output"] and "folder" not in options["-o"].help
    if "--out" in options:
        assert "folder" in options["--out"].help


def test_interpolate_refuses_o_for_its_folder(tmp_path, capsys):
    out = tmp_path / "interp"
    argv = ["--checkpoint", str(tmp_path / "missing.pt"), "--from", "a.obj", "--to", "b.obj", "--what", "pose",
            "-o", str(out)]
    with pytest.raises(SystemExit) as exit_:
        interpolate_cli.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith("warpshape-interpolate: error: -o:") and "--out DIR" in err
    assert not out.exists()


def test_render_refuses_the_unit_spelling_of_scale(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        render_cli.main(["a.obj", "--scale", "each", "-o", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "--panel-scale shared|each" in err
    assert render_cli.build_parser().parse_args(["a.obj", "--panel-scale", "each", "-o", "x.png"]).panel_scale == "each"
