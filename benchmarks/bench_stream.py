"""Streaming verifier: peak memory bounded by the shard size, time linear in N.

Run: ``python benchmarks/bench_stream.py`` (N = 10^5 and 10^6), ``--sizes 10000,100000`` for a quick run.

Each N runs in a fresh child process (so each peak RSS is its own), on the corridor scenario
(`toolbox.scenarios.corridor`, 4-D state, closed-form V and π^shield, horizon 20) with the switch filter and
DirectCP at δ = 0.1: cheap enough that N = 10^6 finishes in minutes on one core, while the verifier's
streaming code path is the one every scenario uses. Printed per N: wall time, CPU time (user + system of the
child, which is what to compare on a shared machine), rollouts per second, peak RSS; then the ratios of the
largest N to the smallest. Linear time means the time ratio ≈ the N ratio; bounded memory means the peak RSS
barely moves with N (the per-trial outcomes, 18 bytes a trial, are kept: 18 MB at 10^6; ``--counts-only``
keeps only the counts).
"""

import argparse
import json
import resource
import subprocess
import sys
import time


def child(n: int, shard_size: int, keep_trials: bool) -> None:
    import torch

    torch.set_num_threads(1)
    from toolbox import scenarios
    from toolbox.conformal import verify
    from toolbox.filters import make_filter

    sc = scenarios.get("corridor")
    flt = make_filter(sc, "switch", level=0.1)
    verify(sc, flt, method="directcp", n_samples=100, confidence=1e-6, seed=1, progress=False)  # warm-up (lowering)
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.perf_counter()
    certificate = verify(sc, flt, method="directcp", n_samples=n, confidence=1e-6, seed=0, shard_size=shard_size,
                         progress=False, keep_trials=keep_trials).certificate
    wall = time.perf_counter() - wall0
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (usage.ru_utime - usage0.ru_utime) + (usage.ru_stime - usage0.ru_stime)
    print(json.dumps({"n": n, "wall_s": wall, "cpu_s": cpu, "peak_rss_mib": usage.ru_maxrss / 1024,
                      "k": certificate.n_failures, "violation": certificate.violation}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100000,1000000", help="comma-separated N (default: 10^5, 10^6)")
    parser.add_argument("--shard-size", type=int, default=20000)
    parser.add_argument("--counts-only", action="store_true", help="keep_trials=False")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.shard_size, not args.counts_only)
        return
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"corridor, switch filter, DirectCP, δ = 0.1, T = 20, shard size {args.shard_size}, "
          f"keep_trials={not args.counts_only}, one torch thread, one process per N")
    rows = []
    for n in sizes:
        command = [sys.executable, __file__, "--child", str(n), "--shard-size", str(args.shard_size)]
        if args.counts_only:
            command.append("--counts-only")
        out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
        row = json.loads(out.strip().splitlines()[-1])
        rows.append(row)
        print(f"N = {n:>9,}: wall {row['wall_s']:8.1f} s, CPU {row['cpu_s']:8.1f} s, "
              f"{n / row['wall_s']:9.0f} rollouts/s (wall), peak RSS {row['peak_rss_mib']:7.0f} MiB, "
              f"k = {row['k']}, ε = {row['violation']:.5f}", flush=True)
    first, last = rows[0], rows[-1]
    print(f"ratios N {last['n'] / first['n']:.1f}×: wall {last['wall_s'] / first['wall_s']:.2f}×, "
          f"CPU {last['cpu_s'] / first['cpu_s']:.2f}×, peak RSS {last['peak_rss_mib'] / first['peak_rss_mib']:.2f}×")


if __name__ == "__main__":
    main()
