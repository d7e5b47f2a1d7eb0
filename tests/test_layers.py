"""The package's layering, read from every module's imports (ast, nothing is imported).

Layers, lowest first (README, "What is here"); a module imports its own unit and the layers below
it, never a layer above nor a sibling of its own layer (siblings are independent):

    files -> config_io, render -> mechanisms, engines -> model -> env -> training, control
      -> policy -> evaluation, deploy, benchmarks -> smoke -> cli

A unit is a subpackage of ``bruce_rl`` or one of its top-level modules. No module uses another
module's ``_``-prefixed name (``from m import _x`` or ``m._x``): those are free to change.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "src" / "bruce_rl"

LAYERS = (
    ("files",),
    ("config_io", "render"),
    ("mechanisms", "engines"),
    ("model",),
    ("env",),
    ("training", "control"),
    ("policy",),
    ("evaluation", "deploy", "benchmarks"),
    ("smoke",),
    ("cli",),
)
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def _modules() -> dict[str, Path]:
    """``bruce_rl.a.b`` -> its file, for every module of the package."""
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = ("bruce_rl", *path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _unit(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None   # None: the package root itself


def _resolve(importer: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".")
    if MODULES[importer].name != "__init__.py":
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _violations(module: str, path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    unit = _unit(module)
    found, aliases = [], {}   # aliases: local name -> the bruce_rl module it is bound to

    def check_target(target: str, line: int) -> None:
        other = _unit(target)
        if other is None or unit is None or other == unit:
            return
        if other not in RANK or unit not in RANK:
            found.append(f"{module}:{line} {other if other not in RANK else unit} is in no layer (add it to LAYERS)")
        elif RANK[other] > RANK[unit]:
            found.append(f"{module}:{line} imports {target}, a layer above {unit}")
        elif RANK[other] == RANK[unit]:
            found.append(f"{module}:{line} imports {target}, a sibling of {unit} in its layer")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "bruce_rl":
                    check_target(a.name, node.lineno)
                    if a.asname:
                        aliases[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(module, node)
            if source.split(".")[0] != "bruce_rl":
                continue
            submodules = []
            for a in node.names:
                sub = f"{source}.{a.name}"
                if sub in MODULES:        # a module, not a name in one
                    submodules.append(sub)
                    aliases[a.asname or a.name] = sub
                elif a.name.startswith("_") and source != module:
                    found.append(f"{module}:{node.lineno} imports {source}.{a.name}, a private name")
            for target in submodules or [source]:   # one report per imported module
                check_target(target, node.lineno)
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__") and aliases[node.value.id] != module):
            found.append(f"{module}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}, a private name")
    return found


def test_every_unit_has_a_layer():
    units = {_unit(m) for m in MODULES} - {None}
    assert units <= set(RANK), f"units in no layer: {sorted(units - set(RANK))}"


#: Known violations whose fix lies in a file being changed elsewhere right now; strict xfail, so
#: the entry must go once the module is clean.
PENDING: dict[str, str] = {}   # module -> why it still breaks a rule (a strict xfail until fixed)


@pytest.mark.parametrize("module", [pytest.param(m, marks=pytest.mark.xfail(reason=PENDING[m], strict=True))
                                    if m in PENDING else m for m in sorted(MODULES)])
def test_imports_respect_the_layers(module):
    assert _violations(module, MODULES[module]) == []


def test_the_checker_sees_violations(tmp_path):
    """An upward import, a sibling's, a private name and a private attribute are each reported."""
    MODULES["bruce_rl.env.fake"] = path = tmp_path / "fake.py"
    try:
        path.write_text("from bruce_rl.training import ppo\nfrom bruce_rl.model import build\n"
                        "def f():\n    from bruce_rl.env.observation import _xp\n"
                        "    from bruce_rl.model import builder\n    return builder._private\n")
        got = _violations("bruce_rl.env.fake", path)
        assert any("bruce_rl.training.ppo, a layer above env" in v for v in got), got
        assert any("bruce_rl.env.observation._xp, a private name" in v for v in got), got
        assert any("bruce_rl.model.builder._private, a private name" in v for v in got), got
        assert not any("bruce_rl.model," in v or "model.build," in v for v in got), got
        MODULES["bruce_rl.control.fake"] = path
        path.write_text("from bruce_rl.training import ppo\n")
        assert _violations("bruce_rl.control.fake", path) == [
            "bruce_rl.control.fake:1 imports bruce_rl.training.ppo, a sibling of control in its layer"]
    finally:
        MODULES.pop("bruce_rl.env.fake", None)
        MODULES.pop("bruce_rl.control.fake", None)
