"""The package's layers: each private package imports only from its own layer and those
below, counting imports inside functions too, so the library never depends on the
application (the scene format, the command line, the editor, the benchmarks). The public
modules (the facade: `flowjax/__init__.py` and its sub-namespaces) import only private
packages, and no private package imports them.

Read from the source with `ast`: nothing is imported, so the test pins the layer order
and not any module's contents. docs/architecture.md draws the same layers.
"""

import ast
import pathlib

import flowjax

ROOT = pathlib.Path(flowjax.__file__).parent

# Bottom to top. Within a layer, packages may use each other.
LAYERS = (
    ("core", ("_custom_types", "_misc", "_time", "_loop", "_compilation", "_interrupt", "_files")),
    # Geometry: triangle meshes, which motion carries and output renders and writes.
    ("geometry", ("_mesh",)),
    ("kernels", ("_kernels",)),
    ("fields", ("_field", "_spline", "_grid")),
    # `_parallel` splits motion's bulk operations over devices; data-parallel fits use it.
    ("motion", ("_advect", "_turbulence", "_simulate", "_parallel")),
    ("design", ("_design",)),
    ("output", ("_io", "_viz", "_render")),
    # The application is one package, `_app`; its parts are told apart so that only the
    # entry points may use the public namespace. `_blender` holds a script for Blender's
    # Python, which imports nothing of flowjax.
    ("application", ("_app", "_scene", "_edit", "_bench", "_cli", "_blender", "__main__")),
)
APP = "_app"
LEVEL = {name: i for i, (_, names) in enumerate(LAYERS) for name in names}
# The public modules: `flowjax` itself and the sub-namespaces it imports (`flowjax.io`, ...).
FACADE = ("__init__", "io", "parallel", "render", "viz")
# The application's entry points may use the public namespace, which never imports them.
MAY_USE_FACADE = ("_bench", "_cli", "__main__")


def _unit(parts) -> str:
    # The package a module path names: its first component, or inside the application
    # its part (`_app/_cli/_main` -> `_cli`).
    if parts[0] == APP and len(parts) > 1 and parts[1] != "__init__":
        return parts[1]
    return parts[0]


def _package(path: pathlib.Path) -> str:
    return _unit(path.relative_to(ROOT).with_suffix("").parts)


def _imports(path: pathlib.Path):
    """`(line, target package)` for every import of flowjax in `path` ("" = the facade)."""
    here = list(path.relative_to(ROOT).parts[:-1])
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            base = here[: len(here) - (node.level - 1)]
            full = base + [p for p in (node.module or "").split(".") if p]
            if full == [APP]:  # `from .. import _cli` inside the application
                for alias in node.names:
                    yield node.lineno, alias.name if alias.name in LEVEL else APP
            elif full:
                yield node.lineno, _facade_or(_unit(full))
            else:  # `from .. import name`: the facade, or one of its packages
                for alias in node.names:
                    yield node.lineno, alias.name if alias.name in LEVEL else ""
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "flowjax":
            parts = node.module.split(".")
            yield node.lineno, _facade_or(_unit(parts[1:])) if len(parts) > 1 else ""
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "flowjax":
                    yield node.lineno, _facade_or(_unit(parts[1:])) if len(parts) > 1 else ""


def _facade_or(name: str) -> str:
    return "" if name in FACADE else name


def test_every_package_has_a_layer():
    packages = {_package(p) for p in ROOT.rglob("*.py")} - set(FACADE)
    assert packages <= set(LEVEL), sorted(packages - set(LEVEL))
    # The application lives in `_app` alone: none of its parts sits beside the library.
    beside = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert not beside & {"_scene", "_edit", "_bench", "_cli", "_blender"}, sorted(beside)


def test_the_public_modules_import_only_private_packages():
    wrong = []
    for name in FACADE:
        path = ROOT / f"{name}.py"
        for line, target in _imports(path):
            if name == "__init__" and target == "":
                continue  # the top level imports its sub-namespaces
            if target not in LEVEL:
                wrong.append(f"{path.name}:{line} imports {target or 'a public module'}")
    assert not wrong, "\n".join(wrong)


def test_no_package_imports_from_a_layer_above_it():
    wrong = []
    for path in sorted(ROOT.rglob("*.py")):
        source = _package(path)
        if source in FACADE:
            continue  # the public namespace re-exports every layer (checked above)
        for line, target in _imports(path):
            where = f"{path.relative_to(ROOT)}:{line}"
            if target == "":
                if source not in MAY_USE_FACADE:
                    wrong.append(f"{where} imports the public `flowjax` namespace")
            elif target in LEVEL and LEVEL[target] > LEVEL[source]:
                wrong.append(
                    f"{where}: {source} ({LAYERS[LEVEL[source]][0]}) imports {target} "
                    f"({LAYERS[LEVEL[target]][0]})"
                )
    assert not wrong, "\n".join(wrong)
