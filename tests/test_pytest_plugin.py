"""The certificate_regression fixture, run inside pytester sessions."""

import importlib.metadata
import json

import pytest

from toolbox.conformal import Certificate

pytest_plugins = ["pytester"]

PLUGIN = "toolbox.conformal.pytest_plugin"

# The inner test builds its certificate from the JSON in a file written by the outer test,
# so each scenario only changes that file.
INNER_TEST = """
import pathlib
from toolbox.conformal import Certificate

def test_jist(certificate_regression):
    text = (pathlib.Path(__file__).parent / "new.json").read_text()
    certificate_regression.check(Certificate.from_json(text){arguments})
"""


def plugin_arguments():
    """``-p`` for the plugin, unless the ``pytest11`` entry point already loads it."""
    entry_points = importlib.metadata.entry_points(group="pytest11")
    if any(entry_point.value == PLUGIN for entry_point in entry_points):
        return []
    return ["-p", PLUGIN]


def golden_certificate(**overrides):
    fields = dict(
        method="jist", level=0.1, n_samples=20000, n_failures=107,
        violation=0.007898250774261678, confidence=1e-5, seed=7, horizon=50,
        acceptance_rate=0.913, n_inference_failures=120,
        n_failures_with_inference_failure=101, wall_time_s=12.3, toolbox_version="0.1.0",
    )
    fields.update(overrides)
    return Certificate(**fields)


@pytest.fixture
def session(pytester):
    """Write the inner test; return a runner taking the new certificate and the golden."""

    def run(new, golden=None, *options, arguments=""):
        pytester.makepyfile(test_inner=INNER_TEST.format(arguments=arguments))
        new.to_json(pytester.path / "new.json")
        if golden is not None:
            (pytester.path / "certificates").mkdir(exist_ok=True)
            golden.to_json(pytester.path / "certificates" / "test_jist.json")
        return pytester.runpytest(*plugin_arguments(), "-p", "no:cacheprovider", *options)

    return run


def test_matching_certificate_passes(session):
    # Only provenance differs: a re-run on another machine / version still passes.
    new = golden_certificate(wall_time_s=3.0, toolbox_version="0.2.0")
    result = session(new, golden_certificate())
    result.assert_outcomes(passed=1)


def test_mismatch_reports_old_and_new(session):
    new = golden_certificate(n_failures=108, violation=0.0079, seed=8)
    result = session(new, golden_certificate())
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        [
            "*certificate differs from golden*certificates/test_jist.json",
            "*golden*new",
            "*method*'jist'*'jist'",
            "*N*20000*20000",
            "*k*107*108*<- changed",
            "*ε*0.007898250774261678*0.0079*<- changed",
            "*1−ε*99.2102 %*99.2100 %*<- changed",
            "*seed*7*8*<- changed",
            "*run pytest with --update-certificates*",
        ]
    )
    assert "coverage regressed" in result.stdout.str()  # 1 − 0.0079 < 1 − 0.0078982…


def test_mismatch_with_better_coverage_is_not_a_regression(session):
    new = golden_certificate(n_failures=100, violation=0.0075, n_failures_with_inference_failure=95)
    result = session(new, golden_certificate())
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*k*107*100*<- changed"])
    assert "coverage regressed" not in result.stdout.str()


def test_other_changed_fields_are_listed(session):
    result = session(golden_certificate(horizon=60), golden_certificate())
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*also changed: horizon: 50 -> 60*"])


def test_coverage_regression(session):
    new = golden_certificate(n_failures=438, violation=0.0266430231789844)
    result = session(new, golden_certificate())
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        ["*coverage regressed: 1−ε = 97.34 % is below the golden coverage 99.21 %*"]
    )


def test_min_coverage_replaces_golden_floor(session):
    new = golden_certificate(n_failures=438, violation=0.0266430231789844)
    result = session(new, golden_certificate(), arguments=", min_coverage=0.995")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        ["*coverage regressed: 1−ε = 97.34 % is below the min_coverage 99.50 %*"]
    )


def test_min_coverage_fails_even_when_result_matches(session):
    result = session(golden_certificate(), golden_certificate(), arguments=", min_coverage=0.995")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*coverage regressed*min_coverage 99.50 %*"])
    assert "certificate differs" not in result.stdout.str()


def test_missing_golden_fails_and_creates_nothing(session, pytester):
    result = session(golden_certificate())
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        ["*no golden certificate at*certificates/test_jist.json; "
         "run pytest with --update-certificates to create it*"]
    )
    assert not (pytester.path / "certificates").exists()


def test_update_creates_missing_golden(session, pytester):
    new = golden_certificate()
    result = session(new, None, "--update-certificates")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*updated golden certificate*certificates/test_jist.json"])
    written = pytester.path / "certificates" / "test_jist.json"
    assert Certificate.from_json(written) == new


def test_update_rewrites_changed_golden(session, pytester):
    new = golden_certificate(n_failures=438, violation=0.0266430231789844, wall_time_s=2.5)
    result = session(new, golden_certificate(), "--update-certificates")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*updated 1 golden certificate(s)*"])
    written = pytester.path / "certificates" / "test_jist.json"
    assert Certificate.from_json(written) == new
    # ... and the next plain run passes against it.
    pytester.runpytest(*plugin_arguments(), "-p", "no:cacheprovider").assert_outcomes(passed=1)


def test_update_keeps_golden_with_same_result(session, pytester):
    golden = golden_certificate()
    result = session(golden_certificate(wall_time_s=99.0), golden, "--update-certificates")
    result.assert_outcomes(passed=1)
    assert "updated" not in result.stdout.str()
    written = pytester.path / "certificates" / "test_jist.json"
    assert json.loads(written.read_text())["wall_time_s"] == 12.3


def test_update_refuses_below_min_coverage(session, pytester):
    new = golden_certificate(n_failures=438, violation=0.0266430231789844)
    result = session(new, None, "--update-certificates", arguments=", min_coverage=0.99")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*coverage regressed*not updated*"])
    assert not (pytester.path / "certificates").exists()


def test_explicit_name_and_unreadable_golden(pytester):
    pytester.makepyfile(
        test_named="""
        from toolbox.conformal import Certificate

        def test_any(certificate_regression):
            certificate_regression.check(Certificate.from_json("certificate.json"), name="shared")
        """
    )
    golden_certificate().to_json(pytester.path / "certificate.json")
    (pytester.path / "certificates").mkdir()
    (pytester.path / "certificates" / "shared.json").write_text("{not json")
    result = pytester.runpytest(*plugin_arguments(), "-p", "no:cacheprovider")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*golden certificate*certificates/shared.json is unreadable*"])


def test_bad_names_and_repeated_checks(pytester):
    pytester.makepyfile(
        test_names="""
        import pytest
        from toolbox.conformal import Certificate

        def test_names(certificate_regression):
            certificate = Certificate.from_json("certificate.json")
            with pytest.raises(ValueError, match="name must be a plain file stem"):
                certificate_regression.check(certificate, name="../escape")
            with pytest.raises(TypeError, match="certificate must be a Certificate"):
                certificate_regression.check(certificate.to_dict())
            with pytest.raises(ValueError, match="min_coverage"):
                certificate_regression.check(certificate, min_coverage=1.5)
            certificate_regression.check(certificate, name="once")
            with pytest.raises(ValueError, match="already checked"):
                certificate_regression.check(certificate, name="once")

        @pytest.mark.parametrize("size", [1, 2])
        def test_parametrized(certificate_regression, size):
            assert certificate_regression.golden_path().name == f"test_parametrized_{size}_.json"
        """
    )
    golden_certificate().to_json(pytester.path / "certificate.json")
    (pytester.path / "certificates").mkdir()
    golden_certificate().to_json(pytester.path / "certificates" / "once.json")
    result = pytester.runpytest(*plugin_arguments(), "-p", "no:cacheprovider")
    result.assert_outcomes(passed=3)


def test_option_is_documented_in_help(pytester):
    result = pytester.runpytest(*plugin_arguments(), "--help")
    result.stdout.fnmatch_lines(["*--update-certificates*", "*rewrite golden certificate files*"])


PROVENANCE_TEST = """
import json, pathlib
from toolbox.conformal import Certificate

def test_jist(certificate_regression):
    here = pathlib.Path(__file__).parent
    certificate = Certificate.from_json((here / "new.json").read_text())
    certificate_regression.check(certificate, provenance=json.loads((here / "hashes.json").read_text()))
"""


@pytest.fixture
def provenance_session(pytester):
    def run(hashes, *options):
        pytester.makepyfile(test_inner=PROVENANCE_TEST)
        golden_certificate().to_json(pytester.path / "new.json")
        (pytester.path / "hashes.json").write_text(json.dumps(hashes))
        return pytester.runpytest(*plugin_arguments(), "-p", "no:cacheprovider", *options)

    return run


def test_provenance_is_pinned_and_a_change_fails_until_updated(provenance_session, pytester):
    shipped = {"value": "a" * 64, "fallback": "b" * 64}
    provenance_session(shipped, "--update-certificates").assert_outcomes(passed=1)
    written = json.loads((pytester.path / "certificates" / "test_jist.json").read_text())
    assert written["provenance"] == shipped and written["n_failures"] == 107
    provenance_session(shipped).assert_outcomes(passed=1)
    # re-shipped value network, same certificate: still a failure
    reshipped = dict(shipped, value="c" * 64)
    result = provenance_session(reshipped)
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*provenance differs from golden*", f"*value: {'a' * 64} -> {'c' * 64}*",
                                 "*--update-certificates*"])
    provenance_session(reshipped, "--update-certificates").assert_outcomes(passed=1)
    provenance_session(reshipped).assert_outcomes(passed=1)


def test_a_golden_without_provenance_fails_a_check_with_provenance(session, pytester):
    result = session(golden_certificate(), golden_certificate(), arguments=", provenance={'value': 'x'}")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*provenance differs*", "*the golden records no provenance*"])
