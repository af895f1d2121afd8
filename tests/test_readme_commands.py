"""Every ``stagehil`` command the README documents parses with the real command line (flags and
all); the documented sessions themselves run in test_demo.py (``stagehil demo``, ``up``, the
robust two-stage demo), test_stage_example.py (the typical session) and test_cli.py (the
offline example)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from stagehil.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"


def _documented_commands() -> list[list[str]]:
    """``stagehil ...`` invocations in the README's ``sh`` blocks (split on ``&&``, ``|``, ``;``,
    ``&``, ``>``; comments dropped)."""
    text = README.read_text()
    commands = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            for part in re.split(r"&&|\|\||;|\|", line):
                part = part.strip().rstrip("&").strip()
                part = re.split(r"\s>\s?", part)[0]
                if part.startswith("stagehil ") and " [" not in part:  # a usage synopsis is not a command
                    commands.append(shlex.split(part)[1:])
    return commands


def test_the_readme_documents_the_main_commands():
    names = {c[0] for c in _documented_commands()}
    assert {"demo", "design", "example", "up", "status", "stage", "measure"} <= names, names


@pytest.mark.parametrize("argv", _documented_commands(), ids=lambda a: " ".join(a)[:60])
def test_every_documented_command_parses(argv):
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse refused it: the README is wrong
        raise AssertionError(f"README command does not parse: stagehil {' '.join(argv)}") from exc
    assert callable(args.func)
