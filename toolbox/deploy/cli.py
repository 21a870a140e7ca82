"""``toolbox export``: the certified switch filter as generated C code with its certificate's identity.

    toolbox export --scenario S --filter switch --level 0.1 --out DIR [--certificate cert.json] [--compile]
"""

from __future__ import annotations

import argparse
import math

from toolbox.scenario_options import add_scenario_arguments

__all__ = ["add_export_parser", "run_export"]


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def add_export_parser(subparsers: "argparse._SubParsersAction") -> argparse.ArgumentParser:
    """Add the ``export`` command to the toolbox's subparsers (``toolbox.cli.build_parser``)."""
    p = subparsers.add_parser("export", help="the certified switch filter as generated C code (CasADi) with a "
                              "header naming its certificate")
    add_scenario_arguments(p)  # --scenario (a name or package.module:attribute) and --bundle DIR
    p.add_argument("--filter", choices=("switch",), default="switch",
                   help="the filter to export (the switch filter with its fallback)")
    p.add_argument("--level", type=_finite_float, default=None,
                   help="δ (default: the certificate's level, else 0.1)")
    p.add_argument("--fallback", choices=("exact", "network"), default="exact",
                   help="π^shield: the exact max–min (default) or the fallback network alone")
    p.add_argument("--out", required=True, help="directory for the C sources, the header and identity.json")
    p.add_argument("--certificate", metavar="FILE", default=None,
                   help="the certificate JSON (toolbox verify --json) the code deploys under; its identity "
                        "goes into the header")
    p.add_argument("--compile", action="store_true", help="also compile and load the library once (cc)")
    p.set_defaults(run=run_export)
    return p


def run_export(args: argparse.Namespace) -> int:
    """Export (and optionally compile) the filter; prints the files and the identity. Returns 0."""
    from pathlib import Path

    from toolbox.deploy.codegen import export_switch, load_compiled
    from toolbox.filters import make_filter
    from toolbox.networks.resolve import scenario_from_arguments

    certificate = None
    if args.certificate is not None:
        from toolbox.conformal.certificate import Certificate

        certificate = Certificate.from_json(Path(args.certificate))
    level = args.level if args.level is not None else (certificate.level if certificate is not None else 0.1)
    scenario = scenario_from_arguments(args)
    safety_filter = make_filter(scenario, args.filter, level=level, fallback=args.fallback)
    identity = export_switch(safety_filter, args.out, certificate=certificate)
    for path in sorted(Path(args.out).iterdir()):
        print(path)
    print(f"identity: {identity.to_json()}")
    if args.compile:
        compiled = load_compiled(args.out, certificate=certificate)
        print(f"compiled: {compiled.path}")
    return 0
