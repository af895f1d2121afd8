"""The ``stagehil`` command line: argument parsing only; each command calls into the library."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _cmd_fmu_build(args: argparse.Namespace) -> int:
    from stagehil.safefile import InputLimitError, unwritable_reason
    from stagehil.stage.fmu_build import FmuBuildError, build_fmu, fmu_copy_path

    if args.out is not None:  # checked before compiling
        target = fmu_copy_path(args.out)
        problem = unwritable_reason(target) if target.parent.is_dir() else None
        if problem:
            return _error("fmu build", problem, 2)
    try:
        path = build_fmu(out=args.out, params=args.params)
    except OSError as exc:  # a missing/unreadable --params or an unwritable --out or cache
        return _error("fmu build", f"{exc.filename or ''}: {exc.strerror or exc}", 2)
    except InputLimitError as exc:  # --params too large, too deep, not a regular file: names it
        return _error("fmu build", exc, 2)
    except (ValueError, FmuBuildError) as exc:  # bad parameter (named), TOML syntax, no or failing gcc
        where = f"{args.params}: " if args.params is not None and isinstance(exc, ValueError) else ""
        return _error("fmu build", f"{where}{exc}", 2)
    print(path)
    return 0


def _cmd_example(args: argparse.Namespace) -> int:
    """``stagehil example``: 0 written, 2 an unusable --out (checked first), 1 a failed write."""
    from stagehil.examples import write_example
    from stagehil.safefile import unwritable_reason

    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _error("example", f"--out {args.out}: {exc.strerror or exc}", 2)
    for name in ("frd.npz", "spectra.npz", "design.toml"):
        if (problem := unwritable_reason(args.out / name)) is not None:
            return _error("example", problem, 2)
    try:
        paths = write_example(args.out, seed=args.seed)
    except OSError as exc:
        return _error("example", f"--out {args.out}: could not write ({exc})", 1)
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0


def _cmd_design(args: argparse.Namespace) -> int:
    from stagehil.design.cli import run_design

    return run_design(
        frd_paths=args.frd,
        spectra_path=args.spectra,
        config_path=args.config,
        out=args.out,
        quiet=args.quiet,
        report_dir=args.report,
    )


def _cmd_filters_export(args: argparse.Namespace) -> int:
    from stagehil.design.cli import run_export

    return run_export(
        args.design, args.which, args.rate, args.json, args.header, (args.band[0], args.band[1])
    )


def _stop_on_signals():
    """Logging to stderr and a ``threading.Event`` set by SIGINT/SIGTERM, for the long-running services."""
    import logging
    import signal
    import threading

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _error(command: str, message: object, code: int) -> int:
    """Print ``stagehil <command>: error: <message>`` to stderr; returns the exit code."""
    print(f"stagehil {command}: error: {message}", file=sys.stderr)
    return code


def _zenoh_message(exc: BaseException) -> str:
    """A zenoh error without the Rust source locations it carries."""
    import re

    text = str(exc)
    inner = re.search(r'msg: "(.*?)(?: at \S+\.rs:\d+\.?)?"', text)
    if inner:
        text = inner.group(1)
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).strip()


def _check_endpoint(option: str, endpoint: str) -> None:
    """Refuse (ValueError) an IP endpoint zenoh would accept and then retry for seconds: a literal
    address that is not an IPv4/IPv6 address (``tcp/999.1.1.1:7447``). Host names, ports (zenoh
    refuses bad ones at once) and other protocols are left to zenoh."""
    import ipaddress
    import re

    m = re.fullmatch(r"(tcp|udp|tls|quic)/(.*):([^:\]]*)", endpoint.split("#", 1)[0])
    if not m:
        return
    host, where = m.group(2), f"{option} {endpoint}"
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif not re.fullmatch(r"[0-9.]+", host):
        return  # a host name (or IPv6 without brackets: zenoh decides)
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"{where}: {host!r} is not a valid IP address") from None


def _zenoh_config(command: str, args: argparse.Namespace):
    """``(config, None)`` from the session arguments, or ``(None, exit code 2)`` with the message
    printed: bad endpoints are refused before anything long (an FMU build, a measurement) starts."""
    import zenoh
    from stagehil import bus

    try:
        for option, endpoints in (("--listen", args.listen), ("--connect", args.connect)):
            for endpoint in endpoints:
                _check_endpoint(option, endpoint)
        return bus.zenoh_config(args.mode, tuple(args.listen), tuple(args.connect)), None
    except (ValueError, zenoh.ZError) as exc:
        return None, _error(command, f"bad zenoh endpoint or mode: {_zenoh_message(exc)}", 2)


def _bad_stage_id(command: str, stage_id: str) -> int | None:
    """Exit code 2 (with the message printed) if ``stage_id`` cannot be used in key expressions."""
    from stagehil import bus

    try:
        bus.stage_key(stage_id)
    except ValueError as exc:
        return _error(command, exc, 2)
    return None


def _cmd_stage_run(args: argparse.Namespace) -> int:
    """``stagehil stage run``: 0 after SIGINT/SIGTERM, 2 bad input (id, endpoint, parameters) or the
    id is alive on the bus already, 1 failed."""
    import zenoh
    from stagehil import bus
    from stagehil.stage.service import MAX_QUEUED, MAX_QUEUED_S, serve

    cmd = "stage run"
    if (code := _bad_stage_id(cmd, args.id)) is not None:
        return code
    if not (args.rate > 0 and args.batch_ms > 0):
        return _error(cmd, f"--rate ({args.rate} Hz) and --batch-ms ({args.batch_ms}) must be > 0", 2)
    max_queued = MAX_QUEUED if args.max_queued is None else args.max_queued
    max_queued_s = MAX_QUEUED_S if args.max_queued_s is None else args.max_queued_s
    if max_queued < 1:
        return _error(cmd, f"--max-queued ({max_queued}) must be >= 1", 2)
    if not (max_queued_s > 0 and max_queued_s != float("inf")):  # (also refuses nan)
        return _error(cmd, f"--max-queued-s ({max_queued_s}) must be a finite number of seconds > 0", 2)
    _, code = _zenoh_config(cmd, args)
    if code is not None:
        return code
    try:
        serve(
            args.id,
            rate_hz=args.rate,
            paced=args.paced,
            mode=args.mode,
            listen=tuple(args.listen),
            connect=tuple(args.connect),
            seed=args.seed,
            noise=not args.no_noise,
            disturbances=not args.no_disturbances,
            batch_s=args.batch_ms / 1000.0,
            max_queued=max_queued,
            max_queued_s=max_queued_s,
            stop=_stop_on_signals(),
        )
    except zenoh.ZError as exc:  # e.g. the listen port is taken
        return _error(cmd, f"zenoh: {_zenoh_message(exc)}", 2)
    except (ValueError, bus.DuplicateIdError) as exc:
        return _error(cmd, exc, 2)
    except OSError as exc:
        return _error(cmd, exc, 1)
    return 0


def _cmd_measure(args: argparse.Namespace) -> int:
    """``stagehil measure frd|spectra``: 0 written, 1 measurement failed (the stage refused, lost
    data, the estimation failed, the output could not be written), 2 bad input (stage id, endpoint,
    --filter, --out), checked before measuring."""
    import contextlib
    import json

    import zenoh
    from stagehil import bus
    from stagehil.dataset import dataset_exists, dataset_name_reason, sidecar_path
    from stagehil.measure.campaign import DatasetWriteError, measure_dataset
    from stagehil.measure.client import StageClient, StageError
    from stagehil.measure.service import check_design
    from stagehil.safefile import InputLimitError, load_json_file, same_file_reason, unwritable_reason

    cmd = f"measure {args.measure_command}"
    if (code := _bad_stage_id(cmd, args.stage)) is not None:
        return code
    out = args.out
    if out.suffix != ".npz":
        return _error(cmd, f"--out {out}: a dataset is written as .npz (its .json sidecar beside it)", 2)
    if (reason := dataset_name_reason(out.stem)) is not None:
        return _error(cmd, f"--out {out}: {reason}", 2)
    inputs = [("--filter", args.filter)] if getattr(args, "filter", None) is not None else []
    for target in (out, sidecar_path(out)):
        problem = unwritable_reason(target) or same_file_reason(target, inputs)
        if problem:
            return _error(cmd, problem, 2)
    if dataset_exists(out.parent, out.stem) and not args.force:
        return _error(
            cmd,
            f"--out {out}: the dataset exists ({out.name} or {sidecar_path(out).name}); not "
            f"overwritten without --force",
            2,
        )
    design = None
    if getattr(args, "filter", None) is not None:
        try:
            design = check_design(load_json_file(args.filter), None if args.force_design else args.stage)
        except OSError as exc:
            return _error(cmd, f"--filter {args.filter}: {exc.strerror or exc}", 2)
        except json.JSONDecodeError as exc:
            return _error(cmd, f"--filter {args.filter}: not JSON ({exc})", 2)
        except InputLimitError as exc:
            return _error(cmd, f"--filter {exc}", 2)
        except ValueError as exc:
            return _error(cmd, f"--filter {args.filter}: {exc}", 2)
        if args.force_design:  # install it even if it was made for another stage or axis set
            design = {**design, "force": True}
    config, code = _zenoh_config(cmd, args)
    if code is not None:
        return code
    opened = contextlib.ExitStack()
    try:
        session = opened.enter_context(bus.open_session(config))
    except zenoh.ZError as exc:
        return _error(cmd, f"zenoh: {_zenoh_message(exc)}", 2)
    with opened:
        unreachable = bus.unreachable_endpoints(session, args.connect)
        if unreachable and len(unreachable) == len(args.connect) and not args.listen:
            reasons = "; ".join(f"{e}: {r}" for e, r in unreachable.items())
            return _error(cmd, f"cannot reach the connect endpoint(s) ({reasons})", 1)
        for endpoint, reason in unreachable.items():
            print(f"stagehil {cmd}: warning: cannot reach {endpoint}: {reason}", file=sys.stderr)
        client = StageClient(session, args.stage)
        try:
            client.wait_alive(args.wait)
            path, result = measure_dataset(
                client, args.measure_command, out.parent, out.stem, design, args.timeout
            )
        except StageError as exc:
            return _error(cmd, exc, 1)
        except ValueError as exc:  # the estimation refused the data (ill-conditioned, a gap, ...)
            return _error(cmd, f"the measured data could not be evaluated: {exc}", 1)
        except DatasetWriteError as exc:
            return _error(cmd, f"--out {out}: could not write the dataset: {exc.__cause__}", 1)
        except zenoh.ZError as exc:
            return _error(cmd, f"zenoh: {_zenoh_message(exc)}", 1)
        finally:
            client.close()
    print(f"{args.measure_command}: {result.stage_s:.1f} s stage time, {result.wall_s:.1f} s wall -> {path}")
    if getattr(result, "comparison", None) is not None:
        from stagehil.measure.comparison import describe

        print(describe(result.comparison))
    return 0


def _cmd_measure_serve(args: argparse.Namespace) -> int:
    """``stagehil measure serve``: 0 after SIGINT/SIGTERM, 2 bad input (stage id, --data, endpoint)
    or a measurement service of this stage is alive on the bus already."""
    import zenoh
    from stagehil import bus
    from stagehil.datafile import unwritable_reason
    from stagehil.measure.service import MAX_QUEUED, serve

    cmd = "measure serve"
    if (code := _bad_stage_id(cmd, args.stage)) is not None:
        return code
    max_queued = MAX_QUEUED if args.max_queued is None else args.max_queued
    if max_queued < 1:
        return _error(cmd, f"--max-queued ({max_queued}) must be >= 1", 2)
    try:
        args.data.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _error(cmd, f"--data {args.data}: {exc.strerror or exc}", 2)
    problem = unwritable_reason(args.data / "dataset.npz")
    if problem:
        return _error(cmd, f"--data {args.data}: {problem}", 2)
    _, code = _zenoh_config(cmd, args)
    if code is not None:
        return code
    try:
        serve(
            args.stage,
            args.data,
            mode=args.mode,
            listen=tuple(args.listen),
            connect=tuple(args.connect),
            stop=_stop_on_signals(),
            max_queued=max_queued,
        )
    except zenoh.ZError as exc:
        return _error(cmd, f"zenoh: {_zenoh_message(exc)}", 2)
    except (ValueError, OSError, bus.DuplicateIdError) as exc:
        return _error(cmd, exc, 2)
    return 0


def _cmd_api_serve(args: argparse.Namespace) -> int:
    """``stagehil api serve``: the REST design service (uvicorn) until SIGINT/SIGTERM; 2 bad settings."""
    from stagehil.api.settings import SettingsError, load_settings

    cmd = "api serve"
    overrides = {
        "host": args.host,
        "port": args.port,
        "data_dir": args.data,
        "connect": tuple(args.connect),
        "listen": tuple(args.listen),
        "zenoh_mode": args.mode,
        "workers": args.workers,
    }
    try:
        settings = load_settings(overrides)
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    except SettingsError as exc:
        return _error(cmd, exc, 2)
    except OSError as exc:
        return _error(cmd, f"--data {args.data}: {exc.strerror or exc}", 2)
    from stagehil.api.app import serve

    serve(settings)
    return 0


def _add_zenoh_arguments(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    parser.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=default_mode,
        help="zenoh session mode (behind a router use client)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (repeatable)",
    )


# --- rerun recordings and the experiment report (stagehil.viz) -----------------------------------


def _cmd_report(args: argparse.Namespace) -> int:
    from stagehil.viz.cli import run_report

    return run_report(args.design, args.out, args.frd, args.spectra, args.after, args.config, args.stage_rate)


def _cmd_viz_record(args: argparse.Namespace) -> int:
    """``stagehil viz record``: 0 when stopped, 2 bad input (id, endpoint, --out), 1 failure."""
    from stagehil.viz.cli import run_record

    cmd = "viz record"
    if (code := _bad_stage_id(cmd, args.stage)) is not None:
        return code
    config, code = _zenoh_config(cmd, args)
    if code is not None:
        return code
    port = args.serve_port if args.serve else None
    return run_record(args.stage, args.out, config, port, args.experiments, _stop_on_signals())


def _add_viz_commands(sub) -> None:
    """``stagehil report`` and ``stagehil viz record``."""
    report = sub.add_parser("report", help="a design's report: report.rrd, report.md and PNG figures")
    report.add_argument("--design", type=Path, required=True, help="result.json of stagehil design")
    report.add_argument("--frd", type=Path, default=None, help="the FRD the design was made from")
    report.add_argument("--spectra", type=Path, default=None, help="error spectra without filters (E0)")
    report.add_argument("--after", type=Path, default=None, help="error spectra measured with the filters")
    report.add_argument("--config", type=Path, default=None, help="design.toml (v_s, v_u, scaling)")
    report.add_argument("--stage-rate", type=float, default=None, metavar="HZ",
                        help="overlay the exact G of the simulated stage at this loop rate")
    report.add_argument("--out", type=Path, required=True, help="directory to write into")
    report.set_defaults(func=_cmd_report)

    viz = sub.add_parser("viz", help="rerun recordings")
    viz_sub = viz.add_subparsers(dest="viz_command", required=True)
    rec = viz_sub.add_parser("record", help="record a stage's signals and experiments live into an .rrd")
    rec.add_argument("--stage", required=True, help="stage id")
    rec.add_argument("--out", type=Path, required=True, help="the .rrd file to write")
    rec.add_argument("--serve", action="store_true",
                     help="also stream to a rerun gRPC server on 127.0.0.1 (viewers: rerun --connect URL)")
    rec.add_argument("--serve-port", type=int, default=9876, help="port of that server (default 9876)")
    rec.add_argument("--experiments", type=int, default=None, metavar="N",
                     help="stop after N end-of-experiment records (default: run until SIGINT/SIGTERM)")
    _add_zenoh_arguments(rec)
    rec.set_defaults(func=_cmd_viz_record)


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
    design.add_argument("--report", type=Path, default=None, metavar="DIR",
                        help="also write the report (report.rrd, report.md, figures) into DIR")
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

    stage = sub.add_parser("stage", help="the simulated stage service")
    stage_sub = stage.add_subparsers(dest="stage_command", required=True)
    run = stage_sub.add_parser(
        "run", help="run a stage (FMU + controllers) behind Zenoh until SIGINT/SIGTERM"
    )
    run.add_argument("--id", required=True, help="stage id (key expressions stagehil/stage/<id>/...)")
    run.add_argument("--paced", action="store_true", help="pace to the wall clock (default: free-running)")
    run.add_argument("--rate", type=float, default=5000.0, help="loop rate in Hz (default 5000)")
    run.add_argument("--seed", type=int, default=0, help="seed of the FMU's noise and disturbance phases")
    run.add_argument("--no-noise", action="store_true", help="switch the sensor noise off")
    run.add_argument("--no-disturbances", action="store_true", help="switch the generated disturbances off")
    run.add_argument("--batch-ms", type=float, default=10.0, help="stage time per published batch (ms)")
    run.add_argument("--max-queued", type=int, default=None, metavar="N",
                     help="most experiments waiting behind the running one (default 16)")
    run.add_argument("--max-queued-s", type=float, default=None, metavar="S",
                     help="most stage time (s) of the experiments queued and running (default 1800)")
    _add_zenoh_arguments(run)
    run.set_defaults(func=_cmd_stage_run)

    measure = sub.add_parser("measure", help="measure FRD and error spectra on a running stage")
    measure_sub = measure.add_subparsers(dest="measure_command", required=True)
    m_frd = measure_sub.add_parser("frd", help="orthogonal multisine experiments -> FRD file")
    m_spec = measure_sub.add_parser("spectra", help="an 8-region scan -> error spectra file")
    m_spec.add_argument(
        "--filter", type=Path, default=None, help="design result.json to install for the scan"
    )
    m_spec.add_argument(
        "--force-design",
        action="store_true",
        help="install --filter even if it was designed for another stage or axis set",
    )
    for p in (m_frd, m_spec):
        p.add_argument("--stage", required=True, help="stage id")
        p.add_argument(
            "--out", type=Path, required=True, help="dataset .npz (a .json sidecar is written beside it)"
        )
        p.add_argument("--force", action="store_true", help="overwrite an existing dataset of that name")
        p.add_argument("--timeout", type=float, default=900.0, help="seconds to wait for one experiment")
        p.add_argument("--wait", type=float, default=15.0, help="seconds to wait for the stage to appear")
        _add_zenoh_arguments(p)
        p.set_defaults(func=_cmd_measure)
    m_serve = measure_sub.add_parser("serve", help="run the measurement service until SIGINT/SIGTERM")
    m_serve.add_argument("--stage", required=True, help="stage id")
    m_serve.add_argument("--data", type=Path, required=True, help="data directory for the datasets")
    m_serve.add_argument("--max-queued", type=int, default=None, metavar="N",
                         help="most jobs waiting behind the running one (default 16)")
    _add_zenoh_arguments(m_serve)
    m_serve.set_defaults(func=_cmd_measure_serve)

    api = sub.add_parser("api", help="the REST design service")
    api_sub = api.add_subparsers(dest="api_command", required=True)
    a_serve = api_sub.add_parser("serve", help="serve the REST API (uvicorn) until SIGINT/SIGTERM")
    a_serve.add_argument("--host", default=None, help="address to bind (default 127.0.0.1: loopback only)")
    a_serve.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    a_serve.add_argument("--data", type=Path, default=None, help="data directory (catalog and datasets)")
    a_serve.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh session mode (default peer; behind a router: client)",
    )
    for flag, what in (("--connect", "connect to"), ("--listen", "listen on")):
        a_serve.add_argument(
            flag,
            action="append",
            default=[],
            metavar="ENDPOINT",
            help=f"zenoh endpoint to {what} (repeatable)",
        )
    a_serve.add_argument("--workers", type=int, default=None, help="design worker processes (default 2)")
    a_serve.set_defaults(func=_cmd_api_serve)

    fmu = sub.add_parser("fmu", help="the stage plant FMU")
    fmu_sub = fmu.add_subparsers(dest="fmu_command", required=True)
    fmu_build = fmu_sub.add_parser("build", help="generate, compile and zip the stage FMU")
    fmu_build.add_argument("--out", type=Path, default=None, help="where to write the .fmu (default: cache)")
    fmu_build.add_argument(
        "--params", type=Path, default=None, help="stage.toml (default: stage_fmu/stage.toml)"
    )
    fmu_build.set_defaults(func=_cmd_fmu_build)
    _add_viz_commands(sub)

    from stagehil.stack.cli import add_commands as add_stack_commands

    add_stack_commands(sub)  # router, status, up, compose
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stagehil`` console script."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
