"""CI gates that are tests: the pytest plugin stays light to import.

ruff, mypy and import-linter are not run here: ``make test`` runs them first (``make lint``).
"""

import json
import subprocess
import sys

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
