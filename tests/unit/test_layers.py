"""The package's layers, enforced by reading every module's imports (nested ones included).

The order is written here and in docs/design.md §5, nowhere else. A package may import
its own modules and any package of a lower level; packages on one level do not import each
other; nothing imports upward; no private name (``_x``) is imported from another package; no
import cycle among the modules; the agents never import the simulator.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / "tvf_mesh"

# bottom first; "" is the package root (tvf_mesh/__init__.py: version, cache paths)
LAYERS: tuple[tuple[str, ...], ...] = (
    ("", "errors", "jit"),
    ("model",),
    ("runfile", "protocols"),
    ("sim", "net"),
    ("agents",),
    ("reports",),
    ("deploy",),
    ("cli",),
)
LEVEL = {name: i for i, names in enumerate(LAYERS) for name in names}
MAX_TOP_MODULES = 8


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def unit(module: str) -> str:
    """The layer unit a module belongs to: its subpackage, or the top-level module itself."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def imports(path: Path) -> list[tuple[str, tuple[str, ...], int]]:
    """(imported module, names imported from it, line) for every tvf_mesh import in the file."""
    out: list[tuple[str, tuple[str, ...], int]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, (), node.lineno) for a in node.names if a.name.split(".")[0] == "tvf_mesh"]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: relative import (write it absolute)"
            if node.module and node.module.split(".")[0] == "tvf_mesh":
                out.append((node.module, tuple(a.name for a in node.names), node.lineno))
    return out


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def resolve(target: str, names: tuple[str, ...], known: dict[str, Path]) -> list[str]:
    """The modules an import statement loads: ``from tvf_mesh.net import wire`` loads tvf_mesh.net.wire."""
    subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in known]
    return subs or [target]


def violations(mods: dict[str, Path]) -> list[str]:
    bad: list[str] = []
    for mod, path in mods.items():
        me = unit(mod)
        if me not in LEVEL:
            bad.append(f"{mod}: package {me!r} has no level in LAYERS")
            continue
        for target, names, line in imports(path):
            where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{line}"
            for dep in resolve(target, names, mods):
                other = unit(dep)
                if other == me:
                    continue
                if other not in LEVEL:
                    bad.append(f"{where}: imports {dep}, whose package {other!r} has no level")
                elif LEVEL[other] > LEVEL[me]:
                    bad.append(f"{where}: {me or 'tvf_mesh'} (level {LEVEL[me]}) imports {dep} from {other} "
                               f"(level {LEVEL[other]}): upward")
                elif LEVEL[other] == LEVEL[me]:
                    bad.append(f"{where}: {me} imports {dep} from its sibling {other} (level {LEVEL[me]})")
                if dep == target and other != me:
                    private = [n for n in names if n.startswith("_") and n != "__version__"]
                    if private:
                        bad.append(f"{where}: imports private {private} from {dep} (another package)")
            if me == "agents" and unit(target) == "sim":
                bad.append(f"{where}: the agents import the simulator ({target})")
    return bad


def cycles(mods: dict[str, Path]) -> list[list[str]]:
    graph = {m: sorted({d for t, n, _ in imports(p) for d in resolve(t, n, mods) if d in mods and d != m})
             for m, p in mods.items()}
    # a package's __init__ importing its own modules is how a package exports: not a cycle edge back
    found: list[list[str]] = []
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            if state.get(d) == 1:
                found.append([*stack[stack.index(d):], d])
            elif d not in state:
                visit(d, [*stack, d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    return found


def test_every_import_points_down_the_declared_layers() -> None:
    bad = violations(modules())
    assert not bad, "imports against the layers (docs/design.md §5):\n  " + "\n  ".join(bad)


def test_no_import_cycle_among_the_modules() -> None:
    found = cycles(modules())
    assert not found, "import cycles:\n  " + "\n  ".join(" -> ".join(c) for c in found)


def test_the_top_level_holds_few_modules_and_every_package_says_what_it_may_import() -> None:
    top = sorted(p.name for p in PKG.glob("*.py"))
    assert len(top) <= MAX_TOP_MODULES, top
    for d in sorted(p for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists()):
        doc = ast.get_docstring(ast.parse((d / "__init__.py").read_text()))
        assert doc and "May import" in doc, f"{d.relative_to(ROOT)}/__init__.py: expected a docstring with 'May import'"
        assert d.name in LEVEL, f"{d.name}: no level in LAYERS"


def test_the_check_fails_on_an_upward_import(tmp_path: Path) -> None:
    """The checker itself: a model module importing the agents is reported."""
    mods = modules()
    fake = tmp_path / "tvf_mesh" / "model" / "upward.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("from tvf_mesh.agents.runtime import Follower\nfrom tvf_mesh.net.wire import _unpack\n")
    bad = violations({"tvf_mesh.model.upward": fake, **{"tvf_mesh.agents.runtime": mods["tvf_mesh.agents.runtime"],
                                                      "tvf_mesh.net.wire": mods["tvf_mesh.net.wire"]}})
    assert any("upward" in b and "agents" in b for b in bad), bad
    assert any("private ['_unpack']" in b for b in bad), bad


@pytest.mark.parametrize("pair", [("agents", "sim"), ("model", "net"), ("sim", "net")])
def test_the_check_fails_on_a_sibling_or_upward_pair(tmp_path: Path, pair: tuple[str, str]) -> None:
    src, dst = pair
    fake = tmp_path / "tvf_mesh" / src / "probe.py"
    fake.parent.mkdir(parents=True)
    fake.write_text(f"from tvf_mesh.{dst} import anything\n")
    assert violations({f"tvf_mesh.{src}.probe": fake}), pair
