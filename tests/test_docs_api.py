"""The notebooks, examples, benchmarks, docs and README use the current API, read from the code.

Before 1.0 there are no compatibility shims: an old name is simply invalid, so this check holds every user-facing
file to the names the code has now. It is static, so it is fast: the Python of ``examples/*.py``,
``benchmarks/*.py``, the notebooks' code cells and the ```` ```python ```` blocks of ``docs/**/*.md`` and
``README.md`` is parsed (string constants that are themselves code, such as a notebook's test template, too),
and every ``toolbox`` command line in them and in the Markdown (fenced blocks and inline code) is read for its
options. It flags

* a keyword argument that the called toolbox function or class does not take (``verify(n=...)``,
  ``sample_region(n=...)``, ``simulate(n=...)``, …): the keywords are read from the signatures of every name in
  a toolbox module's ``__all__`` (a name defined several times takes the union; one that takes ``**kwargs`` is
  not checked);
* unpacking `verify`'s result (``certificate, rollouts = verify(...)``, or a name bound to it);
* a certificate attribute read off a `Verification` (``verify(...).coverage``, or ``v = verify(...)`` then
  ``v.violation``; also ``d[key] = verify(...)`` then ``d[key].violation``): only ``Verification``'s own fields
  and methods exist;
* an option of a ``toolbox`` command line that its sub-command's parser does not have (an old spelling such as
  ``--n``, ``--beta`` or ``--delta``; the parser takes no prefix of a longer option either).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import json
import pkgutil
import re
import textwrap
from functools import lru_cache
from pathlib import Path

import pytest

import toolbox
from toolbox.conformal import Verification

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "toolbox"
FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[\w-]*)[^\n]*\n(?P<body>.*?)^(?P=indent)```", re.S | re.M)
PYTHON_FENCES = ("python", "py", "pycon")
OPTIONAL_DEPENDENCIES = ("ray", "gymnasium", "cloudpickle")


# ---- the current names, read from the code --------------------------------------------------------------
def _parameters(value: object) -> frozenset[str] | None:
    """The keywords ``value`` accepts (None: any, it takes ``**kwargs``, or it has no signature)."""
    try:
        signature = inspect.signature(value)  # a class: its constructor's
    except (TypeError, ValueError):
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in signature.parameters.values()):
        return None
    return frozenset(name for name, p in signature.parameters.items()
                     if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY))


@lru_cache(maxsize=None)
def current_keywords() -> dict[str, frozenset[str]]:
    """{public toolbox function or class name: the keywords it takes}, for every name in a module's ``__all__``
    whose every definition has a fixed set of keywords."""
    found: dict[str, set[str] | None] = {}
    for module_info in pkgutil.walk_packages(toolbox.__path__, "toolbox."):
        try:
            module = importlib.import_module(module_info.name)
        except ImportError as error:  # only an optional backend that is not installed may be missing
            if (error.name or "").partition(".")[0] not in OPTIONAL_DEPENDENCIES:
                raise
            continue
        for name in getattr(module, "__all__", ()):
            value = getattr(module, name, None)
            if not callable(value):
                continue
            keywords = _parameters(value)
            if name in found and found[name] is None:
                continue
            found[name] = None if keywords is None else (found.get(name) or set()) | keywords
    return {name: frozenset(keywords) for name, keywords in found.items() if keywords is not None}


@lru_cache(maxsize=None)
def verification_attributes() -> frozenset[str]:
    """What a Verification answers: its fields and public methods and properties."""
    return frozenset({field.name for field in dataclasses.fields(Verification)}
                     | {name for name in dir(Verification) if not name.startswith("_")})


@lru_cache(maxsize=None)
def cli_options() -> dict[str, frozenset[str]]:
    """{``toolbox`` sub-command: every option string it accepts, the top-level parser's included}."""
    from toolbox.cli import build_parser

    parser = build_parser()
    top = {spelling for action in parser._actions for spelling in action.option_strings}
    options = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command, sub in action.choices.items():
                options[command] = frozenset(top | {spelling for option in sub._actions
                                                    for spelling in option.option_strings})
    return options


# ---- the checks -----------------------------------------------------------------------------------------
def _called_name(call: ast.Call) -> str | None:
    if isinstance(call.func, ast.Name):
        return call.func.id
    if isinstance(call.func, ast.Attribute):
        return call.func.attr
    return None


def _is_verify(node: ast.AST | None) -> bool:
    return isinstance(node, ast.Call) and _called_name(node) == "verify"


class _PythonChecker(ast.NodeVisitor):
    """Visits one namespace (a script, a notebook, a page's python blocks) in source order."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.findings: list[str] = []
        self.verifications: set[str] = set()   # names bound to a Verification
        self.containers: set[str] = set()      # names with name[...] = a Verification
        self.toolbox_modules: set[str] = {"toolbox", "tb"}  # names bound to toolbox modules
        self.local_names: set[str] = set()     # functions and classes defined here or imported from elsewhere

    def visit(self, node: ast.AST):
        if isinstance(node, ast.Module):  # bind the names first: a function may be called above its definition
            for inner in ast.walk(node):
                self._bind(inner)
        return super().visit(node)

    def _bind(self, node: ast.AST) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            self.local_names.add(node.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.partition(".")[0] == "toolbox":
                    self.toolbox_modules.add(alias.asname or "toolbox")
        elif isinstance(node, ast.ImportFrom):
            from_toolbox = (node.module or "").partition(".")[0] == "toolbox"
            for alias in node.names:
                bound = alias.asname or alias.name
                if not from_toolbox:
                    self.local_names.add(bound)
                elif inspect.ismodule(getattr(importlib.import_module(node.module), alias.name, None)):
                    self.toolbox_modules.add(bound)

    def _report(self, node: ast.AST, message: str) -> None:
        self.findings.append(f"{self.where}:{getattr(node, 'lineno', '?')}: {message}")

    def _is_toolbox_call(self, call: ast.Call) -> bool:
        """``name(...)`` with ``name`` not defined here nor imported from elsewhere, or ``tb.a.name(...)`` on a
        toolbox module; not a method of some other object (``league.run(...)``, ``_load(...).main(...)``)."""
        if isinstance(call.func, ast.Name):
            return call.func.id not in self.local_names
        node = call.func
        while isinstance(node, ast.Attribute):
            node = node.value
        return isinstance(node, ast.Name) and node.id in self.toolbox_modules

    def visit_Call(self, node: ast.Call) -> None:
        name = _called_name(node)
        known = current_keywords().get(name or "") if self._is_toolbox_call(node) else None
        for keyword in node.keywords:
            if known is not None and keyword.arg is not None and keyword.arg not in known:
                self._report(node, f"{name}({keyword.arg}=...) is not a keyword of {name}; it takes "
                                   f"{', '.join(sorted(known))}")
        self.generic_visit(node)

    def _is_verification(self, node: ast.AST) -> bool:
        """``verify(...)``, a name bound to one, or ``d[key]`` after ``d[key] = verify(...)``."""
        return (_is_verify(node)
                or (isinstance(node, ast.Name) and node.id in self.verifications)
                or (isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name)
                    and node.value.id in self.containers))

    def visit_Assign(self, node: ast.Assign) -> None:
        self.visit(node.value)
        is_verification = self._is_verification(node.value)
        for target in node.targets:
            self.visit(target)
            if isinstance(target, (ast.Tuple, ast.List)) and is_verification:
                self._report(node, "unpacks verify's result; use verification.certificate / .rollouts")
            if isinstance(target, ast.Name):
                (self.verifications.add if is_verification else self.verifications.discard)(target.id)
            if isinstance(target, ast.Subscript) and isinstance(target.value, ast.Name) and is_verification:
                self.containers.add(target.value.id)

    def visit_Attribute(self, node: ast.Attribute) -> None:
        if self._is_verification(node.value) and node.attr not in verification_attributes():
            self._report(node, f"reads .{node.attr} off a Verification; use verification.certificate.{node.attr}")
        self.generic_visit(node)

    def visit_Constant(self, node: ast.Constant) -> None:
        if isinstance(node.value, str):
            self.findings += [f"{self.where}:{node.lineno}: {message}" for _, message in check_commands(node.value)]
            if "verify(" in node.value:  # code in a string, e.g. a test template written to a file
                try:
                    tree = ast.parse(textwrap.dedent(node.value))
                except SyntaxError:
                    return
                inner = _PythonChecker(f"{self.where}:{node.lineno} (string)")
                inner.visit(tree)
                self.findings += inner.findings


def check_python(source: str, where: str) -> list[str]:
    checker = _PythonChecker(where)
    checker.visit(ast.parse(source))
    return checker.findings


def check_commands(text: str) -> list[tuple[int, str]]:
    """Options that no parser has in the ``toolbox`` command lines of ``text``: (offset in ``text``, message)."""
    options = cli_options()
    pattern = re.compile(r"(?:^|[\s`'\"(/])toolbox(?:\.cli)?(?:\s+--threads[=\s]\S+)?\s+(?P<command>" + "|".join(
        sorted(options)) + r")\b(?P<args>(?:[^`\n\\]|\\\n|\\)*)")
    findings = []
    for match in pattern.finditer(text):
        known = options[match["command"]]
        for token in match["args"].replace("\\\n", " ").split():
            spelling = token.strip("[]").split("=", 1)[0]
            if spelling.startswith("--") and spelling != "--" and spelling not in known:
                findings.append((match.start("command"), f"`toolbox {match['command']} {spelling}` is not an option "
                                                            f"of toolbox {match['command']}"))
    return findings


def check_markdown(text: str, where: str) -> list[str]:
    found, python = [], []
    for match in FENCE.finditer(text):
        if match["lang"] in PYTHON_FENCES:
            python.append(textwrap.dedent(match["body"]))
        else:
            found += [(match.start("body") + offset, message) for offset, message in check_commands(match["body"])]
    # inline code, which may run over a line break; the fenced blocks blanked out, keeping the offsets
    prose = FENCE.sub(lambda match: re.sub(r"[^\n]", " ", match[0]), text)
    for span in re.finditer(r"`([^`]+)`", prose):
        found += [(span.start(1) + offset, message)
                  for offset, message in check_commands(span[1].replace("\n", " "))]
    findings = [f"{where}:{text.count(chr(10), 0, offset) + 1}: {message}" for offset, message in sorted(found)]
    if python:  # the blocks of a page continue one another (names defined in one are used in the next)
        findings += check_python("\n".join(python), f"{where} (python blocks)")
    return findings


def check_notebook(path: Path) -> list[str]:
    notebook = json.loads(path.read_text(encoding="utf-8"))
    code = "\n".join("".join(cell["source"]) for cell in notebook["cells"] if cell["cell_type"] == "code")
    text = "\n\n".join("".join(cell["source"]) for cell in notebook["cells"] if cell["cell_type"] == "markdown")
    where = str(path.relative_to(ROOT))
    return check_python(code, f"{where} (code cells)") + check_markdown(text, f"{where} (markdown cells)")


def user_facing_files() -> list[Path]:
    return sorted([*ROOT.glob("examples/*.py"), *ROOT.glob("benchmarks/*.py"), *ROOT.glob("notebooks/*.ipynb"),
                   *ROOT.glob("docs/**/*.md"), ROOT / "README.md"])


def check_file(path: Path) -> list[str]:
    if path.suffix == ".ipynb":
        return check_notebook(path)
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".md":
        return check_markdown(text, str(path.relative_to(ROOT)))
    return check_python(text, str(path.relative_to(ROOT)))


# ---- tests ----------------------------------------------------------------------------------------------
def test_the_current_names_are_read_from_the_code():
    keywords = current_keywords()
    for function in ("verify", "sample_region", "simulate", "evaluate_quality", "run_attack"):
        assert "n_samples" in keywords[function] and "n" not in keywords[function], function
    assert "return_rollouts" not in keywords["verify"]
    options = cli_options()
    assert {"--n-samples", "--confidence", "--level", "--seed"} <= options["verify"]
    for command in ("certify", "simulate", "evaluate", "attack", "study", "regimes", "verify"):
        assert "--n-samples" in options[command] and not {"--n", "--beta", "--delta"} & options[command], command
    assert {"certificate", "region", "rollouts", "initial_states"} <= verification_attributes()
    assert not {"violation", "coverage", "to_json"} & verification_attributes()


def test_the_checks_find_old_usage():
    old = textwrap.dedent('''
        import toolbox as tb
        cert = tb.conformal.verify(sc, f, method="jist", n=100, confidence=1e-3, seed=0)
        print(cert.coverage, cert.certificate)
        certificate, rollouts = verify(sc, f, method="jist", n_samples=9, confidence=0.1, seed=0, return_rollouts=True)
        runs = {}
        runs["a"] = verify(sc, f, method="directcp", n_samples=9, confidence=0.1, seed=0)
        runs["a"].violation
        verify(sc, f, method="directcp", n_samples=9, confidence=0.1, seed=0).to_json("x.json")
        sample_region(sc, None, n=5, seed=0)
        subprocess.run("toolbox verify --method jist --delta 0.1 --n 50 --beta 1e-3 --seed 0", shell=True)
        alias = runs["a"]
        alias.n_failures
        first, second = alias
        simulate(n=5, seed=0), evaluate_quality(n=5), run_attack(n=5)
    ''')
    findings = check_python(old, "old.py")
    for expected in ("verify(n=...)", ".coverage", "unpacks", "verify(return_rollouts=...)", ".violation",
                     ".to_json", "sample_region(n=...)", "--delta", "--n` ", "--beta", ".n_failures", "simulate(n=...)",
                     "evaluate_quality(n=...)", "run_attack(n=...)"):
        assert any(expected in finding for finding in findings), (expected, findings)
    assert len(findings) == 15 and sum("unpacks" in finding for finding in findings) == 2, findings
    page = ("Run `toolbox --threads 1 simulate\n--n 500 --seed 0` or\n\n```bash\n.venv/bin/toolbox certify --n 20 "
            "\\\n    --k 1 --beta 0.1\n```\n\n```python\nv = verify(sc, f, method='jist', n_samples=5, confidence=0.1,"
            " seed=0)\nv.n_failures\n```\n`python -m toolbox.cli evaluate --n-sample 5`\n")
    assert len(check_markdown(page, "page.md")) == 5, check_markdown(page, "page.md")


def test_the_checks_accept_the_current_api():
    new = textwrap.dedent('''
        verification = verify(sc, f, method="jist", n_samples=100, confidence=1e-3, seed=0, progress=False)
        cert, rollouts = verification.certificate, verification.rollouts
        print(verification.certificate.coverage, verification.region.describe(), verification.level, cert.violation)
        verification = something_else()
        verification.violation
        sample_region(sc, None, 5, seed=0)
        simulate(n_samples=5, seed=0), evaluate_quality(n_samples=5, workers=0), run_attack(n_samples=5, workers=0)
        subprocess.run("toolbox verify --method jist --level 0.1 --n-samples 50 --confidence 1e-3 --seed 0")
        "python benchmarks/bench_verify.py --n 2000"
        "toolbox evaluate [--workers 0] --n-samples 20"
    ''')
    assert check_python(new, "new.py") == []


@pytest.mark.parametrize("path", user_facing_files(), ids=lambda path: str(path.relative_to(ROOT)))
def test_user_facing_files_use_the_current_api(path):
    findings = check_file(path)
    assert not findings, "old API in use:\n" + "\n".join(findings)


def test_a_stale_spelling_injected_into_a_shipped_file_is_caught():
    """The README, a notebook and an example, each with one current name put back to its old spelling."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert check_markdown(readme, "README.md") == []
    for current, stale in (("--n-samples", "--n"), ("--confidence", "--beta"), ("n_samples=", "n=")):
        assert current in readme
        assert check_markdown(readme.replace(current, stale, 1), "README.md"), stale
    notebook = json.loads((ROOT / "notebooks" / "01_quickstart.ipynb").read_text(encoding="utf-8"))
    code = "\n".join("".join(c["source"]) for c in notebook["cells"] if c["cell_type"] == "code")
    assert "n_samples=" in code and check_python(code, "01_quickstart.ipynb") == []
    assert any("verify(n=...)" in finding for finding in check_python(code.replace("n_samples=", "n="),
                                                                       "01_quickstart.ipynb"))
    example = (ROOT / "examples" / "quickstart.py").read_text(encoding="utf-8")
    assert "n_samples=n_samples" in example and check_python(example, "quickstart.py") == []
    assert any("verify(n=...)" in finding for finding in check_python(example.replace("n_samples=n_samples",
                                                                                       "n=n_samples"), "quickstart.py"))
