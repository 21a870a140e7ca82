"""Pytest plugin: regression tests for certificates against golden JSON files.

Registered through the ``pytest11`` entry point ``toolbox``; without it, enable it with
``pytest -p toolbox.conformal.pytest_plugin`` (not both: pytest refuses to register a
plugin twice). It adds the ``--update-certificates`` option and the
``certificate_regression`` fixture:

    def test_jist_certificate(certificate_regression):
        certificate = verify(...).certificate  # from a seeded run
        certificate_regression.check(certificate, min_coverage=0.99)

The golden file is ``<test file dir>/certificates/<test name>.json``. A check fails if the
golden is missing, if the new certificate's result differs from it (all fields but
``wall_time_s`` and ``toolbox_version``, compared exactly), or if its coverage 1 − ε falls
below the golden's (or below ``min_coverage``). ``pytest --update-certificates`` writes
goldens whose result changed, then passes.

Goldens written before certificates identified what they certify (``value_hash``, ``inference_score_hash``,
``opponent_hash``, ``inference_threshold``, ``bound_thresholds``; `toolbox.conformal.IDENTITY_FIELDS`) still
pass: an identification field is compared only when the golden records it. ``--update-certificates`` leaves
such a golden alone while its numbers are unchanged.

``check(..., provenance={...})`` also pins what made the certificate, e.g. the content hashes of
the networks under test (`toolbox.networks.artifacts.network_hash`): the golden stores them under
``"provenance"``, and a check fails when they differ, even if the certificate happens to match.
So re-shipping networks without ``--update-certificates`` fails the tests.

The ``toolbox_scenario`` fixture is the scenario a project's certificate tests run on, spelled as on the
command line: ``pytest --toolbox-scenario mylab.crossing:declaration`` (a registered name, an installed
entry point's, or ``package.module:attribute``; the rootdir and the working directory are importable), or
``toolbox_scenario = ...`` in the ini file; the default is ``vehicle_pedestrian``. Its networks come from
``--toolbox-bundle DIR`` when given, else from the bundle found for its declaration
(`toolbox.networks.resolve.resolve_scenario`, as every ``toolbox`` command does):

    def test_crossing_certificate(toolbox_scenario, certificate_regression):
        safety_filter = make_filter(toolbox_scenario, "switch", level=0.1)
        certificate_regression.check(verify(toolbox_scenario, safety_filter, ...).certificate)
"""

import json
import re
from pathlib import Path
from typing import Mapping, Optional

import pytest

from toolbox.conformal.certificate import IDENTITY_FIELDS, Certificate

__all__ = ["CertificateRegression"]

_UPDATE_OPTION = "--update-certificates"
_SCENARIO_OPTION = "--toolbox-scenario"
_BUNDLE_OPTION = "--toolbox-bundle"
_DEFAULT_SCENARIO = "vehicle_pedestrian"
_updated_paths_key = pytest.StashKey[list[Path]]()
_UNSAFE_FILENAME_CHARACTERS = re.compile(r"[^A-Za-z0-9_.-]+")


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("toolbox", "toolbox certificate regression")
    group.addoption(
        _UPDATE_OPTION,
        action="store_true",
        default=False,
        help="rewrite golden certificate files instead of comparing against them",
    )
    group.addoption(
        _SCENARIO_OPTION,
        default=None,
        metavar="SCENARIO",
        help="the scenario of the toolbox_scenario fixture: a registered name, an installed one, or "
             "package.module:attribute naming a ScenarioDeclaration or a factory (default: the ini's "
             f"toolbox_scenario, else {_DEFAULT_SCENARIO})",
    )
    group.addoption(
        _BUNDLE_OPTION,
        default=None,
        metavar="DIR",
        help="the bundle of trained networks of the toolbox_scenario fixture (default: the one found for its "
             "declaration)",
    )
    parser.addini("toolbox_scenario", help="the default of --toolbox-scenario", default=None)


def pytest_configure(config: pytest.Config) -> None:
    config.stash[_updated_paths_key] = []


def pytest_terminal_summary(
    terminalreporter: pytest.TerminalReporter, exitstatus: int, config: pytest.Config
) -> None:
    updated = config.stash.get(_updated_paths_key, [])
    if updated:
        terminalreporter.write_sep("-", f"updated {len(updated)} golden certificate(s)")
        for path in updated:
            terminalreporter.write_line(f"updated golden certificate {path}")


class CertificateRegression:
    """Compares certificates with golden files next to the test (the fixture's value).

    Args:
        test_path: path of the test module; goldens live in its ``certificates/`` folder.
        test_name: name of the test item, the default golden name.
        update: whether to rewrite goldens instead of comparing (``--update-certificates``).
        updated_paths: list that rewritten golden paths are appended to, for the summary.
    """

    def __init__(
        self, *, test_path: Path, test_name: str, update: bool, updated_paths: list[Path]
    ) -> None:
        self._directory = Path(test_path).parent / "certificates"
        self._test_name = test_name
        self._update = update
        self._updated_paths = updated_paths
        self._checked_names: set[Path] = set()

    def golden_path(self, name: Optional[str] = None) -> Path:
        """Path of the golden file for ``name`` (default: the test's name)."""
        if name is None:
            name = _UNSAFE_FILENAME_CHARACTERS.sub("_", self._test_name)
        elif not name or _UNSAFE_FILENAME_CHARACTERS.search(name) or name.startswith("."):
            raise ValueError(f"name must be a plain file stem of [A-Za-z0-9_.-], got {name!r}")
        return self._directory / f"{name}.json"

    def check(
        self,
        certificate: Certificate,
        name: Optional[str] = None,
        min_coverage: Optional[float] = None,
        provenance: Optional[Mapping[str, str]] = None,
    ) -> None:
        """Fail the test unless ``certificate`` matches its golden file.

        Args:
            certificate: the certificate just computed (or the `toolbox.conformal.Verification` holding it).
            name: golden file stem; defaults to the test's name. Must be unique per test.
            min_coverage: coverage floor 1 − ε; replaces the golden's coverage as the floor,
                and is enforced under ``--update-certificates`` too (nothing is written
                when it fails).
            provenance: what made the certificate, as ``{name: str}`` (e.g. network content
                hashes); compared exactly with the golden's, and stored with it on update.

        Raises:
            TypeError: if ``certificate`` is not a Certificate.
            ValueError: if ``name`` is not a plain file stem or was already checked.
        """
        if not isinstance(certificate, Certificate) and isinstance(getattr(certificate, "certificate", None),
                                                                   Certificate):
            certificate = certificate.certificate  # a Verification
        if not isinstance(certificate, Certificate):
            raise TypeError(f"certificate must be a Certificate, got {type(certificate).__name__}")
        if min_coverage is not None and not 0.0 <= min_coverage <= 1.0:
            raise ValueError(f"min_coverage must be in [0, 1], got {min_coverage!r}")
        if provenance is not None:
            if not isinstance(provenance, Mapping) or not all(
                    isinstance(k, str) and isinstance(v, str) for k, v in provenance.items()):
                raise ValueError(f"provenance must be a mapping of str to str, got {provenance!r}")
            provenance = dict(sorted(provenance.items()))
        path = self.golden_path(name)
        if path in self._checked_names:
            raise ValueError(f"name {path.stem!r} was already checked in this test")
        self._checked_names.add(path)

        if self._update:
            self._write(certificate, path, min_coverage, provenance)
            return
        if not path.exists():
            pytest.fail(
                f"no golden certificate at {path}; run pytest with {_UPDATE_OPTION} "
                f"to create it",
                pytrace=False,
            )
        golden, golden_provenance, recorded = _read_golden(path)
        problems = []
        if provenance is not None and golden_provenance != provenance:
            problems.append(_provenance_report(golden_provenance, provenance, path))
        floor = golden.coverage if min_coverage is None else min_coverage
        if certificate.coverage < floor:
            source = "min_coverage" if min_coverage is not None else "golden coverage"
            new_text, floor_text = _distinct_percents(certificate.coverage, floor)
            problems.append(
                f"coverage regressed: 1−ε = {new_text} is below the {source} {floor_text}"
            )
        if not _same_result(golden, certificate, recorded):
            problems.append(_difference_report(golden, certificate, path, recorded))
        if problems:
            pytest.fail("\n\n".join(problems), pytrace=False)

    def _write(self, certificate: Certificate, path: Path, min_coverage: Optional[float],
               provenance: Optional[dict[str, str]] = None) -> None:
        if min_coverage is not None and certificate.coverage < min_coverage:
            new_text, floor_text = _distinct_percents(certificate.coverage, min_coverage)
            pytest.fail(
                f"coverage regressed: 1−ε = {new_text} is below "
                f"min_coverage {floor_text}; golden {path} not updated",
                pytrace=False,
            )
        if path.exists():
            golden, golden_provenance, recorded = _read_golden(path)
            if _same_result(golden, certificate, recorded) and golden_provenance == provenance:
                return  # unchanged result: keep the file, avoid churn in wall_time_s
        path.parent.mkdir(parents=True, exist_ok=True)
        if provenance is None:
            certificate.to_json(path)
        else:
            data = dict(certificate.to_dict(), provenance=provenance)
            path.write_text(json.dumps(data, sort_keys=True, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        self._updated_paths.append(path)


@pytest.fixture
def certificate_regression(request: pytest.FixtureRequest) -> CertificateRegression:
    """Check certificates against ``certificates/<test name>.json`` next to the test."""
    return CertificateRegression(
        test_path=request.path,
        test_name=request.node.name,
        update=request.config.getoption(_UPDATE_OPTION),
        updated_paths=request.config.stash[_updated_paths_key],
    )


@pytest.fixture(scope="session")
def toolbox_scenario(request: pytest.FixtureRequest):
    """The scenario of ``--toolbox-scenario`` (or the ini's ``toolbox_scenario``, else ``vehicle_pedestrian``),
    with the networks of ``--toolbox-bundle`` or of the bundle found for it."""
    import sys

    from toolbox.networks.resolve import resolve_scenario

    config = request.config
    spelling = config.getoption(_SCENARIO_OPTION) or config.getini("toolbox_scenario") or _DEFAULT_SCENARIO
    root = str(config.rootpath)
    if ":" in spelling and root not in sys.path:
        sys.path.insert(0, root)  # the project's own modules, wherever pytest was started in it
    try:
        return resolve_scenario(spelling, bundle=config.getoption(_BUNDLE_OPTION))
    except ValueError as error:
        pytest.fail(f"{_SCENARIO_OPTION} {spelling!r}: {error}", pytrace=False)


def _read_golden(path: Path) -> tuple[Certificate, Optional[dict[str, str]], frozenset[str]]:
    """The golden certificate, its provenance (None if the golden has none) and the keys the file records."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            raise ValueError("the JSON is not an object")
        provenance = data.pop("provenance", None)
        return Certificate.from_dict(data), provenance, frozenset(data)
    except (ValueError, TypeError) as error:  # json.JSONDecodeError is a ValueError
        pytest.fail(f"golden certificate {path} is unreadable: {error}", pytrace=False)


def _provenance_report(golden: Optional[dict[str, str]], new: dict[str, str], path: Path) -> str:
    lines = [f"provenance differs from golden {path} (e.g. the networks were re-shipped)"]
    if golden is None:
        lines.append("  the golden records no provenance")
    else:
        for key in sorted(set(golden) | set(new)):
            old, current = golden.get(key, "<missing>"), new.get(key, "<missing>")
            if old != current:
                lines.append(f"  {key}: {old} -> {current}")
    lines.append(f"check the new certificates, then run pytest with {_UPDATE_OPTION} to accept them")
    return "\n".join(lines)


def _compared_differences(golden: Certificate, new: Certificate, recorded: frozenset[str]) -> dict:
    """`Certificate.result_differences`, without the identification fields the golden does not record."""
    return {name: values for name, values in golden.result_differences(new).items()
            if name not in IDENTITY_FIELDS or name in recorded}


def _same_result(golden: Certificate, new: Certificate, recorded: frozenset[str]) -> bool:
    return not _compared_differences(golden, new, recorded)


def _difference_report(golden: Certificate, new: Certificate, path: Path, recorded: frozenset[str]) -> str:
    rows = [
        ("method", golden.method, new.method),
        ("level δ", golden.level, new.level),
        ("N", golden.n_samples, new.n_samples),
        ("k", golden.n_failures, new.n_failures),
        ("ε", golden.violation, new.violation),
        ("1−ε", _percent(golden.coverage, digits=4), _percent(new.coverage, digits=4)),
        ("seed", golden.seed, new.seed),
    ]
    label_width = max(len(label) for label, _, _ in rows)
    old_width = max(len("golden"), *(len(_cell(old)) for _, old, _ in rows))
    lines = [
        f"certificate differs from golden {path}",
        f"  {'':<{label_width}}  {'golden':<{old_width}}  new",
    ]
    for label, old, current in rows:
        marker = "  <- changed" if old != current else ""
        old_text, new_text = _cell(old), _cell(current)
        lines.append(f"  {label:<{label_width}}  {old_text:<{old_width}}  {new_text}{marker}")
    shown = {"method", "level", "n_samples", "n_failures", "violation", "seed"}
    others = {
        field: values
        for field, values in _compared_differences(golden, new, recorded).items()
        if field not in shown
    }
    for field, (old, current) in others.items():
        lines.append(f"  also changed: {field}: {old!r} -> {current!r}")
    lines.append(f"run pytest with {_UPDATE_OPTION} to accept the new certificate")
    return "\n".join(lines)


def _cell(value: object) -> str:
    return value if isinstance(value, str) and value.endswith("%") else repr(value)


def _percent(fraction: float, digits: int = 2) -> str:
    return f"{100.0 * fraction:.{digits}f} %"


def _distinct_percents(first: float, second: float) -> tuple[str, str]:
    """Both fractions as percentages, with enough digits (from 2) to tell them apart."""
    for digits in range(2, 17):
        first_text, second_text = _percent(first, digits), _percent(second, digits)
        if first_text != second_text:
            break
    return first_text, second_text
