"""The layers, read off the imports (function-level imports included):

    cli  ->  apps  ->  io  ->  engine          robots -> engine, io (never apps or cli)

- the engine (layout, registry, spec, config, task, rewards, constraints, diffusion, models,
  sampler, mpc, ...) imports no app, CLI or robot module, and of the IO layer only the file formats
  it reads itself (files, checkpoints, reward models);
- a robot imports no app or CLI module; the IO layer no app, CLI or robot; the apps no CLI.
The robot registry (``dmpc.robots``, ``dmpc.robots.recipes``) is the contract between robots and the
rest, so everyone may import it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "dmpc"
IO_FOR_ENGINE = {"dmpc.io", "dmpc.io.files", "dmpc.io.checkpoint", "dmpc.io.reward_model"}
REGISTRY = {"dmpc.robots", "dmpc.robots.recipes"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer(module: str) -> str:
    if module.startswith("dmpc.cli") or module == "dmpc.__main__":
        return "cli"
    if module.startswith("dmpc.apps"):
        return "apps"
    if module.startswith("dmpc.io"):
        return "io"
    if module.startswith("dmpc.robots.") and module not in REGISTRY:
        return "robot"
    return "engine"


def imports(path: Path) -> set[str]:
    """Every dmpc module ``path`` imports (``from dmpc.x import y`` counts ``dmpc.x`` and ``dmpc.x.y``)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("dmpc"):
            found.add(node.module)
            for a in node.names:  # `from dmpc.apps import evaluate` imports the module dmpc.apps.evaluate
                sub = PACKAGE.parent / f"{node.module}.{a.name}".replace(".", "/")
                if sub.is_dir() or sub.with_suffix(".py").is_file():
                    found.add(f"{node.module}.{a.name}")
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("dmpc"))
    return found


FORBIDDEN = {
    "engine": {"cli", "apps", "robot", "io-for-apps"},
    "robot": {"cli", "apps"},
    "io": {"cli", "apps", "robot"},
    "apps": {"cli"},
    "cli": set(),
}


def kind(module: str) -> str:
    k = layer(module)
    if k == "io" and module not in IO_FOR_ENGINE:
        return "io-for-apps"
    return k


MODULES = sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=[module_name(p) for p in MODULES])
def test_no_layer_imports_one_above_it(path: Path) -> None:
    me = module_name(path)
    bad = sorted(m for m in imports(path)
                 if kind(m) in FORBIDDEN[layer(me)] and not (layer(me) == "robot" and kind(m) == "io-for-apps"))
    own_robot = me.split(".")[:3]
    bad = [m for m in bad if m.split(".")[:3] != own_robot]  # a robot's modules import each other
    assert not bad, f"{me} ({layer(me)}) imports {', '.join(bad)}"


def test_the_layers_are_all_populated() -> None:
    """The classification is not vacuous: each layer holds modules."""
    layers = {layer(module_name(p)) for p in MODULES}
    assert layers == {"cli", "apps", "io", "robot", "engine"}


def test_the_rule_catches_an_inversion(tmp_path: Path) -> None:
    fake = PACKAGE / "sampler.py"
    assert "dmpc.apps.evaluate" not in imports(fake)
    text = "from dmpc.apps.evaluate import run_one\n"
    probe = tmp_path / "probe.py"
    probe.write_text(text)
    assert any(kind(m) in FORBIDDEN["engine"] for m in imports(probe))


# The algorithms that read best as one function (each documented where it lives); everything else
# stays within one screen.
LONG_ALGORITHMS = {
    "dmpc/constraints/admm.py::BatchedADMM.solve",
    "dmpc/robots/go2/demonstrator.py::Demonstrator.act",
}
MAX_FUNCTION_LINES = 80


def long_functions(root: Path) -> dict[str, int]:
    """``file::Class.function`` -> lines, for every function in ``root`` longer than the limit."""
    out: dict[str, int] = {}
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text())
        stack: list[tuple[ast.AST, str]] = [(tree, "")]
        while stack:
            node, prefix = stack.pop()
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    name = f"{prefix}{child.name}"
                    if not isinstance(child, ast.ClassDef):
                        lines = child.end_lineno - child.lineno + 1
                        if lines > MAX_FUNCTION_LINES:
                            out[f"{path.relative_to(root.parent).as_posix()}::{name}"] = lines
                    stack.append((child, f"{name}."))
    return out


def test_no_function_is_longer_than_80_lines_but_the_documented_algorithms() -> None:
    found = long_functions(PACKAGE)
    assert set(found) <= LONG_ALGORITHMS, {k: v for k, v in found.items() if k not in LONG_ALGORITHMS}
    assert set(found) == LONG_ALGORITHMS, f"shorter now, drop from LONG_ALGORITHMS: {LONG_ALGORITHMS - set(found)}"


def test_the_length_rule_catches_a_long_function(tmp_path: Path) -> None:
    (tmp_path / "pkg").mkdir()
    body = "\n".join(f"        x{i} = {i}" for i in range(MAX_FUNCTION_LINES))  # 80 lines under the def: 81
    (tmp_path / "pkg" / "m.py").write_text(f"class C:\n    def f(self):\n{body}\n\n\ndef g():\n    return 1\n")
    assert long_functions(tmp_path / "pkg") == {"pkg/m.py::C.f": MAX_FUNCTION_LINES + 1}
