"""Imports point one way: every import of every module, against the declared layer order.

The order (docs/architecture.md): `cuas` (the dispatcher and the bench suite table) ->
`models` -> `sim_harness.eval` / `sim_harness.bench` -> `sim_harness.world` / `gcs_plugin`
-> `adapters`; inside gcs_plugin: `app` -> `cues` -> `loop` -> `acoustic` -> `types`
(`types` is the bottom layer: gcs_plugin.types and gcs_plugin.artifacts;
`gcs_plugin.mavproxy_cuas`, the one-line shim at the documented `module load` path, sits
above `app`). A module may import its own layer and the layers its layer lists below;
`sim_harness.world` and `gcs_plugin` do not import each other. On top of the order, no two
modules may import each other through any chain (a cycle).

"Every import": `import X` and `from X import Y` anywhere in the file (module level,
function-local, under `if TYPE_CHECKING:`), relative ones resolved, and a module loaded by
name: `importlib.import_module("X")` with a literal, or a literal `"X:function"` string
naming a module of the project (a registry entry such as the bench suite table).

The checker is `layer_violations(root)` / `import_cycles(root)`; the last test runs it on a
synthetic tree with an upward import and a cycle, to show that it fails on them.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cuas", "models", "sim_harness", "gcs_plugin", "adapters")

# layer -> the layers it may import (besides itself)
_BOTTOM = ("adapters",)
_GCS = {
    "gcs_plugin.types": _BOTTOM,
    "gcs_plugin.acoustic": ("gcs_plugin.types", *_BOTTOM),
    "gcs_plugin.loop": ("gcs_plugin.acoustic", "gcs_plugin.types", *_BOTTOM),
    "gcs_plugin.cues": ("gcs_plugin.loop", "gcs_plugin.acoustic", "gcs_plugin.types", *_BOTTOM),
}
_GCS["gcs_plugin.app"] = ("gcs_plugin.cues", *_GCS["gcs_plugin.cues"])
_GCS["gcs_plugin.shim"] = ("gcs_plugin.app", *_GCS["gcs_plugin.app"])
_GCS_ALL = tuple(_GCS)
_SIM_LOW = ("sim_harness.world",)
_SIM_HIGH = ("sim_harness.eval", "sim_harness.bench")
ALLOWED: dict[str, tuple[str, ...]] = {
    "adapters": (),
    **_GCS,
    "sim_harness.world": _BOTTOM,
    "sim_harness.eval": (*_SIM_HIGH, *_SIM_LOW, *_GCS_ALL, *_BOTTOM),
    "sim_harness.bench": (*_SIM_HIGH, *_SIM_LOW, *_GCS_ALL, *_BOTTOM),
    "models": (*_SIM_HIGH, *_SIM_LOW, *_GCS_ALL, *_BOTTOM),
    "cuas": ("models", *_SIM_HIGH, *_SIM_LOW, *_GCS_ALL, *_BOTTOM),
}
_BY_NAME = re.compile(r"^[a-z_][a-z0-9_]*(\.[a-z_][a-z0-9_]*)+(:[A-Za-z_]\w*)?$")


def layer_of(module: str) -> str:
    """The layer of a dotted module name (ValueError for a module outside every layer)."""
    parts = module.split(".")
    top = parts[0]
    if top in ("cuas", "models", "adapters"):
        return top
    if top == "sim_harness" and len(parts) >= 2 and f"sim_harness.{parts[1]}" in ALLOWED:
        return f"sim_harness.{parts[1]}"
    if top == "gcs_plugin":
        if module in ("gcs_plugin", "gcs_plugin.types", "gcs_plugin.artifacts"):
            return "gcs_plugin.types"  # the bottom layer: the shared types and the artifacts
        if module == "gcs_plugin.mavproxy_cuas":
            return "gcs_plugin.shim"
        if len(parts) >= 2 and f"gcs_plugin.{parts[1]}" in ALLOWED:
            return f"gcs_plugin.{parts[1]}"
    if module in ("sim_harness",):
        return "sim_harness.world"
    raise ValueError(f"module {module!r} is in no declared layer (add it to tests/test_layers.py "
                     "and docs/architecture.md, or move it into a layer's package)")


def project_modules(root: Path) -> dict[str, Path]:
    """Dotted name -> file of every module of the project's packages under root."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports_of(name: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """(imported project module, line) for every import of the module `name` in `path`."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[str, int]] = []

    def add(target: str, line: int) -> None:
        # the longest known prefix: `from a.b import c` is module a.b.c when that exists
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.append((target, line))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:
                full = f"{mod}.{alias.name}"
                add(full if full in known else mod, node.lineno)
        elif isinstance(node, ast.Call):
            fn = node.func
            fname = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            if fname in ("import_module", "__import__") and node.args and \
                    isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                add(node.args[0].value, node.lineno)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                _BY_NAME.match(node.value) and ":" in node.value:
            mod = node.value.partition(":")[0]
            if mod in known:
                add(mod, node.lineno)
    return found


def import_graph(root: Path) -> dict[str, list[tuple[str, int]]]:
    """Module -> its imports of project modules (module, line)."""
    mods = project_modules(root)
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def layer_violations(root: Path) -> list[str]:
    """One line per import against the declared order: `FILE:LINE: A (layer) imports B (layer)`."""
    mods = project_modules(root)
    bad = []
    for name, edges in import_graph(root).items():
        src = layer_of(name)
        for target, line in edges:
            dst = layer_of(target)
            if dst != src and dst not in ALLOWED[src]:
                rel = mods[name].relative_to(root)
                bad.append(f"{rel}:{line}: {name} ({src}) imports {target} ({dst})")
    return sorted(bad)


def import_cycles(root: Path) -> list[list[str]]:
    """Every set of modules that import each other through some chain (Tarjan's SCCs > 1)."""
    graph = {n: sorted({t for t, _ in e}) for n, e in import_graph(root).items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    sccs: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, []):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(sccs)


def test_every_module_is_in_a_layer() -> None:
    for name in project_modules(REPO):
        layer_of(name)  # raises, naming the module


def test_imports_follow_the_layer_order() -> None:
    bad = layer_violations(REPO)
    assert not bad, "imports against the declared order:\n" + "\n".join(bad)


def test_no_import_cycles() -> None:
    cycles = import_cycles(REPO)
    assert not cycles, "modules that import each other: " + "; ".join(" <-> ".join(c)
                                                                      for c in cycles)


def _write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_the_checker_fails_on_an_upward_import_and_a_cycle(tmp_path: Path) -> None:
    """A synthetic tree: clean first, then an upward import (function-local, the way the
    old cycles hid), a by-name load and a cycle, each of which the checker reports."""
    for pkg in PACKAGES:
        _write(tmp_path, f"{pkg}/__init__.py", "")
    for sub in ("acoustic", "loop", "app"):
        _write(tmp_path, f"gcs_plugin/{sub}/__init__.py", "")
    _write(tmp_path, "gcs_plugin/types.py", "from adapters import clock\n")
    _write(tmp_path, "adapters/clock.py", "X = 1\n")
    _write(tmp_path, "gcs_plugin/acoustic/loc.py", "from gcs_plugin.types import clock\n")
    _write(tmp_path, "gcs_plugin/loop/pipe.py", "from ..acoustic import loc\n")
    _write(tmp_path, "models/train.py", "import gcs_plugin.loop.pipe\n")
    assert layer_violations(tmp_path) == []
    assert import_cycles(tmp_path) == []

    # upward, hidden in a function: the acoustic layer reaching into the loop
    _write(tmp_path, "gcs_plugin/acoustic/loc.py",
           "def f():\n    from gcs_plugin.loop import pipe\n    return pipe\n")
    assert layer_violations(tmp_path) == [
        "gcs_plugin/acoustic/loc.py:2: gcs_plugin.acoustic.loc (gcs_plugin.acoustic) imports "
        "gcs_plugin.loop.pipe (gcs_plugin.loop)"]
    assert import_cycles(tmp_path) == [["gcs_plugin.acoustic.loc", "gcs_plugin.loop.pipe"]]

    # a runtime module naming a training module by string (the old bench -> models cycle)
    _write(tmp_path, "gcs_plugin/acoustic/loc.py",
           "import importlib\nSUITE = 'models.train:bench'\n"
           "def g():\n    return importlib.import_module('models.train')\n")
    got = layer_violations(tmp_path)
    assert [v.split(": ", 1)[0] for v in got] == ["gcs_plugin/acoustic/loc.py:2",
                                                   "gcs_plugin/acoustic/loc.py:4"]
    assert all("imports models.train (models)" in v for v in got)

    # world and the runtime are peers: neither imports the other
    _write(tmp_path, "gcs_plugin/acoustic/loc.py", "X = 1\n")
    _write(tmp_path, "sim_harness/world/__init__.py", "")
    _write(tmp_path, "sim_harness/world/sim.py", "from gcs_plugin.types import clock\n")
    assert layer_violations(tmp_path) == [
        "sim_harness/world/sim.py:1: sim_harness.world.sim (sim_harness.world) imports "
        "gcs_plugin.types (gcs_plugin.types)"]

    # a module outside every layer is named
    _write(tmp_path, "gcs_plugin/extra.py", "")
    with pytest.raises(ValueError, match="gcs_plugin.extra"):
        layer_violations(tmp_path)
