"""The command-line tools: one module per command, each with ``build_parser()`` and ``main(argv)``.

A command parses its options, checks its outputs before any work, calls the library (the model, the
applications, registration, evaluation, pictures) and prints what it wrote. What every command shares
is in :mod:`warpshape.cli.common`.
"""

# The installed command of each module (pyproject.toml's [project.scripts]).
COMMANDS = {
    "warpshape-train": "train", "warpshape-eval": "eval", "warpshape-transfer": "transfer",
    "warpshape-interpolate": "interpolate", "warpshape-retrieve": "retrieve", "warpshape-register": "register",
    "warpshape-render": "render", "warpshape-export": "export", "warpshape-models": "models",
    "warpshape-experiment": "experiment", "warpshape-profile": "profile",
}
