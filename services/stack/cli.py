"""The stack's commands: ``stagehil router``, ``stagehil status``, ``stagehil up`` and
``stagehil compose`` (argument parsing and calls only)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from stagehil.cli import _error

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def _stage_list(text: str) -> tuple[str, ...]:
    from stagehil.stack.topology import check_stages

    try:
        return check_stages([s.strip() for s in text.split(",") if s.strip()])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _cmd_router(args: argparse.Namespace) -> int:
    import zenoh
    from stagehil.cli import _stop_on_signals, _zenoh_message
    from stagehil.stack.router import serve

    try:
        serve(args.listen, args.connect, stop=_stop_on_signals())
    except ValueError as exc:
        return _error("router", exc, 2)
    except zenoh.ZError as exc:
        return _error("router", f"zenoh: {_zenoh_message(exc)}", 2)
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    """0 listed (and every ``--require`` token live), 1 a required token missing, 2 bad endpoint."""
    import zenoh
    from stagehil import bus
    from stagehil.cli import _zenoh_message
    from stagehil.stack.status import describe, live_services

    connect = args.connect or [DEFAULT_ROUTER]
    try:
        cfg = bus.zenoh_config(args.mode, (), tuple(connect))
        with zenoh.open(cfg) as session:
            live = live_services(session, timeout_s=args.timeout, with_status=not args.quiet)
    except (ValueError, zenoh.ZError) as exc:
        return _error("status", f"cannot reach {', '.join(connect)}: {_zenoh_message(exc)}", 2)
    if not args.quiet:
        if not live:
            print(f"nothing live on {', '.join(connect)}")
        for item in live:
            print(describe(item))
    tokens = {item.token for item in live}
    missing = [t for t in args.require if t not in tokens]
    if missing:
        return _error("status", f"not live: {', '.join(missing)}", 1)
    return 0


def _cmd_up(args: argparse.Namespace) -> int:
    """0 after SIGINT/SIGTERM, 1 a service did not start, 2 bad arguments."""
    from stagehil.cli import _stop_on_signals
    from stagehil.stack.supervisor import Stack

    stop = _stop_on_signals()
    stack = Stack(
        args.stages,
        args.data,
        api_port=args.port,
        router_port=args.router_port,
        with_viz=not args.no_viz,
        report=lambda line: print(f"stagehil up: {line}", flush=True),
    )
    print(
        f"stagehil up: starting {len(stack.children)} processes for stage(s) {', '.join(args.stages)}",
        flush=True,
    )
    try:
        stack.start()
    except RuntimeError as exc:
        return _error("up", exc, 1)
    for line in stack.summary():
        print(f"stagehil up: {line}", flush=True)
    print("stagehil up: ready (Ctrl-C stops everything)", flush=True)
    stop.wait()
    print("stagehil up: stopping", flush=True)
    stack.stop()
    print("stagehil up: stopped", flush=True)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """0 only if every stage's optimized filters were certified, installed and measured; 1 a step
    failed (the message says which); 2 bad arguments."""
    from stagehil.safefile import write_json_atomic
    from stagehil.stack import demo
    from stagehil.stack.supervisor import Stack, free_port

    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    stack = None
    url = args.api
    t0 = time.monotonic()
    try:
        if url is None:
            print(f"stagehil demo: starting an embedded stack in {out / 'stack'}", flush=True)
            stack = Stack(
                args.stages, out / "stack", api_port=free_port(), report=lambda m: print(f"stagehil up: {m}")
            )
            stack.start()
            url = stack.api_url
        print(f"stagehil demo: REST service {url}", flush=True)
        api = demo.Api(url, token=os.environ.get("STAGEHIL_API_TOKEN"))
        try:
            with demo.rich_steps() as step:
                results, runs = demo.run(api, args.stages, out, step, robust=args.robust)
        finally:
            api.close()
        summary = {}
        for result, group in zip(results, demo.design_groups(args.stages, args.robust), strict=True):
            for s in group:
                run = runs[s]
                print()
                rows = demo.table_rows(result, run)  # loads the three scans once for both
                print(demo.format_table(result, run, rows))
                for which in ("initial", "optimized"):
                    cert = result["stability"][which]
                    print(f"certificate ({which}): {cert['verdict']} - {cert['reason']}")
                paths = demo.write_report(result, run, out / s / "report")
                recording = stack.recordings()[s] if stack is not None else None
                print(f"report: {paths['md']} (and {paths['rrd']})")
                if recording is not None:
                    print(f"recording: {recording}")
                summary[s] = demo.summary(result, run, rows, paths, recording)
        write_json_atomic(out / "summary.json", summary)
    except (demo.DemoError, RuntimeError, ValueError, OSError) as exc:
        return _error("demo", exc, 1)
    finally:
        if stack is not None:
            stack.stop()
    print(f"\nstagehil demo: done in {time.monotonic() - t0:.0f} s; results in {out}")
    return 0


def _cmd_compose(args: argparse.Namespace) -> int:
    """Print ``compose.yaml`` for the stages, or check a file against it (0 same, 1 differs)."""
    try:
        import yaml
    except ImportError:
        return _error("compose", "needs PyYAML: pip install pyyaml", 2)
    from stagehil.stack.topology import compose_document

    doc = compose_document(args.stages)
    if args.check is None:
        text = yaml.safe_dump(doc, sort_keys=False, width=110, default_flow_style=None)
        sys.stdout.write(compose_header() + text)
        return 0
    try:
        have = yaml.safe_load(args.check.read_text())
    except (OSError, yaml.YAMLError) as exc:
        return _error("compose", f"{args.check}: {exc}", 2)
    if have != doc:
        return _error(
            "compose",
            f"{args.check} differs from the topology; regenerate: stagehil compose > {args.check}",
            1,
        )
    print(f"{args.check}: matches the topology")
    return 0


def compose_header() -> str:
    return (
        "# Generated by `stagehil compose --stages s1,s2` from stagehil/stack/topology.py: edit that, not\n"
        "# this file (a test checks they agree). `docker compose up --build`; REST on 127.0.0.1:8000.\n"
    )


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register router, status, up and compose on the top-level parser's sub-commands."""
    from stagehil.cli import _add_zenoh_arguments

    router = sub.add_parser("router", help="run a Zenoh router in this process (stands in for zenohd)")
    router.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447"
    )
    router.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="other routers")
    router.set_defaults(func=_cmd_router)

    status = sub.add_parser("status", help="list the live stages and measurement services")
    _add_zenoh_arguments(status, default_mode="client")
    status.add_argument(
        "--require", action="append", default=[], metavar="KIND/ID", help="e.g. stage/s1: exit 1 unless live"
    )
    status.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for replies")
    status.add_argument("--quiet", action="store_true", help="print nothing; only the exit code")
    status.set_defaults(func=_cmd_status)

    up = sub.add_parser("up", help="run the whole stack on this machine until SIGINT/SIGTERM")
    up.add_argument(
        "--stages", type=_stage_list, default=("s1",), help="comma-separated stage ids (default s1)"
    )
    up.add_argument(
        "--data", type=Path, default=Path("stagehil-data"), help="data directory (default ./stagehil-data)"
    )
    up.add_argument("--port", type=int, default=8000, help="REST port on 127.0.0.1 (default 8000)")
    up.add_argument(
        "--router-port", type=int, default=None, help="router port on 127.0.0.1 (default: a free one)"
    )
    up.add_argument("--no-viz", action="store_true", help="no live rerun recorders")
    up.set_defaults(func=_cmd_up)

    demo = sub.add_parser(
        "demo", help="the whole experiment over REST: measure, design, deploy, measure again"
    )
    demo.add_argument("--api", default=None, help="URL of a running REST service (default: start a stack)")
    demo.add_argument(
        "--stages", type=_stage_list, default=("s1",), help="comma-separated stage ids (default s1)"
    )
    demo.add_argument(
        "--robust", action="store_true", help="one design from every stage's FRD, on every stage"
    )
    demo.add_argument("--out", type=Path, default=Path("stagehil-demo"), help="results directory")
    demo.set_defaults(func=_cmd_demo)

    compose = sub.add_parser("compose", help="print compose.yaml for several hosts, or --check a file")
    compose.add_argument("--stages", type=_stage_list, default=("s1", "s2"), help="comma-separated stage ids")
    compose.add_argument(
        "--check", type=Path, default=None, help="compare this compose.yaml with the topology"
    )
    compose.set_defaults(func=_cmd_compose)
