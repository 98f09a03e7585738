"""The examples each command's `--help` ends with, in one table: a test parses every one
of them, so an example that stops being a valid command fails the suite."""

from __future__ import annotations

import argparse

EXAMPLES: dict[str, tuple[tuple[str, str], ...]] = {
    "sim": (
        ("ammt sim --scheme mmt --delay-ms 100 --seed 3", "one run, figure and log in runs/"),
        ("ammt sim -c configs/sim.toml --json", "a TOML config; the summary as JSON"),
    ),
    "experiment contact": (
        ("ammt experiment contact -o runs/contact", "Sec. V: 4 schemes x 0/50/250 ms"),
        ("ammt experiment contact --sweep mmt_rls_lambda=0.1,0.99", "a sensitivity table"),
    ),
    "experiment force-task": (
        ("ammt experiment force-task -o runs/force-task", "Sec. VI-A: Tables 1-4, Fig. 16"),
    ),
    "experiment jnd": (("ammt experiment jnd -o runs/jnd", "Sec. VI-B: Tables 5-6, Figs. 18-19"),),
    "master": (
        ("ammt master -c configs/master.toml --connect tcp/127.0.0.1:7447", "the simulated handle"),
        ("ammt master --connect tcp/127.0.0.1:7447 --key pair.key", "a keyed pair"),
    ),
    "slave": (
        ("ammt slave -c configs/slave.toml --listen tcp/127.0.0.1:7447", "the simulated robot"),
        ("ammt slave --listen tcp/127.0.0.1:7447 --key pair.key", "a keyed pair"),
    ),
    "status": (
        ("ammt status all --pair demo", "both roles of the pair demo"),
        ("ammt status master --pair demo --key pair.key", "a keyed pair"),
    ),
    "link": (
        ("ammt link master delay_ms=100 jitter_ms=5 --pair demo", "the master's egress"),
        ("ammt link all --pair demo --key pair.key", "print both sides' settings"),
    ),
    "key": (("ammt key -o pair.key", "give both services the same file"),),
    "router": (("ammt router -c configs/router.toml --listen tcp/127.0.0.1:7447", "a router"),),
    "log info": (("ammt log info master.mcap", "channels, counts, rates"),),
    "log recover": (("ammt log recover cut-off.mcap -o fixed.mcap", "after a crash"),),
    "log export": (("ammt log export master.mcap -o fox.mcap", "JSON channels Foxglove plots"),),
    "record": (
        ("ammt record --pair demo -o bus.mcap", "until Ctrl-C"),
        ("ammt record --pair demo --key pair.key --duration 10", "a keyed pair, 10 s"),
    ),
    "replay": (
        ("ammt replay master.mcap --pair demo -r 2 -l", "twice the recorded pace, looped"),
        ("ammt replay --resim master.mcap", "re-run the controllers, compare"),
    ),
    "report": (("ammt report master.mcap -o report", "figures, metrics, one HTML page"),),
    "devices check": (
        ("ammt devices check -c configs/slave-iiwa.toml", "what each device reports"),
    ),
    "standins": (("ammt standins -c configs/slave-sim-fri.toml", "FRI and Net F/T stand-ins"),),
    "demo": (
        ("ammt demo", "master and slave over Zenoh on loopback"),
        ("ammt demo --scheme mmt --delay-ms 250 --json", "another scheme; the summary as JSON"),
    ),
    "certs init": (("ammt certs init -o certs --pair lab", "a CA and one certificate a role"),),
    "load": (("ammt load --busy 2 --duration 60", "two busy processes for a minute"),),
}


class HelpFormatter(argparse.HelpFormatter):
    """argparse's, except that an "examples:" epilog keeps its lines."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("examples:\n"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def epilog(command: str) -> str | None:
    """The examples block of `command` ("log export"), None when it has none."""
    rows = EXAMPLES.get(command)
    if not rows:
        return None
    width = max(len(c) for c, _ in rows)
    return "examples:\n" + "\n".join(f"  {c:<{width}}  # {why}" for c, why in rows)


def add_examples(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """Give every subcommand's parser under `parser` its examples and the formatter."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        parser.epilog = epilog(prefix)
        parser.formatter_class = HelpFormatter
        return
    for name, sp in subs[0].choices.items():
        add_examples(sp, f"{prefix} {name}".strip())
