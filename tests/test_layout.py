"""The house's rules, read from the source (docs/architecture.md, "The layout"): imports
point down only, and no module reads a private name of another module's object."""
import ast
from pathlib import Path

from helpers import REPO

# What each package may import of the project (lazy imports inside functions included).
ALLOWED = {
    "cbl_core": {"cbl_core"},
    "hap": {"hap", "cbl_core"},
    "learner": {"learner", "cbl_core"},
    "actors": {"actors", "hap", "cbl_core"},
    "bridge": {"bridge", "actors", "learner", "hap", "cbl_core"},
    "cbl": {"cbl", "bridge", "actors", "learner", "hap", "cbl_core"},
}
# The one module that reads ManiSkill's per-sub-scene objects (its docstring says why), a
# hook a task overrides, and the standard library's documented underscore names.
PRIVATE_ALLOWED = {("actors/sapien_handles.py", "_objs"), ("actors/sapien_handles.py", "_bodies")}
PUBLIC_UNDERSCORED = {"os._exit", "sys._getframe", "super()._load_agent"}


def _modules(package: str):
    return sorted(p for p in (REPO / package).rglob("*.py"))


def _imported_packages(tree: ast.AST, path: Path) -> set:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out & set(ALLOWED)


def test_imports_point_down():
    wrong = []
    for package, allowed in ALLOWED.items():
        for path in _modules(package):
            extra = _imported_packages(ast.parse(path.read_text()), path) - allowed
            if extra:
                wrong.append(f"{path.relative_to(REPO)} imports {sorted(extra)}")
    assert not wrong, wrong


def test_no_module_reads_another_modules_private_names():
    wrong = []
    for package in ALLOWED:
        for path in _modules(package):
            rel = path.relative_to(REPO).as_posix()
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom):
                    wrong += [f"{rel}:{node.lineno}: from {node.module} import {a.name}" for a in node.names
                              if a.name.startswith("_") and not a.name.startswith("__")]
                elif (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                      and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))):
                    text = f"{ast.unparse(node.value)}.{node.attr}"
                    if text not in PUBLIC_UNDERSCORED and (rel, node.attr) not in PRIVATE_ALLOWED:
                        wrong.append(f"{rel}:{node.lineno}: {text}")
    assert not wrong, wrong


def test_the_checks_would_catch_a_violation(tmp_path):
    tree = ast.parse("from learner.sac import SAC\ndef f(env):\n    return env._qpos()\n")
    assert _imported_packages(tree, tmp_path / "x.py") == {"learner"}
    reads = [n for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr.startswith("_")]
    assert [ast.unparse(n) for n in reads] == ["env._qpos"]
