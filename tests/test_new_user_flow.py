"""The how-to's flow, as a new user runs it (docs/howto/bring-your-own-system.md, issue 20's "Done when"):
``toolbox train`` on ``examples.unicycle_crossing:declaration``, then ``toolbox verify`` (DirectCP, JIST) with
no network flag (the bundle train installed), then the Python deployment step (VerifiedFilter from the
certificate verify saved), each a fresh process in the repository root with a scratch TOOLBOX_BUNDLE_DIR.

At a smoke budget (value, fallback, adversary and h_L only, N = 40): it proves the commands connect, not the
certificates' quality (the how-to records those, at the short preset).
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "examples.unicycle_crossing:declaration"
STAGES = "value,fallback,adversary,inference_score"

DEPLOY = """
from toolbox.conformal.verify import verify
from toolbox.filters import VerifiedFilter, make_filter
from toolbox.networks.resolve import resolve_scenario

sc = resolve_scenario("{scenario}")
flt = make_filter(sc, "switch", level=0.1)
jist = verify(sc, flt, method="jist", n_samples=40, confidence=1e-3, seed=0, checkpoint_dir="{checkpoint}",
              keep_trials=False, progress=False)
deployed = VerifiedFilter.from_verification(jist, raise_on_reject=False, numerics="ignore")
z = sc.sample_initial_states(8, 1).states
out = deployed.filter(z, sc.task_policy(z))
print("deployed", jist.certificate.n_failures, int(out.rejected.sum()), tuple(out.actions.shape))
"""


def _run(args, env, cwd, returncode=0):
    result = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == returncode, f"{args}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout + result.stderr


@pytest.mark.slow
def test_train_verify_deploy_from_the_repository_root(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT), TOOLBOX_BUNDLE_DIR=str(tmp_path / "bundles"))
    env.pop("TOOLBOX_ARTIFACT_DIR", None)
    cli = ["-m", "toolbox.cli"]
    verify = [*cli, "verify", "--scenario", SCENARIO, "--level", "0.1", "--n-samples", "40", "--confidence", "1e-3",
              "--seed", "0", "--workers", "0", "--no-progress"]
    before = _run([*verify, "--method", "directcp"], env, ROOT, returncode=2)  # not trained yet: says what to do
    assert f"run `toolbox train --scenario {SCENARIO}" in before and str(tmp_path / "bundles") in before, before
    train = _run([*cli, "train", "--scenario", SCENARIO, "--preset", "smoke", "--stages", STAGES,
                  "--work-dir", str(tmp_path / "work"), "--no-progress"], env, ROOT)
    assert "bundle installed in " + str(tmp_path / "bundles") in train and "next: toolbox verify" in train, train
    checkpoint = tmp_path / "jist"
    printed = {}
    for method, extra in (("directcp", []), ("jist", ["--checkpoint-dir", str(checkpoint)])):
        out = _run([*verify, "--method", method, *extra], env, ROOT)
        found = re.search(r"N=40, k=(\d+),", out)
        assert found and "P(unsafe) ≤ ε" in out, out
        printed[method] = int(found.group(1))
    deployed = _run(["-c", DEPLOY.format(scenario=SCENARIO, checkpoint=checkpoint)], env, ROOT).split()
    # the deployed filter carries the very certificate `toolbox verify` saved, and acts on 8 fresh P_0 states
    assert deployed[:2] == ["deployed", str(printed["jist"])] and deployed[-2:] == ["(8,", "2)"], deployed
