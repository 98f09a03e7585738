"""`ammt log info/recover/export`, `record`, `replay` and `report`: the MCAP logs."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.app.cli.common import (
    add_force_arg,
    add_zenoh_args,
    comma_list,
    finite_float,
    output_dir,
    output_file,
    stamp,
    tool_key,
    written_then_renamed,
)
from bridge.wire.config import ConfigError

if TYPE_CHECKING:
    from bridge.app.cli.common import Subparsers


MAX_SECONDS = 1e6
"""The longest --duration, --start or --end (11.6 days)."""


def cmd_log(args: argparse.Namespace) -> int:
    from bridge.logs import tools as logtools
    from bridge.logs.reader import NotMcapError, check_mcap

    path = Path(args.file)
    if not path.exists():
        raise ConfigError(f"no such file: {path}")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not an MCAP file")
    try:
        check_mcap(path)
    except NotMcapError as e:
        raise ConfigError(str(e)) from None
    if args.log_command in ("recover", "export"):
        kind = "recovered" if args.log_command == "recover" else "foxglove"
        if args.output and logtools.same_file(path, args.output):
            raise ConfigError(
                f"-o {args.output} is the input file itself: refusing to overwrite it"
            )
        # the default: beside the input, named for it and the time, never an existing file
        args.output = output_file(
            args.output,
            path.with_name(f"{path.stem}.{kind}-{stamp()}{path.suffix or '.mcap'}"),
            args.force,
        )
    if args.log_command == "recover":
        try:
            with written_then_renamed(Path(args.output)) as part:
                r = logtools.recover(path, part, progress=True)
        except logtools.RecoverError as e:
            raise ConfigError(str(e)) from None
        notes = []
        if r["skipped_chunks"]:
            notes.append(
                f"skipped {r['skipped_chunks']} corrupt chunk(s), {r['skipped_bytes']} bytes"
            )
        if r["orphaned_messages"]:
            notes.append(f"{r['orphaned_messages']} messages of lost channels dropped")
        if r["truncated"]:
            notes.append("the input was cut off")
        print(
            f"recovered {r['messages']} messages on {r['channels']} channels into "
            f"{args.output}" + (f" ({'; '.join(notes)})" if notes else "")
        )
        return 0
    if args.log_command == "info":
        d = logtools.info(path)
        print(json.dumps(d, indent=2) if args.json else logtools.format_info(d))
        return 0 if d["complete"] else 3
    if args.format != "foxglove":  # argparse's choices keep this unreachable
        raise ConfigError(f"argument --format: unknown format {args.format!r}")
    with written_then_renamed(Path(args.output)) as part:
        r = logtools.export_foxglove(path, part)
    print(f"wrote {args.output}: " + ", ".join(f"{k} ({v})" for k, v in r["channels"].items()))
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from bridge.app.cli.common import tool_transport
    from bridge.logs.bus_record import record
    from bridge.logs.session import WIRE_TOPICS
    from bridge.net.transport import TransportError
    from bridge.services.common import stop_on_signals

    topics = comma_list(args.topics)
    if topics is not None:
        bad = [t for t in topics if t not in WIRE_TOPICS]
        if bad or not topics:
            raise ConfigError(
                f"argument --topics: unknown topic {', '.join(bad) or '(none given)'}; "
                f"choices: {' '.join(WIRE_TOPICS)}"
            )
    tc = tool_transport(args, args.pair)
    key = tool_key(args)
    stop = stop_on_signals()
    args.output = output_file(
        args.output, Path("runs") / f"record-{args.pair}-{stamp()}-{os.getpid()}.mcap", args.force
    )
    rejected: dict[str, int] = {}
    try:
        counts = record(
            args.pair,
            Path(args.output),
            tc,
            stop,
            duration_s=args.duration or 0,
            topics=set(topics) if topics is not None else None,
            key=key,
            rejected=rejected,
        )
    except TransportError as e:
        print(f"ammt record: {e}", file=sys.stderr)
        return 1
    print(
        f"wrote {args.output}: "
        + (", ".join(f"{k} {v}" for k, v in counts.items()) or "no messages")
    )
    if rejected.get("undecodable") and key is None:
        print(
            f"ammt record: {rejected['undecodable']} messages could not be decoded and are "
            "kept as rejected: a keyed pair's carry a MAC; give the pair key with --key FILE",
            file=sys.stderr,
        )
    elif rejected.get("mac"):
        print(
            f"ammt record: {rejected['mac']} messages carry a MAC that does not match this "
            "key (another pair key, or forged): kept as rejected",
            file=sys.stderr,
        )
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from bridge.logs import replay, resim

    if args.end is not None and not args.end > args.start:
        raise ConfigError(
            f"argument --end: must be after --start ({args.start:g} s), got {args.end:g}"
        )
    for t in args.topics or ():
        try:
            re.compile(t)
        except re.error as e:
            raise ConfigError(
                f"argument --topics: {t!r} is not a regular expression: {e}"
            ) from None
    path = Path(args.file)
    if not path.exists():
        raise ConfigError(f"no such file: {path}")
    if args.resim:
        try:
            r = resim.resim(path)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        print(json.dumps(r, indent=2) if args.json else resim.format_resim(r))
        return 0 if r["identical"] else 1
    from bridge.app.cli.common import tool_transport
    from bridge.logs.reader import read_log
    from bridge.net.transport import TransportError, open_session
    from bridge.services.common import stop_on_signals

    if not args.rate > 0:
        raise ConfigError(f"argument -r/--rate: must be > 0, got {args.rate}")
    if args.key and not args.as_slave:
        raise ConfigError("argument --key: only with --as-slave (the replay then signs)")
    key = tool_key(args)
    try:
        msgs, meta, complete = read_log(path)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if args.as_slave:
        try:
            replay.check_slave_log(meta)
        except replay.AsSlaveError as e:
            raise ConfigError(str(e)) from None
    topics_arg = args.topics
    if args.as_slave and not topics_arg:
        topics_arg = ["/s2m/.*"]
    sel = replay.select(msgs, topics_arg, args.start, args.end)
    if args.as_slave:
        sel = [m for m in sel if m.topic.startswith("/s2m/")]
    if not sel:
        span = ""
        if msgs:
            end = "the end" if args.end is None else f"--end {args.end:g} s"
            span = f" between --start {args.start:g} s and {end}"
        raise ConfigError(
            f"{path}: nothing to replay (no sent or bus wire messages match{span}"
            + (", --topics " + " ".join(args.topics) if args.topics else "")
            + ")"
        )
    pair = args.pair or meta.get("run", {}).get("pair") or "demo"
    tc = tool_transport(args, pair)
    try:
        session = open_session(tc)
    except TransportError as e:
        print(f"ammt replay: {e}", file=sys.stderr)
        return 1
    try:
        stand_in = None
        if args.as_slave:
            if replay.alive(session, pair, "slave"):
                raise ConfigError(
                    f"--as-slave: a slave is already running on ammt/{pair}: stop it, or "
                    f"replay under another --pair"
                )
            try:
                stand_in = replay.AsSlave(session, pair, meta, key)
            except replay.AsSlaveError as e:
                raise ConfigError(str(e)) from None
        elif any(m.topic.startswith("/s2m/") for m in sel) and replay.alive(
            session, pair, "master", within_s=args.warmup
        ):
            raise ConfigError(
                f"a master is running on ammt/{pair}: it accepts s2m messages only from the "
                f"slave it paired with, and would reject these recorded ones as foreign. "
                f"Use --as-slave (with --key FILE on a keyed pair) to pair with it as the "
                f"slave, or replay under another --pair"
            )
        try:
            return _republish(args, session, sel, pair, stand_in, stop_on_signals())
        finally:
            if stand_in is not None:
                stand_in.close()
    finally:
        session.close()


def _wait_paired(stand_in, timeout_s: float, stop) -> bool:
    """`stand_in.wait_paired`, with a bar of the seconds waited on a terminal's stderr
    after 2 s (a master may take a while to start)."""
    from tqdm import tqdm

    t0 = time.monotonic()
    with tqdm(
        total=round(timeout_s),
        desc="waiting for a master",
        unit="s",
        delay=2.0,
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
        leave=False,
        bar_format="{desc}: {bar} {n:.0f}/{total:.0f} s",
    ) as bar:
        while True:
            left = timeout_s - (time.monotonic() - t0)
            if stand_in.wait_paired(min(0.5, max(left, 0.0)), stop):
                return True
            bar.n = min(time.monotonic() - t0, timeout_s)
            bar.refresh()
            if stop.is_set() or left <= 0:
                return False


def _republish(args, session, sel, pair: str, stand_in, stop) -> int:
    """Replay `sel` (as the slave when `stand_in` is an `AsSlave`), with a progress bar on
    a terminal's stderr after 2 s."""
    from tqdm import tqdm

    from bridge.logs import replay

    transform = None
    if stand_in is not None:
        print(
            f"as the slave of ammt/{pair} (scheme {stand_in.scheme}): waiting up to "
            f"{args.wait_peer:g} s for a master to pair",
            file=sys.stderr,
        )
        if not _wait_paired(stand_in, args.wait_peer, stop):
            if stop.is_set():
                return 0
            why = stand_in.refused
            if why.get("mac"):
                hint = f" (refused {why['mac']} pairing requests whose MAC does not match: " + (
                    "give --key the pair's key file, the master's [pairing] key_file)"
                    if args.key
                    else "the master has a pair key; give it with --key FILE)"
                )
            elif why.get("undecodable") and not args.key:  # a keyed master's are signed
                hint = (
                    f" (refused {why['undecodable']} pairing requests it cannot decode: a "
                    "master with a pair key signs them; give the key with --key FILE)"
                )
            elif why:
                hint = " (refused: " + ", ".join(f"{n} {k}" for k, n in why.items()) + ")"
            else:
                hint = f" (is `ammt master --pair {pair}` running and connected here?" + (
                    ")" if args.pair else f" {pair} is the log's pair; --pair NAME for another)"
                )
            raise ConfigError(f"--as-slave: no master paired within {args.wait_peer:g} s{hint}")
        print(f"paired with master {stand_in.masters[-1]:x}", file=sys.stderr)
        transform = stand_in.restamp
    topics = sorted({m.topic for m in sel})
    span = (sel[-1].log_time - sel[0].log_time) * 1e-9
    print(
        f"replaying {len(sel)} messages ({', '.join(topics)}) over {span / args.rate:.1f} s "
        f"onto ammt/{pair}/" + (" in a loop" if args.loop else ""),
        file=sys.stderr,
    )
    time.sleep(args.warmup)  # let subscribers discover the publishers
    with tqdm(
        total=None if args.loop else len(sel),
        unit="msg",
        delay=2.0,
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
        leave=False,
    ) as bar:
        n = replay.republish(
            session,
            sel,
            pair,
            rate=args.rate,
            loop=args.loop,
            stop=stop,
            transform=transform,
            progress=bar.update,
            lossless=stand_in is None,
        )
    print(f"replayed {n} messages", file=sys.stderr)
    return 0


def _report_needs_ticks(path: Path) -> None:
    """A complete log without a tick channel (a recording's, `ammt record`) cannot make
    a report: refused from its summary section, before an output directory is named or
    made (one line, nothing written). A log without a summary is left to the report."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # a cut-off or damaged file: the report reads what it can
        return
    if summary is None or not summary.channels:
        return
    topics = {c.topic for c in summary.channels.values()}
    if not any(t.startswith(("/master/tick", "/slave/tick")) for t in topics):
        roles = sorted({c.metadata.get("role", "?") for c in summary.channels.values()})
        raise ConfigError(
            f"{path}: no /master/tick or /slave/tick channel (a {'/'.join(roles)} log; the "
            "report needs a master's, a slave's or the simulator's)"
        )


def cmd_report(args: argparse.Namespace) -> int:
    from bridge.logs.reader import NotMcapError, check_mcap
    from bridge.logs.report import make_report

    path = Path(args.file)
    if not path.exists():
        raise ConfigError(f"no such file: {path}")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not an MCAP file")
    try:
        check_mcap(path)
    except NotMcapError as e:
        raise ConfigError(str(e)) from None
    _report_needs_ticks(path)
    with output_dir("report", args.output, args.force) as out:
        try:
            page = make_report(path, out)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    print(f"wrote {page} and the PNGs and metrics.json beside it")
    return 0


def add_parsers(sub: Subparsers) -> None:
    """ammt log info/recover/export, record, replay, report."""
    lg = sub.add_parser(
        "log",
        help="inspect, recover or export an MCAP log",
        description="Work with the MCAP logs ammt writes.",
    )
    lsub = lg.add_subparsers(dest="log_command", metavar="COMMAND", required=True)
    i = lsub.add_parser(
        "info",
        help="channels, counts, duration, rates (like mcap info)",
        description="Channels, message counts, duration and rates. Exit 3 "
        "when the file is cut off (no footer) or has corrupt chunks; exit 2 when it is "
        "not an MCAP file.",
    )
    i.add_argument("file", help="the MCAP log")
    i.add_argument("--json", action="store_true", help="one JSON object on stdout")
    r = lsub.add_parser(
        "recover",
        help="salvage a cut-off or damaged log into a valid file",
        description="Copy every readable record of a log whose writer died (no footer) "
        "or whose chunks are damaged into a valid MCAP file: a corrupt chunk is skipped "
        "(and counted), the records after it are kept. Refuses (exit 2, nothing written) "
        "a file that is not MCAP and an output that is the input.",
    )
    r.add_argument("file", help="the damaged MCAP log")
    r.add_argument(
        "-o",
        "--output",
        metavar="FILE",
        help="the new MCAP file, not the input (default FILE's name with .recovered-<date>-"
        "<time> beside it, printed on stderr)",
    )
    e = lsub.add_parser(
        "export",
        help="JSON channels for Foxglove",
        description="Write a copy whose channels are JSON with jsonschema "
        "(named fields), which Foxglove decodes and plots.",
    )
    e.add_argument(
        "--format",
        choices=("foxglove",),
        default="foxglove",
        help="the export format (default and only one so far: foxglove)",
    )
    e.add_argument(
        "--foxglove",
        dest="format",
        action="store_const",
        const="foxglove",
        help="same as --format foxglove",
    )
    e.add_argument("file", help="the MCAP log")
    e.add_argument(
        "-o",
        "--output",
        metavar="FILE",
        help="the new MCAP file, not the input (default FILE's name with .foxglove-<date>-"
        "<time> beside it, printed on stderr)",
    )
    for q in (r, e):
        add_force_arg(q, "replace an -o file that exists")
    for q in (i, r, e):
        q.set_defaults(func=cmd_log)

    rc = sub.add_parser(
        "record",
        help="record everything of a pair into MCAP",
        description="Record every message under ammt/<pair>/** (both directions, m2s and "
        "s2m) into an MCAP file until SIGINT (like ros2 bag record). It connects as a Zenoh "
        "client to --connect: the slave's listening endpoint (peer set-up) or a router's "
        "(`ammt router`); with --listen it is a peer listening there instead.",
    )
    rc.add_argument("--pair", default="demo", help="the pair to record (default demo)")
    rc.add_argument(
        "-o",
        "--output",
        metavar="FILE",
        help="the MCAP file to write (default a new runs/record-<pair>-<date>-<time>-<pid>"
        "[-n].mcap, printed on stderr)",
    )
    rc.add_argument(
        "--topics",
        nargs="+",
        metavar="TOPIC",
        help="record only these topics, space-separated as with ros2 bag record "
        "(--topics /m2s/state /s2m/state; default all): /m2s/state, /s2m/state, "
        "/s2m/telemetry",
    )
    add_zenoh_args(
        rc, "the slave's or a router's Zenoh endpoint (default tcp/127.0.0.1:7447; client mode)"
    )
    rc.add_argument(
        "--duration",
        type=finite_float(0.0, MAX_SECONDS, of="seconds"),
        help="stop after this long, s (default 0: until SIGINT)",
    )
    rc.add_argument(
        "--key",
        metavar="FILE",
        help="the pair key file of a keyed pair (`ammt key -o FILE`): each message's MAC is "
        "checked and the payload kept without it (default: none; a keyed pair's messages "
        "are then kept as rejected)",
    )
    add_force_arg(rc, "replace an -o file that exists")
    rc.set_defaults(func=cmd_record)

    rp = sub.add_parser(
        "replay",
        help="republish a log on Zenoh, or re-simulate it (--resim)",
        description="Republish the messages a log's process sent (or a recording saw) on "
        "Zenoh with their recorded timing (like ros2 bag play). A live master accepts s2m "
        "messages only from the slave it paired with: to feed a recorded slave's log into "
        "a live master, use --as-slave (the replay then pairs as the slave, re-stamping "
        "the messages, signed with --key where the pair has one); without it, replaying "
        "s2m into a pair whose master is running is refused. With --resim, re-run the "
        "log's controllers on their recorded inputs and compare with the recorded outputs "
        "(exit 1 on a mismatch).",
    )
    rp.add_argument("file", help="the MCAP log")
    rp.add_argument("--resim", action="store_true", help="re-simulate instead of republishing")
    rp.add_argument("--json", action="store_true", help="with --resim: JSON output")
    rp.add_argument(
        "-r",
        "--rate",
        type=finite_float(1e-3, 1e3),
        default=1.0,
        help="speed factor, no unit, 0.001 to 1000 (2: twice as fast; default 1)",
    )
    rp.add_argument("-l", "--loop", action="store_true", help="start over at the end")
    rp.add_argument(
        "--topics",
        nargs="+",
        metavar="TOPIC",
        help="topic names or regular expressions, space-separated, e.g. "
        "--topics /s2m/state 's2m/.*' (default: every wire topic the log sent or saw)",
    )
    rp.add_argument(
        "--start",
        type=finite_float(0.0, MAX_SECONDS, of="seconds"),
        default=0.0,
        help="offset from the log's first message where to begin, s (default 0)",
    )
    rp.add_argument(
        "--end",
        type=finite_float(0.0, MAX_SECONDS, of="seconds"),
        help="offset from the log's first message where to stop, s (after --start; default: "
        "the log's end)",
    )
    rp.add_argument("--pair", help="publish under this pair (default: the recorded one)")
    rp.add_argument(
        "--as-slave",
        action="store_true",
        help="stand in for the recorded slave: declare its liveliness token, answer the "
        "master's pairing request, re-stamp the s2m messages (a slave's log only)",
    )
    rp.add_argument(
        "--key",
        metavar="FILE",
        help="with --as-slave: the pair key file (`ammt key -o FILE`) to sign with (default: "
        "none, unsigned)",
    )
    rp.add_argument(
        "--wait-peer",
        type=finite_float(0.0, 3600.0, of="seconds"),
        default=30.0,
        help="with --as-slave: how long to wait for a master to pair, s (default 30)",
    )
    add_zenoh_args(
        rp,
        "the slave's or a router's Zenoh endpoint (default tcp/127.0.0.1:7447; client mode; "
        "with --listen only: a peer listening there)",
    )
    rp.add_argument(
        "--warmup",
        type=finite_float(0.0, 60.0, of="seconds"),
        default=0.5,
        help="wait between opening the session (or pairing) and the first message, s (default 0.5)",
    )
    rp.set_defaults(func=cmd_replay)

    rep = sub.add_parser(
        "report",
        help="paper-style figures and metrics of a log",
        description="Panels like the paper's Figs. 8-14, the metrics, "
        "measured delays and loop timing, as PNGs, metrics.json "
        "and one self-contained index.html.",
    )
    rep.add_argument("file", help="the MCAP log")
    rep.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        help="the directory to write (default a new runs/report-<date>-<time>-<pid>[-n], "
        "printed on stderr)",
    )
    add_force_arg(rep, "write into an -o directory that is not empty")
    rep.set_defaults(func=cmd_report)
