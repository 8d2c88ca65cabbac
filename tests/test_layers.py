"""The packages' layers, read from the source: each imports only from the layers below it.

    pathmod (the library)  <  services.net (the network's vocabulary)  <  services, recorder  <  benchmarks

services (the repair service) and recorder sit side by side and never import each other; both
speak through services.net. Every import counts, also one inside a function (parsed from the
AST, not observed at run time, so an import on a path no test takes is seen too). Inside the
library, scene.py stays below scenes/ (scenes/ builds Scenes; scene.py never reaches up into it).
"""

from __future__ import annotations

import ast
import os

import pytest

from conftest import ROOT

#: (module prefix, layer): the longest matching prefix names a module's layer
LAYERS = (("pathmod", 0), ("services.net", 1), ("services", 2), ("recorder", 2), ("benchmarks", 3))
PACKAGES = ("pathmod", "services", "recorder", "benchmarks")


def layer(module: str) -> tuple[str, int] | None:
    best = None
    for prefix, n in LAYERS:
        if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, n)
    return best


def module_name(path: str) -> str:
    rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
    return rel[:-len(".__init__")] if rel.endswith(".__init__") else rel


def imports(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """Every module ``source`` imports, anywhere in it, as (line, absolute name); ``from X import
    y`` yields ``X.y`` (y may be a module), relative imports resolved against ``module``."""
    out = []
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[:len(parts) - (node.level - 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            out += [(node.lineno, f"{base}.{a.name}" if a.name != "*" else base) for a in node.names]
    return out


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    mine = layer(module)
    bad = []
    for line, name in imports(source, module, is_package):
        theirs = layer(name)
        if mine is None or theirs is None or theirs[0] == mine[0]:
            continue
        if theirs[1] >= mine[1]:  # upward, or a sibling of the same layer
            bad.append(f"{module}:{line} imports {name} ({theirs[0]}, layer {theirs[1]}; {mine[0]} is layer {mine[1]})")
    return bad


def sources():
    for pkg in PACKAGES:
        for d, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(d, f)
                    yield path, module_name(path), f == "__init__.py"


def test_every_import_points_down():
    bad = []
    for path, module, is_pkg in sources():
        with open(path, encoding="utf-8") as f:
            bad += violations(f.read(), module, is_pkg)
    assert not bad, "\n".join(bad)


def test_scene_stays_below_scenes():
    with open(os.path.join(ROOT, "pathmod", "scene.py"), encoding="utf-8") as f:
        found = [n for _, n in imports(f.read(), "pathmod.scene") if n.startswith("pathmod.scenes")]
    assert not found, found


@pytest.mark.parametrize("module,source,is_pkg,expect", [
    # a lazy import inside a function is an import
    ("pathmod.repair", "def f():\n    from services.net import keys\n", False, 1),
    ("pathmod.cli", "import numpy\nimport zenoh_like.thing\n", False, 0),  # outside our packages: not ours to order
    ("services.net.keys", "from ..repair_service import RepairService\n", False, 1),  # relative, upward
    ("services.acl", "from recorder.messages import DEVICE_OPS\n", False, 1),  # a sibling
    ("recorder.client", "import services.client\n", False, 1),
    ("recorder.client", "from services import net\nfrom services.net.control import CONTROL_OPS\n", False, 0),
    ("services", "from .net import keys\n", True, 0),  # a package's own relative import
    ("benchmarks.tick", "from recorder.teleop import DeviceChannel\nimport pathmod.cli\n", False, 0),
])
def test_the_checker_sees_upward_and_sideways_imports(module, source, is_pkg, expect):
    assert len(violations(source, module, is_pkg)) == expect, violations(source, module, is_pkg)


def _frozen_dataclass(node: ast.ClassDef) -> bool:
    return any(isinstance(d, ast.Call) and getattr(d.func, "id", None) == "dataclass"
               and any(k.arg == "frozen" and getattr(k.value, "value", False) is True for k in d.keywords)
               for d in node.decorator_list)


def test_options_classes_are_frozen_settings():
    """One naming for options classes: *Settings, each a frozen dataclass (the old *Config names
    are aliases only)."""
    named_config, not_frozen = [], []
    for path, module, _ in sources():
        with open(path, encoding="utf-8") as f:
            tree = ast.parse(f.read())
        for n in ast.walk(tree):
            if isinstance(n, ast.ClassDef) and n.name.endswith("Config"):
                named_config.append(f"{module}.{n.name}")
            if isinstance(n, ast.ClassDef) and n.name.endswith("Settings") and not _frozen_dataclass(n):
                not_frozen.append(f"{module}.{n.name}")
    assert not named_config and not not_frozen, (named_config, not_frozen)


#: the library's layers, top first (docs/design.md draws them): a module of one imports none above it
LIBRARY = (("streaming", "stringpull"), ("repair",), ("modifier",), ("builtins",),
           ("standard_parts", "strategies", "postprocess", "sweep"), ("parts",), ("metrics", "search_checks"),
           ("validity",), ("path", "space", "codec", "errors"))


def test_the_library_layers_point_down():
    rank = {m: i for i, group in enumerate(LIBRARY) for m in group}
    bad = []
    for path, module, is_pkg in sources():
        parts = module.split(".")
        if parts[0] != "pathmod" or len(parts) < 2 or parts[1] not in rank:
            continue
        with open(path, encoding="utf-8") as f:
            found = imports(f.read(), module, is_pkg)
        for line, name in found:
            other = name.split(".")
            if other[0] == "pathmod" and len(other) > 1 and rank.get(other[1], 99) < rank[parts[1]]:
                bad.append(f"{module}:{line} imports {name}")
    assert not bad, bad


def test_the_library_never_imports_zenoh():
    bad = []
    for path, module, is_pkg in sources():
        if module.split(".")[0] == "pathmod":
            with open(path, encoding="utf-8") as f:
                bad += [f"{module}:{line}" for line, name in imports(f.read(), module, is_pkg)
                        if name.split(".")[0] == "zenoh"]
    assert not bad, bad


def test_long_files_say_why_at_their_top():
    """A source file over 400 lines says why in its first 12 lines: "(About N lines ..." or
    "(Over 400 lines ..."."""
    import re
    import subprocess
    files = subprocess.run(["git", "-C", ROOT, "ls-files", "*.py", "*.c", "*.h", "*.sh"], capture_output=True,
                           text=True, check=True).stdout.split()
    bad = []
    for rel in files:
        path = os.path.join(ROOT, rel)
        if not os.path.isfile(path):
            continue
        with open(path, encoding="utf-8") as f:
            lines = f.readlines()
        if len(lines) > 400 and not re.search(r"\((About|Over) [\d,]+ lines", "".join(lines[:12])):
            bad.append(f"{rel}: {len(lines)} lines")
    assert not bad, bad


# --- the recorder's import graph -----------------------------------------------------------
def import_graph(package: str, root: str = ROOT) -> dict[str, set[str]]:
    """module -> the modules of ``package`` it imports (anywhere in it, lazily or under
    TYPE_CHECKING too); ``from X import y`` points at ``X.y`` when that is a module, else at ``X``."""
    mods = {}
    for d, _, files in os.walk(os.path.join(root, package)):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(d, f)
                rel = os.path.relpath(path, root)[:-3].replace(os.sep, ".")
                mods[rel[:-len(".__init__")] if rel.endswith(".__init__") else rel] = (path, f == "__init__.py")
    graph = {}
    for m, (path, is_pkg) in mods.items():
        with open(path, encoding="utf-8") as fh:
            found = imports(fh.read(), m, is_pkg)
        targets = {n if n in mods else n.rpartition(".")[0] for _, n in found}
        graph[m] = {t for t in targets if t in mods and t != m}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle a depth-first walk meets, each as the modules round it."""
    state, stack, found = {}, [], []

    def walk(u):
        state[u] = "open"
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == "open":
                found.append(stack[stack.index(v):] + [v])
            elif v not in state:
                walk(v)
        stack.pop()
        state[u] = "done"
    for m in sorted(graph):
        if m not in state:
            walk(m)
    return found


def test_the_recorders_import_graph_has_no_circle():
    """Each part of the recorder imports only the parts below it (streams.py and episodes.py
    imported each other while they were mixins of one class)."""
    graph = import_graph("recorder")
    assert {"recorder.service.streams", "recorder.service.episodes", "recorder.teleop.publisher"} <= set(graph)
    assert not cycles(graph), cycles(graph)


def test_the_librarys_import_graph_has_no_circle():
    """pathmod's modules import downward only, lazy imports included (the canary is handed the
    checker and scene classes it proves; SceneError and the body filters live below both)."""
    graph = import_graph("pathmod")
    assert {"pathmod.scene", "pathmod.validity.acm", "pathmod.validity.mujoco_support"} <= set(graph)
    assert not cycles(graph), cycles(graph)


def test_the_circle_check_sees_a_circle(tmp_path):
    pkg = tmp_path / "circ"
    (pkg / "sub").mkdir(parents=True)
    for f, text in {"__init__.py": "", "a.py": "from .sub import b\n", "sub/__init__.py": "",
                    "sub/b.py": "def f():\n    from ..c import C\n", "c.py": "from circ import a\nC = 1\n",
                    "d.py": "from circ.c import C\n"}.items():
        (pkg / f).write_text(text)
    found = cycles(import_graph("circ", str(tmp_path)))
    assert found == [["circ.a", "circ.sub.b", "circ.c", "circ.a"]], found
