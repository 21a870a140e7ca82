"""The notebooks, examples, benchmarks, docs and README use the current API: no deprecated name or pattern.

A static check, so it is fast: the Python of ``examples/*.py``, ``benchmarks/*.py``, the notebooks' code cells
and the ```` ```python ```` blocks of ``docs/**/*.md`` and ``README.md`` is parsed (string constants that are
themselves code, such as a notebook's test template, too), and every ``toolbox`` command line in them and in
the Markdown (fenced blocks and inline code) is read for its options. It flags

* a keyword argument under its deprecated name (``verify(n=...)``, ``verify(return_rollouts=...)``,
  ``sample_region(n=...)``, …), with the list read from the toolbox's sources: every
  ``renamed_keyword(function, ..., old, new, ...)`` call, and every ``deprecated.pop("old")`` in a function
  whose ``**deprecated`` collects the old names;
* unpacking `verify`'s result (``certificate, rollouts = verify(...)``, or a name bound to it);
* a certificate attribute read off a `Verification` (``verify(...).coverage``, or ``v = verify(...)`` then
  ``v.violation``; also ``d[key] = verify(...)`` then ``d[key].violation``), which only works through the
  deprecated forwarding;
* an old spelling of a ``toolbox`` command-line option (``--n``, ``--beta``, ``--delta``), read from the
  parser: the first spelling of an option is its name, any other is an old one (which ``verify`` and
  ``certify`` warn about).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import re
import textwrap
from functools import lru_cache
from pathlib import Path

import pytest

from toolbox.conformal import Verification

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "toolbox"
FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[\w-]*)[^\n]*\n(?P<body>.*?)^(?P=indent)```", re.S | re.M)
PYTHON_FENCES = ("python", "py", "pycon")


# ---- what is deprecated, read from the code -----------------------------------------------------------
@lru_cache(maxsize=None)
def deprecated_keywords() -> dict[str, frozenset[str]]:
    """{function name: its deprecated keyword names}, from the toolbox's sources."""
    found: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and _called_name(node) == "renamed_keyword" and len(node.args) >= 3:
                function, old = node.args[0], node.args[2]
                if isinstance(function, ast.Constant) and isinstance(old, ast.Constant):
                    found.setdefault(function.value, set()).add(old.value)
            if isinstance(node, ast.Call) and _called_name(node) == "n_samples_keyword" and node.args:
                function = node.args[0]  # n_samples_keyword(function, ...) renames n to n_samples
                if isinstance(function, ast.Constant):
                    found.setdefault(function.value, set()).add("n")
            if isinstance(node, ast.FunctionDef) and node.args.kwarg is not None and node.args.kwarg.arg == "deprecated":
                for inner in ast.walk(node):
                    if (isinstance(inner, ast.Call) and isinstance(inner.func, ast.Attribute)
                            and inner.func.attr == "pop" and isinstance(inner.func.value, ast.Name)
                            and inner.func.value.id == "deprecated" and inner.args
                            and isinstance(inner.args[0], ast.Constant)):
                        found.setdefault(node.name, set()).add(inner.args[0].value)
    return {function: frozenset(names) for function, names in found.items()}


@lru_cache(maxsize=None)
def verification_attributes() -> frozenset[str]:
    """What a Verification answers without the deprecated forwarding to its certificate."""
    return frozenset({field.name for field in dataclasses.fields(Verification)}
                     | {name for name in dir(Verification) if not name.startswith("_")})


@lru_cache(maxsize=None)
def cli_spellings() -> tuple[frozenset[str], dict[str, dict[str, str]]]:
    """The ``toolbox`` subcommands, and per subcommand {old option spelling: its name}."""
    from toolbox.cli import build_parser

    commands, old = set(), {}
    for action in build_parser()._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command, parser in action.choices.items():
                commands.add(command)
                for option in parser._actions:
                    if len(option.option_strings) > 1 and not isinstance(option, argparse._HelpAction):
                        name, *others = option.option_strings
                        old.setdefault(command, {}).update({spelling: name for spelling in others})
    return frozenset(commands), old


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

    def _report(self, node: ast.AST, message: str) -> None:
        self.findings.append(f"{self.where}:{getattr(node, 'lineno', '?')}: {message}")

    def visit_Call(self, node: ast.Call) -> None:
        name = _called_name(node)
        old = deprecated_keywords().get(name or "", frozenset())
        for keyword in node.keywords:
            if keyword.arg in old:
                self._report(node, f"{name}({keyword.arg}=...) is a deprecated keyword")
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
    """Deprecated option spellings in the ``toolbox`` command lines of ``text``: (offset in ``text``, message)."""
    commands, old = cli_spellings()
    pattern = re.compile(r"(?:^|[\s`'\"(/])toolbox(?:\s+--threads[=\s]\S+)?\s+(?P<command>" + "|".join(
        sorted(commands)) + r")\b(?P<args>(?:[^`\n\\]|\\\n|\\)*)")
    findings = []
    for match in pattern.finditer(text):
        renamed = old.get(match["command"], {})
        for token in match["args"].replace("\\\n", " ").split():
            spelling = token.split("=", 1)[0]
            if spelling in renamed:
                findings.append((match.start("command"), f"`toolbox {match['command']} {spelling}` is an old "
                                                            f"spelling; use {renamed[spelling]}"))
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
def test_the_deprecated_names_are_read_from_the_code():
    keywords = deprecated_keywords()
    assert {"n", "return_rollouts"} <= keywords["verify"]
    for function in ("sample_region", "sweep_levels", "directcp_certifier", "rejection_rates", "simulate",
                     "evaluate_quality", "run_attack"):
        assert "n" in keywords[function], function
    _, old = cli_spellings()
    assert old["verify"] == {"--n": "--n-samples", "--beta": "--confidence", "--delta": "--level"}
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
    ''')
    findings = check_python(old, "old.py")
    for expected in ("verify(n=...)", ".coverage", "unpacks", "verify(return_rollouts=...)", ".violation",
                     ".to_json", "sample_region(n=...)", "--delta", "--n` ", "--beta", ".n_failures"):
        assert any(expected in finding for finding in findings), (expected, findings)
    assert len(findings) == 12 and sum("unpacks" in finding for finding in findings) == 2, findings
    page = ("Run `toolbox --threads 1 simulate\n--n 500 --seed 0` or\n\n```bash\n.venv/bin/toolbox certify --n 20 "
            "\\\n    --k 1 --beta 0.1\n```\n\n```python\nv = verify(sc, f, method='jist', n_samples=5, confidence=0.1,"
            " seed=0)\nv.n_failures\n```\n")
    assert len(check_markdown(page, "page.md")) == 4, check_markdown(page, "page.md")


def test_the_checks_accept_the_current_api():
    new = textwrap.dedent('''
        verification = verify(sc, f, method="jist", n_samples=100, confidence=1e-3, seed=0, progress=False)
        cert, rollouts = verification.certificate, verification.rollouts
        print(verification.certificate.coverage, verification.region.describe(), verification.level, cert.violation)
        verification = something_else()
        verification.violation
        sample_region(sc, None, 5, seed=0)
        subprocess.run("toolbox verify --method jist --level 0.1 --n-samples 50 --confidence 1e-3 --seed 0")
        "python benchmarks/bench_verify.py --n 2000"
    ''')
    assert check_python(new, "new.py") == []


@pytest.mark.parametrize("path", user_facing_files(), ids=lambda path: str(path.relative_to(ROOT)))
def test_user_facing_files_use_the_current_api(path):
    findings = check_file(path)
    assert not findings, "old API in use:\n" + "\n".join(findings)
