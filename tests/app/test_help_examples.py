"""Every command's `--help` ends with examples, and every example is a command that
parses (so one that stops being valid fails here, not in a user's terminal)."""

from __future__ import annotations

import argparse
import shlex

import pytest

from bridge.app.cli import build_parser, parse_args
from bridge.app.cli.examples import EXAMPLES


def leaves(p: argparse.ArgumentParser, name: str = ""):
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield name, p
        return
    for n, sp in subs[0].choices.items():
        yield from leaves(sp, f"{name} {n}".strip())


COMMANDS = dict(leaves(build_parser()))


def test_every_command_has_examples_and_no_example_is_of_no_command():
    assert set(EXAMPLES) == set(COMMANDS)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_ends_with_examples_that_parse(command):
    text = COMMANDS[command].format_help().rstrip()
    block = text.rpartition("examples:\n")[2].splitlines()
    assert block and all(line.startswith(f"  ammt {command}") for line in block), text
    for line, (example, _) in zip(block, EXAMPLES[command], strict=True):
        assert example in line
        args = parse_args(shlex.split(example)[1:])  # SystemExit on an invalid one
        assert args.command == command.split()[0] and callable(args.func)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_option_says_what_it_is(command):
    for a in COMMANDS[command]._actions:
        assert a.help, f"ammt {command} {a.option_strings or a.dest}: no help text"
