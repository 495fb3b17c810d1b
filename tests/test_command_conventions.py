"""One convention for every warpshape command: --device defaults to the best device, -o/--output is a
file and --out a folder, every default shows in --help, every --help ends in examples that parse, and
the descriptions are plain text."""

from __future__ import annotations

import argparse
import shlex

import pytest
import torch

from warpshape import experiments, profiler
from warpshape.cli import (eval as eval_cli, transfer as transfer_cli, interpolate as interpolate_cli,
                           retrieve as retrieve_cli, register as register_cli, render as render_cli)
from warpshape.checks import best_device
from warpshape.cli.common import DEVICE_HELP, device_from
from warpshape.train import cli as train_cli

PARSERS = {
    "warpshape-train": train_cli.build_parser,
    "warpshape-experiment": experiments.build_parser,
    "warpshape-eval": eval_cli.build_parser,
    "warpshape-transfer": transfer_cli.build_parser,
    "warpshape-interpolate": interpolate_cli.build_parser,
    "warpshape-retrieve": retrieve_cli.build_parser,
    "warpshape-register": register_cli.build_parser,
    "warpshape-render": render_cli.build_parser,
    "warpshape-profile": profiler.build_parser,
}


def _options(parser):
    return {flag: action for action in parser._actions for flag in action.option_strings}


@pytest.mark.parametrize("prog", [prog for prog in PARSERS if prog != "warpshape-render"])  # render draws on the CPU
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
