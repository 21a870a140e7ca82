"""CI gates that are tests: the pytest plugin stays light to import; no private name is imported across modules;
modules and functions stay small (issue 23's targets).

ruff, mypy and import-linter are not run here: ``make test`` runs them first (``make lint``).
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("torch", "casadi", "scipy.stats", "toolbox.scenarios", "toolbox.filters", "toolbox.rollout", "toolbox.networks",
         "toolbox.conformal.regions", "toolbox.conformal.studies")


def test_pytest_plugin_imports_nothing_heavy():
    # pytest loads the plugin (entry point pytest11) in every session of every project installed next to
    # toolbox; it must not pay for torch, CasADi or scipy.stats until a fixture or option of it is used.
    code = ("import json, sys; import toolbox.conformal.pytest_plugin; "
            f"print(json.dumps([m for m in {list(HEAVY)!r} if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_toolbox_subpackages_load_on_first_use():
    code = ("import sys, toolbox as tb; assert 'torch' not in sys.modules; "
            "assert tb.scenarios.get is not None and 'torch' in sys.modules; "
            "assert tb.conformal.verify.__name__ == 'verify'; print(sorted(dir(tb)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "scenarios" in out.stdout


# ---- the house rules: no private name crosses a module, modules and functions stay small -----------------------
#
# A private name (one leading underscore, not a dunder) belongs to the module that defines it. The gate fails
# when a module of toolbox/ imports one from another toolbox module — ``from toolbox.x import _y`` (relative
# imports too), ``from toolbox import _module`` — or reads one off an imported toolbox module
# (``import toolbox.x as x; x._y``, ``toolbox.x._y``). Binding a *public* name to a private local alias
# (``from toolbox.x import y as _y``) is allowed: nothing private crosses. Public names of the package-private
# helper module ``toolbox._lazy`` are allowed (it is the one module the architecture gives to every layer).
# Third-party private names are not this gate's business.

TOOLBOX = Path(__file__).resolve().parents[1] / "toolbox"
MAX_FILE_LINES = 600          # a module longer than this is "over 600 lines"
MAX_LONG_FILES = 2            # issue 23's target: at most two such modules in toolbox/
MAX_FUNCTION_LINES = 60       # a function longer than this (docstring excluded) is "long"
MAX_LONG_FUNCTIONS = 4        # issue 23's target: at most four long functions in toolbox/


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(root: Path, dotted: str) -> bool:
    """Whether ``dotted`` (e.g. ``toolbox.filters.qp``) names a module or package under ``root``."""
    path = root.parent.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _dotted(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def private_imports(root: Path = TOOLBOX) -> list[str]:
    """Every private name that a module under ``root`` takes from another module under ``root``, as
    ``"path:line: from module import name"`` (or ``"path:line: module.name"`` for an attribute read)."""
    package = root.name
    found = []
    for path in sorted(root.rglob("*.py")):
        here = _module_name(root, path)
        is_package = path.name == "__init__.py"
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        modules: dict[str, str] = {}  # local name -> the toolbox module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here.split(".") if is_package else here.split(".")[:-1]
                    base = base[:len(base) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                if source != package and not source.startswith(package + "."):
                    continue
                for alias in node.names:
                    if _is_private(alias.name) and source != here:
                        found.append(f"{path.relative_to(root.parent)}:{node.lineno}: from {source} import {alias.name}")
                    elif _is_module(root, f"{source}.{alias.name}"):
                        modules[alias.asname or alias.name] = f"{source}.{alias.name}"
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name == package or alias.name.startswith(package + "."):
                        if any(_is_private(part) for part in alias.name.split(".")[1:]) and alias.name != f"{package}._lazy":
                            found.append(f"{path.relative_to(root.parent)}:{node.lineno}: import {alias.name}")
                        if alias.asname:
                            modules[alias.asname] = alias.name
                        else:
                            modules[package] = package
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _is_private(node.attr):
                owner = _dotted(node.value)
                if owner is None:
                    continue
                head, _, rest = owner.partition(".")
                if head not in modules:
                    continue
                target = modules[head] + (f".{rest}" if rest else "")
                if target != here and _is_module(root, target):
                    found.append(f"{path.relative_to(root.parent)}:{node.lineno}: {target}.{node.attr}")
    return found


def function_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines of a def from ``def`` to its last line (decorators excluded), less its docstring's lines."""
    total = node.end_lineno - node.lineno + 1  # type: ignore[operator]
    first = node.body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
        total -= first.end_lineno - first.lineno + 1  # type: ignore[operator]
    return total


def size_report(root: Path = TOOLBOX) -> tuple[list[str], list[str]]:
    """(modules over MAX_FILE_LINES lines, functions over MAX_FUNCTION_LINES lines), each ``"path: n"``."""
    files, functions = [], []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        name = path.relative_to(root.parent)
        if len(text.splitlines()) > MAX_FILE_LINES:
            files.append(f"{name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text, filename=str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and function_lines(node) > MAX_FUNCTION_LINES:
                functions.append(f"{name}:{node.lineno} {node.name}: {function_lines(node)} lines")
    return files, functions


def test_no_private_name_is_imported_across_modules():
    found = private_imports()
    assert not found, "private names imported across modules:\n  " + "\n  ".join(found)


def test_modules_and_functions_stay_small():
    files, functions = size_report()
    assert len(files) <= MAX_LONG_FILES and len(functions) <= MAX_LONG_FUNCTIONS, (
        f"{len(files)} modules over {MAX_FILE_LINES} lines (at most {MAX_LONG_FILES}):\n  " + "\n  ".join(files)
        + f"\n{len(functions)} functions over {MAX_FUNCTION_LINES} lines, docstrings excluded "
        f"(at most {MAX_LONG_FUNCTIONS}):\n  " + "\n  ".join(functions))


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "toolbox"
    for name, text in {"__init__.py": "", "a/__init__.py": "", "_lazy.py": "def lazy_exports(): ...\n",
                       **files}.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


@pytest.mark.parametrize("text", [
    "from toolbox.a.m import _hidden\n",
    "from .m import _hidden\n",
    "from toolbox.a import _m\n",
    "import toolbox.a.m as m\nm._hidden()\n",
    "import toolbox.a.m\ntoolbox.a.m._hidden()\n",
    "from toolbox.a import m\nm._hidden()\n",
])
def test_the_private_import_gate_catches_every_form(tmp_path, text):
    root = _package(tmp_path, {"a/m.py": "def _hidden(): ...\ndef shown(): ...\n", "a/_m.py": "", "a/user.py": text})
    assert len(private_imports(root)) == 1, private_imports(root)


def test_the_private_import_gate_allows_public_names_and_private_aliases(tmp_path):
    root = _package(tmp_path, {"a/m.py": "def _hidden(): ...\ndef shown(): ...\nx = _hidden\n",
                               "a/user.py": ("from toolbox.a.m import shown as _shown\nfrom toolbox._lazy import "
                                             "lazy_exports\nimport toolbox.a.m as m\nm.shown()\nm.__name__\n"
                                             "from numpy import _NoValue\nself._cache = None\n")})
    assert private_imports(root) == []


def test_the_size_gate_counts_long_functions_without_docstrings(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(59))
    doc = '    """' + "\n".join("doc" for _ in range(30)) + '"""\n'
    root = _package(tmp_path, {"a/m.py": f"def short():\n{doc}{body}\n\ndef long():\n{body}\n    y = 1\n    z = 2\n"})
    files, functions = size_report(root)
    assert files == [] and [f.split()[1] for f in functions] == ["long:"]
