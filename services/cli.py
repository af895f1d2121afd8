"""The ``stagehil`` command line: argument parsing only; each command calls into the library."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _cmd_fmu_build(args: argparse.Namespace) -> int:
    from services.stage.fmu_build import build_fmu

    path = build_fmu(out=args.out, params=args.params)
    print(path)
    return 0


def _cmd_example(args: argparse.Namespace) -> int:
    from services.examples import write_example

    for kind, path in write_example(args.out, seed=args.seed).items():
        print(f"{kind}: {path}")
    return 0


def _cmd_design(args: argparse.Namespace) -> int:
    from services.design.cli import run_design

    return run_design(
        frd_paths=args.frd, spectra_path=args.spectra, config_path=args.config, out=args.out, quiet=args.quiet
    )


def _cmd_filters_export(args: argparse.Namespace) -> int:
    from services.design.cli import run_export

    return run_export(
        args.design, args.which, args.rate, args.json, args.header, (args.band[0], args.band[1])
    )


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every sub-command registered."""
    parser = argparse.ArgumentParser(prog="stagehil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    design = sub.add_parser("design", help="design resonant filters from FRD and error spectra")
    design.add_argument(
        "--frd",
        type=Path,
        action="append",
        required=True,
        help="FRD file (.npz/.mat/.csv); repeat for a robust design over plant variations",
    )
    design.add_argument("--spectra", type=Path, required=True, help="error spectra file (.npz/.mat/.csv)")
    design.add_argument("--config", type=Path, required=True, help="design.toml")
    design.add_argument("--out", type=Path, required=True, help="result.json to write")
    design.add_argument("--quiet", action="store_true", help="no progress lines")
    design.set_defaults(func=_cmd_design)

    filters = sub.add_parser("filters", help="resonant filter banks")
    filters_sub = filters.add_subparsers(dest="filters_command", required=True)
    export = filters_sub.add_parser("export", help="discretize a designed bank for a DSP (JSON and C header)")
    export.add_argument("--design", type=Path, required=True, help="result.json of stagehil design")
    export.add_argument("--which", choices=("initial", "optimized"), default="optimized")
    export.add_argument("--rate", type=float, required=True, help="sample rate in Hz")
    export.add_argument("--json", type=Path, default=None, help="write the coefficients as JSON")
    export.add_argument("--header", type=Path, default=None, help="write a C99 header")
    export.add_argument(
        "--band",
        type=float,
        nargs=2,
        default=(1.0, 20.0),
        metavar=("LOW", "HIGH"),
        help="band (Hz) on which the discrete/continuous deviation is reported",
    )
    export.set_defaults(func=_cmd_filters_export)

    example = sub.add_parser("example", help="write the synthetic 2-DOF example data and design.toml")
    example.add_argument("--out", type=Path, required=True, help="directory to write into")
    example.add_argument("--seed", type=int, default=0)
    example.set_defaults(func=_cmd_example)

    fmu = sub.add_parser("fmu", help="the stage plant FMU")
    fmu_sub = fmu.add_subparsers(dest="fmu_command", required=True)
    fmu_build = fmu_sub.add_parser("build", help="generate, compile and zip the stage FMU")
    fmu_build.add_argument("--out", type=Path, default=None, help="where to write the .fmu (default: cache)")
    fmu_build.add_argument(
        "--params", type=Path, default=None, help="stage.toml (default: stage_fmu/stage.toml)"
    )
    fmu_build.set_defaults(func=_cmd_fmu_build)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stagehil`` console script."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
