"""The `ammt` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bridge import __version__
from bridge.control.params import ControlParams, Scheme
from bridge.control.tasks import TASKS
from bridge.sim import SimConfig, simulate
from bridge.sim.output import plot_run, write_csv, write_summary
from bridge.wire.config import ConfigError, build, load_toml
from sim_backends.environments import ENVIRONMENTS
from sim_backends.operator import Subject


def _default_out(kind: str) -> Path:
    return Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"


def _sim_config(args: argparse.Namespace, flags: dict[str, str]) -> SimConfig:
    """SimConfig from the optional TOML file (-c) with the given flags overriding [sim]."""
    table: dict = {}
    control: dict = {}
    subject: dict = {}
    if args.config:
        doc = load_toml(args.config)
        unknown = set(doc) - {"sim", "control", "subject"}
        if unknown:
            raise ConfigError(f"{args.config}: unknown table(s) {', '.join(sorted(unknown))}; "
                              "allowed: sim, control, subject")
        table = dict(doc.get("sim", {}))
        control = dict(doc.get("control", {}))
        subject = dict(doc.get("subject", {}))
    for key, flag in flags.items():
        v = getattr(args, flag, None)
        if v is not None:
            table[key] = v
    where = str(args.config or "options")
    params = build(ControlParams, {"scheme": table.get("scheme", "adaptive"), **control},
                   f"{where} [control]")
    sim = build(SimConfig, table, f"{where} [sim]",
                skip=("params", "subject", "subject_overrides", "environment"))
    sim.params = params
    if subject:
        build(Subject, subject, f"{where} [subject]")  # validates names, types, values
        sim.subject_overrides = subject
    return sim


SIM_FLAGS = {"scheme": "scheme", "task": "task", "env": "env", "delay_ms": "delay_ms",
             "duration_s": "duration", "seed": "seed"}


def cmd_sim(args: argparse.Namespace) -> int:
    cfg = _sim_config(args, SIM_FLAGS)
    if not args.json:
        print(f"simulating {cfg.scheme.value} / {cfg.task} / {cfg.env}, "
              f"{cfg.delay_ms:g} ms one way, {cfg.duration_s:g} s, seed {cfg.seed} ...",
              file=sys.stderr)
    out = Path(args.out) if args.out else _default_out("sim")
    out.mkdir(parents=True, exist_ok=True)
    log_path = None if args.no_log else Path(args.log) if args.log else out / "run.mcap"
    result = simulate(cfg, log_path=log_path)
    write_csv(result, out / "series.csv")
    write_summary(result, out / "summary.json")
    if not args.no_plot:
        try:
            plot_run(result, out / "figure.png")
        except ImportError:
            print("ammt: matplotlib is not installed, no figure written "
                  "(pip install 'ammt[plot]')", file=sys.stderr)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"  {k:22s} {v}")
        print(f"wrote {out}/series.csv, summary.json"
              + ("" if args.no_plot else ", figure.png")
              + (f", {log_path}" if log_path else ""), file=sys.stderr)
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from bridge.app.experiments import CONTACT_DELAYS_MS, run_contact

    out = Path(args.out) if args.out else _default_out("contact")
    delays = CONTACT_DELAYS_MS
    if args.delays:
        try:
            delays = tuple(float(x) for x in args.delays.split(","))
        except ValueError:
            raise ConfigError(f"--delays {args.delays!r}: expected numbers like 0,50,250") from None
    if args.subjects < 1:
        raise ConfigError(f"--subjects {args.subjects}: must be at least 1")
    base = _sim_config(args, {"env": "env", "seed": "seed"})
    schemes = tuple(Scheme)
    if args.schemes:
        names = [x.strip() for x in args.schemes.split(",")]
        bad = [x for x in names if x not in {m.value for m in Scheme}]
        if bad:
            raise ConfigError(f"--schemes: unknown {', '.join(bad)}; allowed: "
                              + ", ".join(m.value for m in Scheme))
        schemes = tuple(Scheme(x) for x in names)
    rows = run_contact(out, base, delays=delays, schemes=schemes, subjects=args.subjects,
                       plots=not args.no_plot)
    print((out / "results.md").read_text())
    print(f"wrote {out}/results.md, results.json ({len(rows)} runs)", file=sys.stderr)
    return 0


def _service_overrides(args: argparse.Namespace, role: str) -> dict[str, dict]:
    o: dict[str, dict] = {role: {}, "transport": {}, "link": {}, "control": {}, "sim": {}}
    if args.rate_hz is not None:
        o[role]["rate_hz"] = args.rate_hz
    if args.duration is not None:
        o[role]["duration_s"] = args.duration
    if role == "master" and args.wait_peer is not None:
        o[role]["wait_peer_s"] = args.wait_peer
    for key in ("pair", "mode"):
        if getattr(args, key) is not None:
            o["transport"][key] = getattr(args, key)
    if args.listen:
        o["transport"]["listen"] = list(args.listen)
    if args.connect:
        o["transport"]["connect"] = list(args.connect)
    if args.delay_ms is not None:
        o["link"]["delay_ms"] = args.delay_ms
    if args.scheme is not None:
        o["control"]["scheme"] = args.scheme
    for key in ("task", "seed", "env"):
        if getattr(args, key, None) is not None:
            o["sim"][key] = getattr(args, key)
    return {k: v for k, v in o.items() if v}


def cmd_service(args: argparse.Namespace) -> int:
    from bridge.app import registry
    from bridge.net.transport import TransportError
    from bridge.services.common import setup_logging, stop_on_signals, write_json
    from bridge.services.config import MasterServiceConfig, SlaveServiceConfig
    from devices.interfaces import DeviceError

    role = args.command
    kind = MasterServiceConfig if role == "master" else SlaveServiceConfig
    cfg = registry.load_config(kind, args.config, _service_overrides(args, role))
    log = setup_logging(role, args.verbose)
    stop = stop_on_signals()
    out = Path(args.out) if args.out else None
    if role == "master":
        from bridge.services.master import MasterService as Service
    else:
        from bridge.services.slave import SlaveService as Service
    from bridge.services.common import default_log_path

    log_path = None if args.no_log else Path(args.log) if args.log else default_log_path(role)
    ctx = registry.sim_context(cfg)
    if role == "master":
        service = Service(cfg, lambda: registry.make_haptic(cfg.device, ctx), out, log_path)
    else:
        service = Service(cfg, lambda: registry.make_robot_and_sensor(cfg.robot, cfg.sensor, ctx),
                          out, log_path)
    if log_path is not None:
        log.info("recording to %s", log_path)
    try:
        summary = service.run(stop)
    except (TransportError, DeviceError, OSError) as e:
        print(f"ammt {role}: {e}", file=sys.stderr)
        if out is not None:
            try:
                write_json(out / "error.json", {"error": str(e)})
            except OSError:
                pass  # the output folder itself is what failed
        return 1
    log.info("stopped cleanly: %s", json.dumps(summary.get("metrics", {})) or "")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from bridge.app.demo import run_demo

    out = Path(args.out) if args.out else _default_out("demo")
    say = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    rc, summary = run_demo(out, scheme=args.scheme, delay_ms=args.delay_ms, task=args.task,
                           duration_s=args.duration, seed=args.seed,
                           master_rate_hz=args.master_rate, master_config=args.master_config,
                           slave_config=args.slave_config, say=say)
    if args.json:
        print(json.dumps(summary))
    elif summary:
        for k, v in summary.items():
            print(f"  {k:24s} {v}")
        print(f"logs and series in {out}", file=sys.stderr)
    return rc


def cmd_query(args: argparse.Namespace) -> int:
    """ammt status / ammt link: ask a running service over Zenoh."""
    from bridge.net.transport import TransportConfig, TransportError, open_session, parse_link_query

    try:
        tc = TransportConfig(pair=args.pair,
                             connect=tuple(args.connect or ["tcp/127.0.0.1:7447"]))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    what = "status" if args.command == "status" else "link"
    params = ""
    if what == "link" and args.settings:
        try:
            parse_link_query(";".join(args.settings), None)  # fail here, not in the service
        except ValueError as e:
            raise ConfigError(str(e)) from None
        params = "?" + ";".join(args.settings)
    key = f"ammt/{args.pair}/{args.role}/{what}{params}"
    try:
        session = open_session(tc)
    except TransportError as e:
        print(f"ammt {what}: {e}", file=sys.stderr)
        return 1
    try:
        for r in session.get(key, timeout=args.timeout):
            if r.ok is not None:
                print(json.dumps(json.loads(r.ok.payload.to_bytes()), indent=2))
                return 0
            print(f"ammt {what}: {json.loads(r.err.payload.to_bytes()).get('error')}",
                  file=sys.stderr)
            return 2
    finally:
        session.close()
    print(f"ammt {what}: no {args.role} answered on {key.split('?')[0]}", file=sys.stderr)
    return 1


def _add_query_parsers(sub) -> None:
    for name, helptext in (("status", "print a running service's status (JSON)"),
                           ("link", "show or change a running service's egress link shim")):
        q = sub.add_parser(name, help=helptext, description=helptext + ". Settings are "
                           "KEY=VALUE: delay_ms, jitter_ms, jitter_dist, jitter_corr, loss, "
                           "loss_corr, duplicate, reorder, rate_kbps." if name == "link"
                           else helptext + ".")
        q.add_argument("role", choices=["master", "slave"])
        if name == "link":
            q.add_argument("settings", nargs="*", metavar="KEY=VALUE")
        q.add_argument("--pair", default="demo")
        q.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help="a Zenoh endpoint of the pair (default tcp/127.0.0.1:7447)")
        q.add_argument("--timeout", type=float, default=2.0)
        q.set_defaults(func=cmd_query)


def _add_service_parser(sub, role: str) -> None:
    other = "slave" if role == "master" else "master"
    desc = {
        "master": "Run the master service: the haptic loop (1 kHz by default, up to 4 kHz) "
                  "rendering the configured scheme's force model, sending its state to the "
                  "slave over Zenoh. With the simulated device a virtual operator does the "
                  "task and the service stops when it is done.",
        "slave": "Run the slave service: the robot's control loop (450 Hz by default) with "
                 "stiffness estimation, the mode switch and force control, sending its state "
                 "to the master over Zenoh. Runs until SIGINT or SIGTERM.",
    }[role]
    p = sub.add_parser(role, help=f"run the {role} service", description=desc + (
        f" Config: TOML (configs/{role}.toml shows every key); flags override it. "
        "Exit 0 on a clean stop, 1 on a device or transport failure, 2 on a bad config."))
    p.add_argument("-c", "--config", help=f"TOML config (see configs/{role}.toml)")
    p.add_argument("--pair", help="pair name: keys under ammt/<pair>/ (default demo)")
    _add_zenoh_args(p, f"Zenoh endpoint of the {other} or a router (repeatable)")
    p.add_argument("--scheme", choices=[m.value for m in Scheme],
                   help="control scheme; must match the other side's")
    p.add_argument("--delay-ms", dest="delay_ms", type=float,
                   help=f"link shim delay on this side's egress ({role} to {other}), ms")
    p.add_argument("--rate-hz", dest="rate_hz", type=float, help="loop rate")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--task", choices=list(TASKS), help="simulated task (sim drivers)")
    p.add_argument("--seed", type=int, help="simulated subject / sensor noise (sim drivers)")
    if role == "slave":
        p.add_argument("--env", choices=list(ENVIRONMENTS), help="simulated object")
    else:
        p.add_argument("--wait-peer", dest="wait_peer", type=float,
                       help="seconds to wait for the slave at start (default 10)")
    p.add_argument("--out", help="write series.csv and summary.json here at exit")
    p.add_argument("--log", help=f"MCAP log of every exchange (default runs/{role}-<time>.mcap)")
    p.add_argument("--no-log", action="store_true", help="do not record")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_service)


def cmd_log(args: argparse.Namespace) -> int:
    from bridge.logs import tools as logtools

    path = Path(args.file)
    if not path.exists():
        raise ConfigError(f"no such file: {path}")
    if args.log_command == "info":
        d = logtools.info(path)
        print(json.dumps(d, indent=2) if args.json else logtools.format_info(d))
        return 0 if d["complete"] else 3
    if args.log_command == "recover":
        r = logtools.recover(path, args.output)
        print(f"recovered {r['messages']} messages on {r['channels']} channels into "
              f"{args.output}" + (" (the input was cut off)" if r["truncated"] else ""))
        return 0
    r = logtools.export_foxglove(path, args.output)
    print(f"wrote {args.output}: " + ", ".join(f"{k} ({v})" for k, v in r["channels"].items()))
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from bridge.logs.bus_record import record
    from bridge.net.transport import TransportConfig, TransportError
    from bridge.services.common import stop_on_signals

    try:
        tc = TransportConfig(pair=args.pair, mode=args.mode or "peer",
                             connect=tuple(args.connect or ["tcp/127.0.0.1:7447"]),
                             listen=tuple(args.listen or ()))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    stop = stop_on_signals()
    try:
        counts = record(args.pair, Path(args.output), tc, stop, duration_s=args.duration or 0)
    except TransportError as e:
        print(f"ammt record: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.output}: " + (", ".join(f"{k} {v}" for k, v in counts.items())
                                      or "no messages"))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from bridge.logs import replay

    path = Path(args.file)
    if not path.exists():
        raise ConfigError(f"no such file: {path}")
    if args.resim:
        try:
            r = replay.resim(path)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        print(json.dumps(r, indent=2) if args.json else replay.format_resim(r))
        return 0 if r["identical"] else 1
    from bridge.logs.reader import read_log
    from bridge.net.transport import TransportConfig, TransportError, open_session
    from bridge.services.common import stop_on_signals

    if not args.rate > 0:
        raise ConfigError(f"--rate {args.rate}: must be > 0")
    msgs, meta, complete = read_log(path)
    sel = replay.select(msgs, args.topics, args.start, args.end)
    if not sel:
        raise ConfigError(f"{path}: nothing to replay (no sent or bus wire messages match)")
    pair = args.pair or meta.get("run", {}).get("pair") or "demo"
    try:
        tc = TransportConfig(pair=pair, mode=args.mode or "peer",
                             connect=tuple(args.connect or ()), listen=tuple(args.listen or ()))
        session = open_session(tc)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    except TransportError as e:
        print(f"ammt replay: {e}", file=sys.stderr)
        return 1
    stop = stop_on_signals()
    topics = sorted({m.topic for m in sel})
    span = (sel[-1].log_time - sel[0].log_time) * 1e-9
    print(f"replaying {len(sel)} messages ({', '.join(topics)}) over {span / args.rate:.1f} s "
          f"onto ammt/{pair}/" + (" in a loop" if args.loop else ""), file=sys.stderr)
    try:
        time.sleep(args.warmup)  # let subscribers discover the publishers
        n = replay.republish(session, sel, pair, rate=args.rate, loop=args.loop, stop=stop)
    finally:
        session.close()
    print(f"replayed {n} messages", file=sys.stderr)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from bridge.logs.report import make_report

    path = Path(args.file)
    if not path.exists():
        raise ConfigError(f"no such file: {path}")
    try:
        page = make_report(path, args.output)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    print(f"wrote {page} and the PNGs and metrics.json beside it")
    return 0


def cmd_standins(args: argparse.Namespace) -> int:
    from bridge.app.registry import load_config
    from bridge.services.common import setup_logging, stop_on_signals
    from bridge.services.config import SlaveServiceConfig
    from sim_backends.standins.runner import SlaveStandins

    overrides = {"sim": {k: getattr(args, k) for k in ("env", "task", "seed")
                         if getattr(args, k) is not None}}
    cfg = load_config(SlaveServiceConfig, args.config, overrides)
    log = setup_logging("standins")
    ro, so, st = cfg.robot.options, cfg.sensor.options, cfg.standins
    if cfg.robot.driver != "fri" or cfg.sensor.driver != "netft":
        raise ConfigError(f"{args.config}: the stand-ins are for [robot] driver = \"fri\" and "
                          f"[sensor] driver = \"netft\" (got {cfg.robot.driver}, "
                          f"{cfg.sensor.driver})")
    stop = stop_on_signals()
    try:
        hw = SlaveStandins(env=cfg.sim.env, task=cfg.sim.task, seed=cfg.sim.seed,
                           fri_port=ro.get("port", 30200), netft_port=so.get("port", 49152),
                           send_period_ms=int(st.get("send_period_ms", 2)),
                           model=ro.get("model", "iiwa14"), tool=ro.get("tool", (0, 0, 0)),
                           origin=ro.get("origin", (0, 0, 0)),
                           counts_per_force=so.get("counts_per_force", 1e6),
                           noise_std=float(st.get("noise_std", 0.01)))
        hw.start()
    except (OSError, ValueError) as e:
        print(f"ammt standins: {e}", file=sys.stderr)
        return 1
    try:
        p = hw.tool_world()
        log.info("ready: FRI controller sending to 127.0.0.1:%d every %d ms, Net F/T on "
                 "127.0.0.1:%d, %s object; tool at (%.4f, %.4f, %.4f) m", ro.get("port", 30200),
                 int(st.get("send_period_ms", 2)), hw.netft.port, cfg.sim.env, *p)
        while not stop.is_set():
            stop.wait(0.2)
    finally:
        hw.close()
    log.info("stopped")
    return 0


def cmd_devices(args: argparse.Namespace) -> int:
    from bridge.app.check import check

    doc = load_toml(args.config)
    try:
        results = check(doc)
    except ValueError as e:
        raise ConfigError(f"{args.config}: {e}") from None
    for kind, driver, ok, msg in results:
        print(f"{kind:7s} {driver:15s} {'ok  ' if ok else 'FAIL'} {msg}")
    return 0 if all(ok for _, _, ok, _ in results) else 1


def _add_zenoh_args(p: argparse.ArgumentParser, connect_help: str) -> None:
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help=connect_help)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh mode")


def _add_log_parsers(sub) -> None:
    lg = sub.add_parser("log", help="inspect, recover or export an MCAP log",
                        description="Work with the MCAP logs ammt writes.")
    lsub = lg.add_subparsers(dest="log_command", metavar="COMMAND", required=True)
    i = lsub.add_parser("info", help="channels, counts, duration, rates (like mcap info)",
                        description="Channels, message counts, duration and rates. Exit 3 "
                                    "when the file is cut off (no footer).")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    r = lsub.add_parser("recover", help="salvage a log cut off by a crash into a valid file",
                        description="Copy every record before the cut-off point of a log "
                                    "whose writer died (no footer) into a valid MCAP file.")
    r.add_argument("file")
    r.add_argument("-o", "--output", required=True)
    e = lsub.add_parser("export", help="JSON channels for Foxglove",
                        description="Write a copy whose channels are JSON with jsonschema "
                                    "(named fields), which Foxglove decodes and plots.")
    e.add_argument("--foxglove", action="store_true", required=True,
                   help="the only export format so far")
    e.add_argument("file")
    e.add_argument("-o", "--output", required=True)
    for q in (i, r, e):
        q.set_defaults(func=cmd_log)

    rc = sub.add_parser("record", help="record everything of a pair into MCAP",
                        description="Record every message under ammt/<pair>/** into an MCAP "
                                    "file until SIGINT (like ros2 bag record).")
    rc.add_argument("--pair", default="demo")
    rc.add_argument("-o", "--output", required=True)
    _add_zenoh_args(rc, "Zenoh endpoint (default tcp/127.0.0.1:7447)")
    rc.add_argument("--duration", type=float, help="stop after this many seconds")
    rc.set_defaults(func=cmd_record)

    rp = sub.add_parser(
        "replay", help="republish a log on Zenoh, or re-simulate it (--resim)",
        description="Republish the messages a log's process sent (or a recording saw) on "
                    "Zenoh with their recorded timing, e.g. a recorded slave stream into a "
                    "live master. With --resim, re-run the log's controllers on their "
                    "recorded inputs and compare with the recorded outputs (exit 1 on a "
                    "mismatch).")
    rp.add_argument("file")
    rp.add_argument("--resim", action="store_true", help="re-simulate instead of republishing")
    rp.add_argument("--json", action="store_true", help="with --resim: JSON output")
    rp.add_argument("--rate", type=float, default=1.0, help="speed factor (2: twice as fast)")
    rp.add_argument("--loop", action="store_true", help="start over at the end")
    rp.add_argument("--topics", nargs="+", help="topic names or regular expressions, e.g. "
                    "/s2m/state or 's2m/.*'")
    rp.add_argument("--start", type=float, default=0.0, help="offset from the start, s")
    rp.add_argument("--end", type=float, help="offset from the start where to stop, s")
    rp.add_argument("--pair", help="publish under this pair (default: the recorded one)")
    _add_zenoh_args(rp, "Zenoh endpoint to connect to")
    rp.add_argument("--warmup", type=float, default=0.5,
                    help="seconds between opening the session and the first message")
    rp.set_defaults(func=cmd_replay)

    rep = sub.add_parser("report", help="paper-style figures and metrics of a log",
                         description="Panels like the paper's Figs. 8-14, the metrics, "
                                     "measured delays and loop timing, as PNGs, metrics.json "
                                     "and one self-contained index.html.")
    rep.add_argument("file")
    rep.add_argument("-o", "--output", required=True)
    rep.set_defaults(func=cmd_report)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ammt",
        description="Adaptive model-mediated teleoperation (Kim & Lee, IEEE Access 2021): "
                    "master and slave services over Zenoh, a netem-like link shim, MCAP "
                    "logs, simulated devices and a deterministic simulator. Start with "
                    "`ammt demo`.",
    )
    p.add_argument("--version", action="version", version=f"ammt {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    s = sub.add_parser(
        "sim", help="simulate one teleoperation session in virtual time",
        description="Run one session in the lockstep simulator (master 4 kHz, slave 450 Hz, "
                    "a constant one-way delay each direction) and write series.csv, "
                    "summary.json and figure.png (panels like the paper's Figs. 8-14) into "
                    "--out. The same seed gives the same result, bit for bit.")
    s.add_argument("-c", "--config", help="TOML file with [sim], [control], [subject] tables "
                   "(see configs/sim.toml); flags override it")
    s.add_argument("--scheme", choices=[m.value for m in Scheme],
                   help="adaptive: the paper's method; mmt: previous MMT (fixed reference, "
                        "RLS); mmt-fmu: with force-update limit; direct: force reflection "
                        "(default adaptive)")
    s.add_argument("--task", choices=list(TASKS), help="press: 4 N held 5 s (Sec. V); slide: "
                   "across a 200 mm box at 4 N (Sec. VI-A) (default press)")
    s.add_argument("--env", choices=list(ENVIRONMENTS), help="the object (default quadratic, "
                   "eq. (36))")
    s.add_argument("--delay-ms", dest="delay_ms", type=float,
                   help="one-way delay in each direction, ms (default 50)")
    s.add_argument("--duration", type=float, help="seconds of virtual time (default: press "
                   "14, slide 18)")
    s.add_argument("--seed", type=int, help="virtual subject and sensor noise (default 0)")
    s.add_argument("--out", help="output directory (default runs/sim-<time>)")
    s.add_argument("--json", action="store_true",
                   help="print the summary as one JSON object on stdout, nothing else")
    s.add_argument("--no-plot", action="store_true", help="skip figure.png")
    s.add_argument("--log", help="MCAP log of every exchange (default <out>/run.mcap)")
    s.add_argument("--no-log", action="store_true", help="do not write the MCAP log")
    s.set_defaults(func=cmd_sim)

    e = sub.add_parser("experiment", help="reproduce one of the paper's experiments",
                       description="Reproduce an experiment of the paper in the simulator.")
    esub = e.add_subparsers(dest="experiment", metavar="NAME", required=True)
    c = esub.add_parser(
        "contact", help="Sec. V: every scheme at 0, 50, 250 ms on the quadratic object",
        description="The contact experiment of Sec. V: press to 4 N and hold, for the four "
                    "schemes at 0, 50 and 250 ms one-way delay on the quadratic object. "
                    "Writes results.md (a table), results.json, and a CSV and figure per run.")
    c.add_argument("--out", help="output directory (default runs/contact-<time>)")
    c.add_argument("-c", "--config", help="TOML file: [control] and [subject] apply to every "
                   "run ([subject] keys fix those fields of every drawn subject)")
    c.add_argument("--seed", type=int, help="first virtual subject (default 0)")
    c.add_argument("--subjects", type=int, default=1,
                   help="virtual subjects (seeds seed .. seed+N-1); with N > 1 the table "
                        "counts stable runs and gives medians (default 1)")
    c.add_argument("--env", choices=list(ENVIRONMENTS), help="the object (default quadratic)")
    c.add_argument("--delays", help="comma-separated one-way delays in ms (default 0,50,250)")
    c.add_argument("--schemes", help="comma-separated schemes (default: all four)")
    c.add_argument("--no-plot", action="store_true", help="skip the figures")
    c.set_defaults(func=cmd_experiment)

    _add_service_parser(sub, "master")
    _add_service_parser(sub, "slave")
    _add_query_parsers(sub)
    _add_log_parsers(sub)

    dv = sub.add_parser("devices", help="check the devices a config names",
                        description="Work with the devices of a master or slave config.")
    dsub = dv.add_subparsers(dest="devices_command", metavar="COMMAND", required=True)
    dc = dsub.add_parser("check", help="open each configured device and report",
                         description="Open each device of the config's [device], [robot] and "
                                     "[sensor] tables and print what it found (type, rate, "
                                     "status) or one line on what is wrong. Exit 0 when all "
                                     "are fine, 1 otherwise.")
    dc.add_argument("-c", "--config", required=True)
    dc.set_defaults(func=cmd_devices)

    si = sub.add_parser(
        "standins", help="FRI and Net F/T stand-ins for a slave config's real drivers",
        description="Run a simulated KUKA controller (FRI, UDP) and a simulated ATI Net F/T "
                    "(RDT, UDP) on 127.0.0.1, sharing one simulated object, for a slave config "
                    "whose [robot] is fri and [sensor] is netft (configs/slave-sim-fri.toml). "
                    "Ports, model, tool and origin come from those tables; the object from "
                    "[sim]. Runs until SIGINT.")
    si.add_argument("-c", "--config", required=True, help="the slave's TOML config")
    si.add_argument("--env", choices=list(ENVIRONMENTS))
    si.add_argument("--task", choices=list(TASKS))
    si.add_argument("--seed", type=int)
    si.set_defaults(func=cmd_standins)

    d = sub.add_parser(
        "demo", help="master and slave as two processes over Zenoh on loopback",
        description="The main job: start `ammt slave` and `ammt master` as two processes with "
                    "the simulated drivers on 127.0.0.1 (a free port, a fresh pair name), a "
                    "one-way delay on each side's link shim, the virtual operator doing the "
                    "task; then print a summary (stability, e_em, e_te, force jumps, measured "
                    "delays, loop timing, rejects, watchdog events). Exit 0 when both "
                    "services ran and stopped cleanly.")
    d.add_argument("--scheme", choices=[m.value for m in Scheme], default="adaptive")
    d.add_argument("--delay-ms", dest="delay_ms", type=float, default=50.0,
                   help="one-way delay each direction, ms (default 50)")
    d.add_argument("--task", choices=list(TASKS), default="press")
    d.add_argument("--duration", type=float, default=20.0,
                   help="longest the master runs, s; it stops earlier when the operator is "
                        "done (the press takes about 12 s) (default 20)")
    d.add_argument("--seed", type=int, default=0, help="virtual subject (default 0)")
    d.add_argument("--master-rate", dest="master_rate", type=float, default=1000.0,
                   help="master loop rate, Hz (default 1000, up to 4000)")
    d.add_argument("--master-config", help="TOML config for the master (flags still apply)")
    d.add_argument("--slave-config", help="TOML config for the slave (flags still apply)")
    d.add_argument("--out", help="logs, series and summaries (default runs/demo-<time>)")
    d.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"ammt: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a path that cannot be written, a port in use, ...
        print(f"ammt: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("ammt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
