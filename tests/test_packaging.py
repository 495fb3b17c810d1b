"""The installed distribution and the package agree on what they are."""

import re
from importlib.metadata import metadata, requires, version
from pathlib import Path

import warpshape

ROOT = Path(__file__).resolve().parents[1]


def test_the_package_version_is_the_distributions():
    # pyproject.toml and warpshape.__version__ are written by hand; a release bumps both.
    assert warpshape.__version__ == version("warpshape")


def test_the_readme_names_the_lower_bounds_pyproject_sets():
    # The README's sentence on the oldest versions tested must follow pyproject.toml's bounds.
    readme = (ROOT / "README.md").read_text()
    bounds = {}
    for req in requires("warpshape"):
        m = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9.]+)", req.replace(" ", ""))
        if m:
            bounds[m.group(1)] = m.group(2)
    assert {"warp-lang", "torch", "numpy", "scipy", "trimesh"} <= set(bounds)
    for name in ("warp-lang", "torch", "numpy", "scipy", "trimesh", "matplotlib", "tqdm"):
        tested = re.search(rf"\b{re.escape(name)} ([0-9][0-9.]*)", readme.split("oldest versions", 1)[1])
        assert tested, f"README does not name the tested {name}"
        assert tested.group(1).startswith(bounds[name] + ".") or tested.group(1) == bounds[name], \
            (name, tested.group(1), bounds[name])
    assert metadata("warpshape")["License-Expression"] == "MIT"
