"""Latency of the compiled switch decision (generated C, one state, one core) next to the Python one-state call.

Side by side in one run, state by state: for each of N P_0 states (with the task action), the C function
``toolbox_switch_decide`` through ctypes, then ``flt.filter(z, u)`` (the certified filter's one-state call,
the CasADi fast path), each the median of ``--repeats`` calls. Prints the medians over the states, overall
and by the decision's status, and their ratio; the ctypes call overhead alone (``toolbox_switch_identity``)
is printed too.

    OMP_NUM_THREADS=1 python benchmarks/bench_export.py [--scenario vehicle_pedestrian] [--n 200] [--repeats 5]

``--value-variants`` instead times V's MLP alone in generated C, one call, side by side: CasADi's dense loop
as generated and with the export's loop order (:data:`toolbox.deploy.codegen.MTIMES_PATCH`), each with
``-O3`` and with the export's flags; ``--sx`` adds the MLP expanded to SX (scalar code, minutes to compile).
"""

from __future__ import annotations

import argparse
import ctypes
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from timing import median_seconds

from toolbox import scenarios
from toolbox.deploy.codegen import DEFAULT_CFLAGS, MTIMES_PATCH, export_switch, load_compiled
from toolbox.filters import FilterStatus, make_filter


def value_variants(sc, repeats: int, with_sx: bool) -> None:
    """V's MLP in generated C: loop order × compiler flags (× MX / SX), one call each, medians side by side."""
    import casadi as ca

    from toolbox.networks import mlp_to_casadi

    mx = mlp_to_casadi(sc.value.body, name="value_mlp")
    functions = {"MX": mx}
    if with_sx:
        expanded = mx.expand()
        functions["SX"] = ca.Function("value_mlp", [expanded.sx_in(0)], expanded.call([expanded.sx_in(0)]))
    x = np.random.default_rng(0).uniform(-1, 1, mx.nnz_in(0))
    expected = float(mx(x))
    with tempfile.TemporaryDirectory() as scratch:
        for kind, function in functions.items():
            generator = ca.CodeGenerator(f"value_{kind}.c", {"casadi_int": "long long int"})
            generator.add(function)
            generator.generate(scratch + "/")
            source = Path(scratch, f"value_{kind}.c").read_text()
            for order, text in (("CasADi loop", source), ("export loop", source.replace(*MTIMES_PATCH))):
                if kind == "SX" and order == "export loop":
                    continue  # no dense product in scalar code
                for flags in (("-O3",), DEFAULT_CFLAGS):
                    c_file = Path(scratch, f"v_{kind}_{len(flags)}_{order[0]}.c")
                    c_file.write_text(text)
                    library = c_file.with_suffix(".so")
                    start = time.perf_counter()
                    subprocess.run(["cc", *flags, "-shared", "-fPIC", str(c_file), "-o", str(library), "-lm"],
                                   check=True)
                    compile_s = time.perf_counter() - start
                    lib = ctypes.CDLL(str(library))
                    call = getattr(lib, "value_mlp")
                    call.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
                    out = np.zeros(1)
                    arg = (ctypes.c_void_p * max(function.sz_arg(), 1))(x.ctypes.data)
                    res = (ctypes.c_void_p * max(function.sz_res(), 1))(out.ctypes.data)
                    iw = np.zeros(max(function.sz_iw(), 1), dtype=np.int64)
                    w = np.zeros(max(function.sz_w(), 1))
                    run = lambda: call(arg, res, iw.ctypes.data, w.ctypes.data, 0)  # noqa: E731
                    t = statistics.median(median_seconds(run, repeats) for _ in range(200))
                    print(f"V's MLP, {kind}, {order}, {' '.join(flags):<36} {t * 1e6:8.2f} µs  "
                          f"(compile {compile_s:5.1f} s, |Δ| vs CasADi {abs(out[0] - expected):.1e})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="vehicle_pedestrian")
    parser.add_argument("--level", type=float, default=0.1)
    parser.add_argument("--n", type=int, default=200, help="P_0 states (default 200)")
    parser.add_argument("--repeats", type=int, default=5, help="calls per state and path (median)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="export directory (default: a temporary one)")
    parser.add_argument("--value-variants", action="store_true", help="time V's MLP in C under code variants")
    parser.add_argument("--sx", action="store_true", help="with --value-variants: the SX variant too (slow build)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    sc = scenarios.get(args.scenario)
    if args.value_variants:
        value_variants(sc, args.repeats, args.sx)
        return 0
    flt = make_filter(sc, "switch", level=args.level)
    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or scratch
        start = time.perf_counter()
        export_switch(flt, out)
        exported = time.perf_counter() - start
        start = time.perf_counter()
        compiled = load_compiled(out)
        built = time.perf_counter() - start
        print(f"export {exported:.1f} s, compile {built:.1f} s ({compiled.path.name})")

        states = sc.sample_initial_states(args.n, args.seed).states
        task_actions = sc.task_policy(states)
        decide, pointers, (z_buffer, u_buffer, _, status_buffer, _) = compiled.raw_decide
        identity = compiled.identity_call
        rows: list[tuple[int, float, float]] = []
        overhead = []
        with torch.no_grad():
            flt.filter(states[0], task_actions[0])  # builds the one-state evaluator
            for z, u in zip(states, task_actions):
                z_buffer[:] = z.to(torch.float64).numpy()
                u_buffer[:] = u.to(torch.float64).numpy()
                t_c = median_seconds(lambda: decide(*pointers), args.repeats)
                status = int(status_buffer[0])
                t_py = median_seconds(lambda: flt.filter(z, u), args.repeats)
                overhead.append(median_seconds(identity, args.repeats))
                rows.append((status, t_c, t_py))

    def report(label: str, selected: list[tuple[int, float, float]]) -> None:
        if not selected:
            return
        c = statistics.median(r[1] for r in selected) * 1e6
        py = statistics.median(r[2] for r in selected) * 1e6
        print(f"{label:<22} n={len(selected):>5}  compiled C {c:9.1f} µs   Python flt.filter {py:9.1f} µs   "
              f"ratio {py / c:6.2f}×")

    print(f"{args.scenario}, δ = {args.level}, {len(rows)} P_0 states with the task action, median of "
          f"{args.repeats} calls each, one thread")
    report("all", rows)
    for status in sorted({r[0] for r in rows}):
        report(FilterStatus(status).name.lower(), [r for r in rows if r[0] == status])
    print(f"ctypes call overhead (toolbox_switch_identity): {statistics.median(overhead) * 1e6:.2f} µs")
    print(f"compiled C per-state p90: {np.percentile([r[1] for r in rows], 90) * 1e6:.1f} µs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
