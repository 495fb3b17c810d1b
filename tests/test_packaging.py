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


def _modules():
    """``{dotted name: file}`` of every module of the installed namespace, as pyproject maps the folders."""
    roots = {"warpshape": ROOT / "warpshape", "warpshape.kernels": ROOT / "kernels", "warpshape.train": ROOT / "train"}
    found = {}
    for package, root in roots.items():
        for path in root.rglob("*.py"):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__main__":  # an entry point (python -m), imported by nothing
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([package, *parts])] = path
    return found


def _imports(modules):
    """``{module: {(imported module, name or None), ...}}``, every import statement, lazy ones included."""
    import ast

    out = {}
    for name, path in modules.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else [])) \
                    if node.level else node.module
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    found.add((sub, None) if sub in modules else (base, alias.name))
            elif isinstance(node, ast.Import):
                found.update((alias.name, None) for alias in node.names)
        out[name] = {(m, n) for m, n in found if m in modules and m != name}
    return out


def test_no_import_cycle_between_modules():
    # One module's or subpackage's parts may import each other; two of them may not import both ways,
    # even lazily: each layer builds on those below it (the commands on the library, never the reverse).
    modules = _modules()

    def unit(name):
        return ".".join(name.split(".")[:2])

    graph = {}
    for name, imported in _imports(modules).items():
        graph.setdefault(unit(name), set()).update(unit(m) for m, _ in imported if unit(m) != unit(name))
    seen, on_path, cycles = set(), [], []

    def visit(node):
        if node in on_path:
            cycles.append(on_path[on_path.index(node):] + [node])
            return
        if node in seen:
            return
        seen.add(node)
        on_path.append(node)
        for nxt in sorted(graph.get(node, ())):
            visit(nxt)
        on_path.pop()

    for node in sorted(graph):
        visit(node)
    assert not cycles, cycles


def test_no_private_name_is_imported_across_modules():
    modules = _modules()
    crossing = sorted(f"{name} imports {m}.{n}" for name, imported in _imports(modules).items()
                      for m, n in imported if n is not None and n.startswith("_") and not n.startswith("__"))
    assert not crossing, crossing
