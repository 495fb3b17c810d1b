"""``warpshape-models``: the shipped models and their cards."""

from __future__ import annotations

import sys

import argparse

from ..models import card, card_markdown, names
from .common import ArgumentParser


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="warpshape-models",
        description="List the trained models shipped with warpshape (each usable as --checkpoint NAME in every "
                    "command, and as warpshape.load_model(NAME)), or show one's card.",
        examples=["warpshape-models", "warpshape-models humans", "warpshape-models --markdown > docs/models.md"])
    p.add_argument("name", nargs="?", default=None, help="show this model's card (default: list them all)")
    p.add_argument("--markdown", action="store_true", help="every card as the Markdown page docs/models.md holds")
    return p


def _line(name: str) -> str:
    c = card(name)
    ev = c.get("eval", {})
    figures = [f"{what} {ev[key]['mean']:.2f} mm" for key, what in
               (("pose_transfer_mm", "pose transfer"), ("reconstruction_mm", "reconstruction")) if key in ev]
    return (f"{name:8s} {c['preset']} preset, {c['epochs']} epochs; held out: {', '.join(figures) or 'n/a'}; "
            f"{c['file_kib']:,} KiB. {c['summary']}")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    shipped = names()
    if args.name is not None and args.name not in shipped:
        parser.error(f"{args.name}: no shipped model of that name (shipped: {', '.join(shipped) or 'none'})")
    if args.markdown:
        print(page(shipped))
    elif args.name:
        print(card_markdown(args.name))
    else:
        for name in shipped:
            print(_line(name))
    return 0


def page(shipped) -> str:
    """The Markdown page of the cards of the models named in ``shipped`` (docs/models.md)."""
    head = ["# Shipped models", "",
            "Trained models that come with warpshape: `--checkpoint NAME` in every command, "
            "`warpshape.load_model(NAME)` in Python, `warpshape-export --checkpoint NAME` for held-out meshes to "
            "try them on. The figures are `warpshape-eval`'s on each dataset's held-out subjects (256 pairs of "
            "pose transfer, both directions), measured on the shipped float16 weights. This page is written by "
            "`warpshape-models --markdown` from the cards inside the model files.", ""]
    return "\n".join(head + [card_markdown(n) for n in shipped])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
