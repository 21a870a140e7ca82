"""`make demo` scaled down: this tree against a baseline tree, CPU time measured side by side, outputs checked
identical.

The workload is `toolbox regimes` with DEMO's settings (every regime, the δ grid, the bisection steps, the shard
size, the seeds) except N, the comparison's starts and the rejection samples, scaled by ``--n``. Each run is a
whole process (start-up and its worker pool included); its CPU time is user + system of the process and of every
worker it waited for (``RUSAGE_CHILDREN``), which other jobs on a shared machine disturb much less than the wall
time. A and B alternate, pair by pair::

    python benchmarks/bench_demo.py --baseline /tmp/base --pairs 3        # CPU A/B, then the identity check
    python benchmarks/bench_demo.py run --tree . --out /tmp/a              # one run (a fresh --out)
    python benchmarks/bench_demo.py same /tmp/a /tmp/b                     # identity of two outputs

``--baseline`` is a checkout of the code to compare with (e.g. ``git archive main | tar -x -C /tmp/base``).
Identity: every JSON result (regimes.json, each study.json, wall times and figure paths removed), regimes.md and
each study's table without its wall time, and the SHA-256 of every figure.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def run(tree: str, out: str, n: int, regimes: str, workers: int) -> None:
    """One scaled-down `run_regimes` with the toolbox of ``tree``."""
    sys.path.insert(0, str(Path(tree).resolve()))
    from dataclasses import replace

    from toolbox.study.regimes import DEMO, parse_regimes, run_regimes

    settings = replace(DEMO, n=n, comparison_n=(2 * n) // 5, rejection_samples=2 * n, workers=workers)
    run_regimes(settings, out, regimes=parse_regimes(regimes), progress=False, log=lambda *_: None)


def _strip(data):
    if isinstance(data, dict):
        return {k: _strip(v) for k, v in data.items() if k not in ("wall_time_s", "figures")}
    if isinstance(data, list):
        return [_strip(v) for v in data]
    return data


def outputs(out: str) -> dict[str, object]:
    """Every result under ``out``: JSON (wall times and figure paths removed), the summary table without its
    wall-time line, and each figure's SHA-256."""
    root = Path(out)
    found: dict[str, object] = {str(p.relative_to(root)): _strip(json.loads(p.read_text()))
                                for p in sorted(root.rglob("*.json")) if "checkpoints" not in p.parts}
    found.update({str(p.relative_to(root)): [line for line in p.read_text().splitlines()
                                             if not line.startswith("wall time")]
                  for p in sorted(root.rglob("*.md"))})
    found.update({str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                  for p in sorted(root.rglob("*.png"))})
    return found


def same(a: str, b: str) -> bool:
    """Whether two runs' outputs are identical (wall times aside); prints the first difference."""
    oa, ob = outputs(a), outputs(b)
    if oa.keys() != ob.keys():
        print(f"different files: {sorted(oa.keys() ^ ob.keys())}")
        return False
    for name in oa:
        if oa[name] != ob[name]:
            print(f"{name} differs")
            return False
    print(f"identical: {len(oa)} files (JSON and tables wall times aside, figures by SHA-256)")
    return True


def timed(command: list[str], env: dict) -> tuple[float, float]:
    """(wall s, CPU s = user + system of the command and its waited-for descendants)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(command, check=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", nargs="?", choices=("bench", "run", "same"), default="bench")
    p.add_argument("dirs", nargs="*", help="with 'same': two output directories")
    p.add_argument("--tree", default=str(HERE), help="with 'run': the source tree whose toolbox runs")
    p.add_argument("--out", default="/tmp/bench_demo", help="output directory ('run'), or their prefix ('bench')")
    p.add_argument("--baseline", help="with 'bench': the baseline source tree (B)")
    p.add_argument("--pairs", type=int, default=3)
    p.add_argument("--n", type=int, default=500, help="N per certificate (DEMO: 5000)")
    p.add_argument("--regimes", default="all")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    if args.mode == "run":
        run(args.tree, args.out, args.n, args.regimes, args.workers)
        return 0
    if args.mode == "same":
        return 0 if same(*args.dirs) else 1
    if not args.baseline:
        p.error("bench needs --baseline TREE")
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), MPLBACKEND="Agg")
    results: dict[str, dict[str, list[float]]] = {"A": {"wall": [], "cpu": []}, "B": {"wall": [], "cpu": []}}
    ratios = []
    for pair in range(args.pairs):
        for name, tree in (("A", str(HERE)), ("B", args.baseline)) if pair % 2 == 0 else \
                (("B", args.baseline), ("A", str(HERE))):
            out = f"{args.out}-{name}"
            shutil.rmtree(out, ignore_errors=True)  # a fresh run: no checkpoint of the previous one is read
            wall, cpu = timed([sys.executable, __file__, "run", "--tree", tree, "--out", out, "--n", str(args.n),
                               "--regimes", args.regimes, "--workers", str(args.workers)], env)
            results[name]["wall"].append(wall)
            results[name]["cpu"].append(cpu)
        ratios.append(results["A"]["cpu"][-1] / results["B"]["cpu"][-1])
        print(f"pair {pair}: CPU A {results['A']['cpu'][-1]:.1f} s, B {results['B']['cpu'][-1]:.1f} s, A/B "
              f"{ratios[-1]:.3f}; wall A {results['A']['wall'][-1]:.1f} s, B {results['B']['wall'][-1]:.1f} s",
              flush=True)
    med = {k: {m: statistics.median(v) for m, v in r.items()} for k, r in results.items()}
    print(f"median CPU A {med['A']['cpu']:.1f} s, B {med['B']['cpu']:.1f} s, A/B (pair by pair) "
          f"{statistics.median(ratios):.3f}; median wall A {med['A']['wall']:.1f} s, B {med['B']['wall']:.1f} s")
    return 0 if same(f"{args.out}-A", f"{args.out}-B") else 1


if __name__ == "__main__":
    sys.exit(main())
