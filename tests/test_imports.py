"""The import graph: no cycles, every module importable on its own, and data flowing one way.

The pipeline is parameters -> model -> design -> experiment plan -> driver ->
run record -> archive -> metrics -> report.  :data:`LAYERS` orders every part of
the package (a top-level module or subpackage) from the bottom up; a part imports
only parts of lower layers -- also lazily, inside a function -- and there is no
import cycle between modules, lazy imports included.  docs/design.md ("A map of
the house") says the same in words.
"""

from __future__ import annotations

import ast
import graphlib
import subprocess
import sys
from pathlib import Path

import pytest

import twomass

ROOT = Path(twomass.__file__).parent

LAYERS = (
    ("twomass", "status"),
    ("errors",),
    ("names", "parse", "files", "timestamps", "processes", "record"),  # vocabulary and helpers
    ("cachestore",),                              # the user's caches (figures, designs)
    ("config",),                                  # parameters
    ("model",),
    ("paper",),                                   # what the paper prints (on the model's terms)
    ("design",),
    ("experiments",),                             # plans
    ("drivers",),
    ("archive",),
    ("evaluate",),                                # metrics
    ("outputs",),
    ("engine",),                                  # connects plans, drivers and the archive
    ("report",),
    ("campaign", "catalog", "identify", "live", "sweep"),  # workflows over the engine, the analyst's catalog
    ("prediction",),
    ("bench",),
    ("cli",),
)
"""Every part of the package, bottom (imports nothing of twomass) to top (the command line)."""
RANK = {part: i for i, layer in enumerate(LAYERS) for part in layer}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts[-1] != "__main__":  # running it is its job
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path, top_level_only: bool) -> set[str]:
    """The twomass modules that ``name`` imports (resolving relative imports and imported submodules)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        # a module's own packages are initialised before it, whatever it imports: no edge to them
        found.update(t for t in targets if t in MODULES and t != name and not name.startswith(t + "."))
    return found


def test_the_module_level_import_graph_has_no_cycle():
    graph = {name: _imports(name, path, top_level_only=True) for name, path in MODULES.items()}
    assert len(graph) > 60
    try:
        order = list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        pytest.fail(f"import cycle: {' -> '.join(exc.args[1])}")
    assert order.index("twomass.config.schema") < order.index("twomass.model.plant")


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def test_every_part_has_a_layer():
    assert {_part(m) for m in MODULES} == set(RANK)


FACADE = {"twomass": {"twomass.catalog", "twomass.config"}}
"""The package's own ``twomass.open`` (the analyst's entry point, :mod:`twomass.catalog`) imports from the top of the
house, inside the function and for its annotations only: ``import twomass`` itself imports nothing."""


def test_a_part_imports_only_lower_layers_even_lazily():
    bad = []
    for name, path in MODULES.items():
        for target in _imports(name, path, top_level_only=False):
            if target in FACADE.get(name, ()):
                continue
            if _part(target) != _part(name) and RANK[_part(target)] >= RANK[_part(name)]:
                bad.append(f"{name} imports {target}")
    assert not bad, "\n".join(bad)


def test_import_twomass_imports_nothing_of_it():
    import subprocess
    import sys

    code = "import sys, twomass; print(sorted(m for m in sys.modules if m.startswith('twomass')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['twomass']"


def test_no_import_cycle_even_lazily():
    """Within a part too: a function-level import is no way around a cycle."""
    graph = {name: _imports(name, path, top_level_only=False) for name, path in MODULES.items()}
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as exc:
        pytest.fail(f"import cycle (lazy imports included): {' -> '.join(exc.args[1])}")


def test_the_model_depends_on_the_schema_only():
    for name, path in MODULES.items():
        if name.startswith("twomass.model"):
            config = {t for t in _imports(name, path, top_level_only=False) if t.startswith("twomass.config")}
            assert config <= {"twomass.config.schema"}, (name, config)


@pytest.mark.slow  # ~8 s: every module re-executed; the static graph test above runs by default
def test_every_module_imports_on_its_own():
    """Each module in a fresh interpreter (module state of twomass cleared), so import order hides nothing."""
    script = (
        "import importlib, sys\n"
        "bad = []\n"
        f"for name in {sorted(MODULES)!r}:\n"
        "    for m in [m for m in sys.modules if m == 'twomass' or m.startswith('twomass.')]:\n"
        "        del sys.modules[m]\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception as exc:\n"
        "        bad.append(f'{name}: {type(exc).__name__}: {exc}')\n"
        "print('\\n'.join(bad))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
