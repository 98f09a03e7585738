"""Every command's `--help` ends with examples, and every example is a command that
parses (so one that stops being valid fails here, not in a user's terminal)."""

from __future__ import annotations

import argparse
import re
import shlex

import pytest

from bridge.app.cli import build_parser, parse_args
from bridge.app.cli.common import MODES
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


UNIT = re.compile(
    r"\b(ms|s|Hz|N|mm|m|MiB|kbps|us|seconds|ratio|index|processes|subjects|per)\b|%|µs|>= 0"
    r"|no unit"
)
"""A unit, or a word that says the number is a count or has none."""


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_value_option_states_its_default_and_numbers_their_unit(command):
    for a in COMMANDS[command]._actions:
        if not a.option_strings or a.nargs == 0 or isinstance(a, argparse._HelpAction):
            continue
        name = f"ammt {command} {a.option_strings[-1]}"
        if not a.required:
            assert "default" in a.help.lower(), f"{name}: no default in {a.help!r}"
        if getattr(a.type, "__name__", "") in ("finite_float", "integer"):
            assert UNIT.search(a.help), f"{name}: no unit in {a.help!r}"


def test_one_mode_option_with_one_set_of_choices():
    modes = {
        command: tuple(a.choices)
        for command, p in COMMANDS.items()
        for a in p._actions
        if "--mode" in a.option_strings
    }
    assert len(modes) >= 6, modes  # the services and the tools
    assert set(modes.values()) == {MODES}, modes
