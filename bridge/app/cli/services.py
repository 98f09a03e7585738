"""`ammt master`, `slave`, `status`, `link`, `standins` and `demo`: the services over Zenoh."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import inspect
import json
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.app.cli.common import (
    ALL_ROLES,
    DEFAULT_TOOL_ENDPOINT,
    TOOL_MODE_DEFAULT,
    WILDCARDS,
    Parser,
    TypedFlag,
    add_mode_arg,
    add_output_dir_arg,
    add_security_args,
    add_zenoh_args,
    check_flags,
    finite_float,
    integer,
    output_dir,
    remove_if_empty,
    security_overrides,
    tool_key,
    tool_transport,
    typed_flag,
)
from bridge.control.params import Scheme
from bridge.control.tasks import TASKS
from bridge.wire.config import ConfigError
from sim_backends.environments import ENVIRONMENTS

if TYPE_CHECKING:
    from bridge.app.cli.common import Subparsers


def driver_default(cls: type, name: str) -> Any:
    """The default of parameter `name` of a driver's constructor: the CLI takes the drivers'
    defaults from the drivers themselves instead of repeating them."""
    return inspect.signature(cls).parameters[name].default


@dataclasses.dataclass(frozen=True)
class ConfigFlag:
    """A service flag that sets one config key: its `dest` on the parsed arguments, the
    `flag`, the `table` ("{role}": the service's own, [master] or [slave]) and `key` it
    sets, what it is (`help`, its unit in `unit`), the roles that have it and argparse's
    other keywords. Its default in `--help` is the config's default, read from the
    config classes, not written here."""

    dest: str
    flag: str
    table: str
    key: str
    help: str
    unit: str = ""
    roles: tuple[str, ...] = ("master", "slave")
    kw: dict[str, Any] = dataclasses.field(default_factory=dict)

    def table_of(self, role: str) -> str:
        return self.table.format(role=role)


CONFIG_FLAGS = (
    ConfigFlag("pair", "--pair", "transport", "pair", "pair name: keys under ammt/<pair>/"),
    ConfigFlag(
        "scheme",
        "--scheme",
        "control",
        "scheme",
        "control scheme; must match the other side's",
        kw={"choices": [m.value for m in Scheme]},
    ),
    ConfigFlag(
        "delay_ms",
        "--delay-ms",
        "link",
        "delay_ms",
        "link shim delay on this side's egress, 0 to 60000",
        " ms",
        kw={"type": finite_float(of="ms")},
    ),
    ConfigFlag(
        "rate_hz",
        "--rate-hz",
        "{role}",
        "rate_hz",
        "loop rate, 1 to 4000",
        " Hz",
        kw={"type": finite_float(of="Hz")},
    ),
    ConfigFlag(
        "duration",
        "--duration",
        "{role}",
        "duration_s",
        "stop after this long (0: until stopped)",
        " s",
        kw={"type": finite_float(of="seconds")},
    ),
    ConfigFlag(
        "wait_peer",
        "--wait-peer",
        "master",
        "wait_peer_s",
        "how long to wait for the slave at start, 0 to 3600",
        " s",
        roles=("master",),
        kw={"type": finite_float(of="seconds")},
    ),
    ConfigFlag(
        "task",
        "--task",
        "sim",
        "task",
        "simulated task (sim drivers)",
        kw={"choices": list(TASKS)},
    ),
    ConfigFlag(
        "seed",
        "--seed",
        "sim",
        "seed",
        "simulated subject / sensor noise (sim drivers), >= 0",
        kw={"type": integer()},
    ),
    ConfigFlag(
        "env",
        "--env",
        "sim",
        "env",
        "simulated object",
        roles=("slave",),
        kw={"choices": list(ENVIRONMENTS)},
    ),
)
"""The service flags that each set one config key (the others: --mode, --listen,
--connect, --key, the TLS files and --set, in `_service_overrides`)."""


@functools.cache
def _default_config(role: str) -> Any:
    """The master's or slave's built-in config (made once: every parser build reads it)."""
    from bridge.services.config import MasterServiceConfig, SlaveServiceConfig

    return (MasterServiceConfig if role == "master" else SlaveServiceConfig)()


def _config_default(role: str, table: str, key: str) -> str:
    """A service config's default for [table] key, as a user writes it."""
    from enum import Enum

    v = getattr(getattr(_default_config(role), table), key)
    if isinstance(v, Enum):
        v = v.value
    if isinstance(v, (tuple, list)):
        return ", ".join(map(str, v)) or "none"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _from_config(role: str, table: str, key: str, unit: str = "") -> str:
    return f"default: [{table}] {key} of the config, else {_config_default(role, table, key)}{unit}"


def parse_set(items: list[str] | None, tables: set[str]) -> dict[str, dict[str, Any]]:
    """`--set TABLE.KEY=VALUE` items as overrides ({table: {key: value}}), VALUE read as a
    TOML value (`--set link.loss=0.01`, `--set transport.connect='["tcp/..."]'`), else
    taken as a string. A malformed item or an unknown table is a `ConfigError`."""
    import tomllib

    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        name, eq, text = item.partition("=")
        table, dot, key = name.strip().partition(".")
        if not (eq and dot and table and key):
            raise ConfigError(f"{item}: expected TABLE.KEY=VALUE, e.g. link.delay_ms=50")
        if table not in tables:
            raise ConfigError(
                f"{item}: no table [{table}]; the tables are {', '.join(sorted(tables))}"
            )
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        out.setdefault(table, {})[key] = value
    return out


def _service_overrides(args: argparse.Namespace, role: str) -> dict[str, dict]:
    from bridge.services.config import MasterServiceConfig, SlaveServiceConfig

    kind = MasterServiceConfig if role == "master" else SlaveServiceConfig
    o: dict[str, dict] = {}
    for table, values in parse_set(
        getattr(args, "set", None), set(kind.__dataclass_fields__) | {"security"}
    ).items():
        o.setdefault(table, {}).update(values)
    for f in CONFIG_FLAGS:
        value = getattr(args, f.dest, None) if role in f.roles else None
        if value is not None:
            o.setdefault(f.table_of(role), {})[f.key] = value
    t = o.setdefault("transport", {})
    if args.mode is not None:
        t["mode"] = args.mode
    if args.listen:
        t["listen"] = list(args.listen)
    elif args.mode == "client":  # a client listens nowhere, whatever the file's listen says
        t["listen"] = []
    if args.connect:
        t["connect"] = list(args.connect)
    if getattr(args, "key", None):
        o.setdefault("pairing", {})["key_file"] = args.key
    o.setdefault("security", {}).update(security_overrides(args))
    return {k: v for k, v in o.items() if v}


SERVICE_FLAGS = {f.dest: f.flag for f in CONFIG_FLAGS} | {
    "mode": "--mode",
    "listen": "--listen",
    "connect": "--connect",
    "key": "--key",
    "tls_ca": "--tls-ca",
    "tls_cert": "--tls-cert",
    "tls_key": "--tls-key",
    "set": "--set",
}
"""The flags `_service_overrides` puts into a master or slave config (attribute: flag)."""


def refuse_real_drivers_without_key(cfg: Any, role: str, insecure: bool) -> None:
    """Real hardware is commanded only over authenticated messages, unless --insecure."""
    from bridge.wire.config import ConfigError

    drivers = [cfg.device.driver] if role == "master" else [cfg.robot.driver, cfg.sensor.driver]
    real = [d for d in drivers if d != "sim"]
    if real and not cfg.pairing.key_file and not insecure:
        raise ConfigError(
            f"the {role} drives real hardware ({', '.join(real)}) but has no pair key: set "
            f"[pairing] key_file or --key FILE (make one with `ammt key -o FILE`, the same "
            f"file on both hosts), or pass --insecure to run without message authentication"
        )


def refuse_open_endpoints(cfg: Any, role: str, insecure: bool) -> list[str]:
    """A service without a pair key or TLS stays on this host: a listen or connect
    endpoint off loopback is refused (`ConfigError`, exit 2) unless --insecure. Returns the
    warnings to log: listening on every interface without TLS (who can reach it)."""
    from bridge.net.transport import listens_everywhere, on_loopback
    from bridge.wire.config import ConfigError

    tc = cfg.transport
    tls = tc.security.enabled
    keyed = bool(cfg.pairing.key_file)
    open_eps = [ep for ep in (*tc.listen, *tc.connect) if not on_loopback(ep)]
    if open_eps and not (keyed or tls) and not insecure:
        raise ConfigError(
            f"the {role} would talk over {', '.join(open_eps)} with neither a pair key nor "
            "TLS, so anyone who reaches it could read, cut or take over the pair: give it a "
            "key (`ammt key -o FILE`, then --key FILE on both hosts) or certificates "
            "(`ammt certs init`, [security]), or pass --insecure"
        )
    warnings = []
    wide = [ep for ep in tc.listen if listens_everywhere(ep)]
    if wide and not tls:
        warnings.append(
            f"the {role} listens on every interface ({', '.join(wide)}) without TLS: any host "
            "that reaches this port can open a link to the pair"
            + (" (the pair key refuses what it sends)" if keyed else "")
        )
    if open_eps and not (keyed or tls):
        warnings.append(
            f"--insecure: the {role} talks over {', '.join(open_eps)} unauthenticated; anyone "
            "who reaches it can command the pair"
        )
    return warnings


def load_service_config(args: argparse.Namespace, role: str) -> Any:
    """The master or slave config of `-c` and the flags, checked (registry included) before
    anything starts; a bad value a flag gave names the flag."""
    from bridge.app import registry
    from bridge.services.config import MasterServiceConfig, SlaveServiceConfig

    kind = MasterServiceConfig if role == "master" else SlaveServiceConfig
    return check_flags(
        lambda ns: registry.load_config(kind, ns.config, _service_overrides(ns, role)),
        args,
        SERVICE_FLAGS,
    )


def service_config_of(role: str, argv: list[str]) -> Any:
    """The config `ammt <role> argv` runs with (`bridge.app.demo.check_demo` loads the
    demo's two services' with it). A `ConfigError` says "command line: ..." for arguments
    the parser refuses, "config: ..." (its detail unchanged) for a bad config."""
    import contextlib
    import io

    parser: argparse.ArgumentParser = Parser(prog="ammt")
    _add_service_parser(parser.add_subparsers(dest="command"), role)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = parser.parse_args([role, *argv])
    except SystemExit:
        last = (err.getvalue().strip().splitlines() or ["bad arguments"])[-1]
        raise ConfigError(f"command line: {last}") from None
    try:
        return load_service_config(args, role)
    except ConfigError as e:
        raise ConfigError(f"config: {e}", detail=e.detail) from None


def cmd_service(args: argparse.Namespace) -> int:
    """ammt master / ammt slave."""
    from bridge.app import registry
    from bridge.net.transport import TransportError
    from bridge.services.common import final_line, setup_logging, stop_on_signals, write_json
    from devices.interfaces import DeviceError

    role = args.command
    cfg = load_service_config(args, role)
    refuse_real_drivers_without_key(cfg, role, args.insecure)
    open_warnings = refuse_open_endpoints(cfg, role, args.insecure)
    log = setup_logging(role, args.verbose)
    for w in open_warnings:
        log.warning(w)  # each its own text: the repeat filter keys on it
    from bridge.services.memtrace import start_from_env

    start_from_env(role)  # AMMT_TRACEMALLOC=DIR: the memory-growth diagnostic
    stop = stop_on_signals()
    out = Path(args.out) if args.out else None
    if role == "master":
        from bridge.services.master import MasterService
    else:
        from bridge.services.slave import SlaveService
    from bridge.services.common import default_log_path

    log_path = None if args.no_log else Path(args.log) if args.log else default_log_path(role)
    ctx = registry.sim_context(cfg)
    service: MasterService | SlaveService
    if role == "master":
        # a partial, not a lambda: the servo process is spawned with it (pickled)
        service = MasterService(
            cfg, functools.partial(registry.make_haptic, cfg.device, ctx), out, log_path
        )
    else:
        service = SlaveService(
            cfg,
            functools.partial(registry.make_robot_and_sensor, cfg.robot, cfg.sensor, ctx),
            out,
            log_path,
        )
    if log_path is not None:
        log.info("recording to %s", log_path)
    try:
        try:
            summary = service.run(stop)
        finally:
            # the run is over and its outputs written: a signal now changes nothing (one
            # during the interpreter's teardown, when Python has put the default handler
            # back, killed a service that had "stopped cleanly": exit -2)
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, signal.SIG_IGN)
    except (TransportError, DeviceError, OSError) as e:
        print(f"ammt {role}: {e}", file=sys.stderr)
        _drop_empty_log(service, log_path, default_log=not args.log)
        if out is not None:
            try:
                write_json(out / "error.json", {"error": str(e)})
            except OSError:
                pass  # the output folder itself is what failed
        return 1
    end = service.end
    line = final_line(summary, end)
    if end is not None and end.clean:
        log.info("%s; metrics %s", line, json.dumps(summary.get("metrics", {})))
        return 0
    print(f"ammt {role}: {line}", file=sys.stderr)
    if out is not None:
        with contextlib.suppress(OSError):
            write_json(out / "error.json", {"error": line})
    return 1


def _drop_empty_log(service: Any, log_path: Path | None, default_log: bool) -> None:
    """A run that failed before a single message was logged leaves no MCAP file behind (nor
    the default runs/ folder, if it made it and nothing else is in it)."""
    rec = getattr(service, "rec", None)
    if log_path is None or rec is None or rec.written or not log_path.exists():
        return
    log_path.unlink()
    print(f"ammt: nothing was logged; removed {log_path}", file=sys.stderr)
    if default_log:
        with contextlib.suppress(OSError):
            log_path.parent.rmdir()  # only when empty


DEMO_FLAGS = {
    "scheme": ("scheme", "--scheme"),
    "delay_ms": ("delay_ms", "--delay-ms"),
    "task": ("task", "--task"),
    "duration": ("duration_s", "--duration"),
    "seed": ("seed", "--seed"),
    "master_rate": ("master_rate_hz", "--rate-hz"),
}
"""`ammt demo`'s flags that reach the master's and slave's configs: attribute, the
`run_demo` parameter it sets, the flag (errors name the one typed: `--master-rate` is an
alias of `--rate-hz`). `--env` reaches the slave only (see `cmd_demo`)."""

DEMO_SHARED_TABLES = ("transport", "link", "control", "sim", "watchdog", "pairing", "limits")
"""`ammt demo -c FILE`: the tables both services read from the one file; the others go to
the one service that has them ([master], [device], [subject]: the master; [slave], [robot],
[sensor], [standins]: the slave)."""

DEMO_FILE_KEYS = {
    "scheme": ("control", "scheme"),
    "delay_ms": ("link", "delay_ms"),
    "task": ("sim", "task"),
    "duration_s": ("master", "duration_s"),
    "seed": ("sim", "seed"),
    "master_rate_hz": ("master", "rate_hz"),
}
"""The `run_demo` parameters a `-c` file sets when their flag is not given (the demo passes
them to both services as flags, so the file's value is read out here): table and key."""


def split_demo_config(path: str) -> dict[str, dict[str, Any]]:
    """`ammt demo -c FILE` as the two services' config documents, {"master": doc, "slave":
    doc}: the shared tables (`DEMO_SHARED_TABLES`) to both, each role's own tables to it. A
    table neither service has, or [security] (the demo's --secure makes a certificate per
    role; one file cannot hold both), is a `ConfigError` naming it."""
    from bridge.services.config import MasterServiceConfig, SlaveServiceConfig
    from bridge.wire.config import load_toml

    doc = load_toml(path)
    fields = {
        "master": set(MasterServiceConfig.__dataclass_fields__),
        "slave": set(SlaveServiceConfig.__dataclass_fields__),
    }
    allowed = sorted(fields["master"] | fields["slave"])
    if "security" in doc:
        raise ConfigError(
            f"{path}: [security] is not for `ammt demo -c` (each role needs its own "
            "certificate): use --secure, or --master-config and --slave-config"
        )
    unknown = sorted(set(doc) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{path}: unknown table(s) {', '.join(unknown)}; allowed: {', '.join(allowed)}"
        )
    for name, v in doc.items():
        if not isinstance(v, dict):
            raise ConfigError(f"{path}: {name} = {v!r}: must be a table")
    return {role: {k: v for k, v in doc.items() if k in fields[role]} for role in fields}


@contextlib.contextmanager
def demo_role_configs(path: str, where: Path) -> Any:
    """Write the two services' configs of `ammt demo -c path` into `where`
    (master-config.toml, slave-config.toml) and check each as its service will load it
    (the file's values, none of the flags): yields {"master_config": ..., "slave_config":
    ..., **the run_demo parameters the file sets}. A `ConfigError` from a written file is
    raised naming `path`, the file the user typed."""
    from bridge.app import registry
    from bridge.app.demo import toml_dumps
    from bridge.services.config import MasterServiceConfig, SlaveServiceConfig

    docs = split_demo_config(path)
    kw: dict[str, Any] = {}
    written = {role: where / f"{role}-config.toml" for role in docs}
    for role, doc in docs.items():
        written[role].write_text(
            f"# the {role}'s tables of {path} (written by ammt demo -c)\n" + toml_dumps(doc)
        )
    try:
        for role, kind in (("master", MasterServiceConfig), ("slave", SlaveServiceConfig)):
            registry.load_config(kind, str(written[role]))
        for param, (table, key) in DEMO_FILE_KEYS.items():
            role = "master" if table == "master" else "slave"
            if key in docs[role].get(table, {}):
                kw[param] = docs[role][table][key]
        yield {
            "master_config": str(written["master"]),
            "slave_config": str(written["slave"]),
            **kw,
        }
    except ConfigError as e:
        msg, detail = str(e), e.detail
        for f in written.values():
            msg, detail = msg.replace(str(f), path), detail.replace(str(f), path)
        raise ConfigError(msg, detail=detail) from None


def cmd_demo(args: argparse.Namespace) -> int:
    import tempfile

    from bridge.app.demo import check_demo, run_demo

    if args.config and (args.master_config or args.slave_config):
        raise ConfigError(
            "argument -c/--config: not with --master-config or --slave-config (one file for "
            "both services, or one per service)"
        )
    for dest in ("config", "master_config", "slave_config"):  # a file that is not there
        path = getattr(args, dest)
        if path is not None and not Path(path).is_file():
            flag = "-c/--config" if dest == "config" else "--" + dest.replace("_", "-")
            raise ConfigError(f"argument {flag}: config file not found: {path}")

    def demo_kwargs(ns: argparse.Namespace, files: dict[str, Any]) -> dict[str, Any]:
        """run_demo's parameters: a flag given, else the -c file's value, else (unset by
        `check_flags` or never typed) run_demo's default."""
        kw: dict[str, Any] = {
            "master_config": ns.master_config,
            "slave_config": ns.slave_config,
            **files,
        }
        kw.update(
            (param, getattr(ns, dest))
            for dest, (param, _) in DEMO_FLAGS.items()
            if getattr(ns, dest) is not None
        )
        if getattr(ns, "env", None) is not None:
            kw["extra_slave"] = ["--env", ns.env]
        return kw

    flags = {dest: typed_flag(args, dest, flag) for dest, (_, flag) in DEMO_FLAGS.items()}
    flags["env"] = "--env"

    def check(files: dict[str, Any]) -> None:
        """Both services' configs, as the two processes will load them, before either
        starts."""
        check_flags(
            lambda ns: check_demo(**demo_kwargs(ns, files), service_config=service_config_of),
            args,
            flags,
        )

    if args.config:
        with (
            tempfile.TemporaryDirectory(prefix="ammt-demo-") as tmp,
            demo_role_configs(args.config, Path(tmp)) as files,
        ):
            check(files)  # an error names args.config, not the copies (demo_role_configs)
    else:
        check({})
    say = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    with output_dir("demo", args.out, args.force) as out:
        files = {}
        if args.config:
            with demo_role_configs(args.config, out) as files:
                pass
        try:
            rc, summary = run_demo(
                out,
                **demo_kwargs(args, files),
                secure=args.secure,
                say=say,
                progress=not args.json and sys.stderr.isatty(),
                service_config=service_config_of,
            )
        except BaseException:  # nothing ran: the copies go, and with them the empty OUT
            for key in ("master_config", "slave_config"):
                if key in files:
                    Path(files[key]).unlink(missing_ok=True)
            raise
    if rc != 0:
        remove_if_empty(out)
    summary = {**summary, "output": str(out)} if summary else summary
    if args.json:
        print(json.dumps(summary or {"error": f"the demo failed (exit {rc}); see {out}"}))
    elif summary:
        from bridge.app.demo import closing_lines

        width = max(map(len, summary))
        for k, v in summary.items():
            print(f"  {k:{width}s} {v}")
        print(f"logs and series in {out}", file=sys.stderr)
        for line in closing_lines(summary):  # the timing verdict last
            print(line, file=sys.stderr)
    if rc != 0:
        print(f"ammt demo: failed (exit {rc}); the services' logs are in {out}", file=sys.stderr)
    return rc


def cmd_query(args: argparse.Namespace) -> int:
    """ammt status / ammt link: ask running services (or routers) over Zenoh.

    One role prints its JSON answer; `all` (or `*`) asks every role with one wildcard query
    and prints {role: answer}; `router` (status only) prints {name: answer} of every router
    reachable. Exit 0 when every role asked answered, 1 when one did not, 2 on an error
    reply (a refused link setting)."""
    from bridge.net.router import ROUTER_STATUS_QUERY
    from bridge.net.transport import (
        TransportError,
        open_session,
        parse_link_query,
        query_control,
        query_json,
    )
    from bridge.wire.control import ControlAuth

    what = "status" if args.command == "status" else "link"
    tc = tool_transport(args, args.pair)
    secret = tool_key(args)
    control = None if secret is None else ControlAuth(secret, args.pair)
    params = ""
    if what == "link" and args.settings:
        try:
            parse_link_query(";".join(args.settings), None)  # fail here, not in the service
        except ValueError as e:
            raise ConfigError(str(e)) from None
        params = "?" + ";".join(args.settings)  # sealed in the body with a key
    root = f"ammt/{args.pair}"
    if args.role == "router":
        key = ROUTER_STATUS_QUERY
    elif args.role in WILDCARDS:
        key = f"{root}/*/{what}"
    else:
        key = f"{root}/{args.role}/{what}"
    try:
        session = open_session(tc)
    except TransportError as e:
        print(f"ammt {what}: {e}", file=sys.stderr)
        return 1
    try:
        if args.role == "router":
            replies = query_json(session, key, timeout=args.timeout)
        else:
            replies = query_control(session, key + params, what, control, timeout=args.timeout)
    finally:
        session.close()
    errors = [v.get("error", v) if isinstance(v, dict) else v for _, ok, v in replies if not ok]
    answers = {k: v for k, ok, v in replies if ok and k is not None}
    for err in errors:
        print(f"ammt {what}: {err}", file=sys.stderr)
    if args.role in ALL_ROLES:
        if key in answers:
            print(json.dumps(answers[key], indent=2))
            return 2 if errors else 0
        if errors:
            return 2
        print(
            f"ammt {what}: no {args.role} answered on {key} within {args.timeout:g} s "
            "(a service takes a few seconds after it starts to pair and appear: retry, "
            "or give it longer with --timeout)",
            file=sys.stderr,
        )
        return 1
    if args.role == "router":  # ammt/@router/<name>/status
        by_name = {k.split("/")[2]: v for k, v in answers.items()}
        if not by_name:
            print(f"ammt status: no router answered on {key}", file=sys.stderr)
            return 1
        print(json.dumps(by_name, indent=2))
        return 0
    roles = {
        role: answers[f"{root}/{role}/{what}"]
        for role in ALL_ROLES
        if f"{root}/{role}/{what}" in answers
    }
    if roles:
        print(json.dumps(roles, indent=2))
    missing = [r for r in ALL_ROLES if r not in roles]
    for r in missing:
        print(f"ammt {what}: no {r} answered on {root}/{r}/{what}", file=sys.stderr)
    return 2 if errors else 1 if missing else 0


def cmd_standins(args: argparse.Namespace) -> int:
    from bridge.app.registry import load_config
    from bridge.services.common import setup_logging, stop_on_signals
    from bridge.services.config import STANDIN_RT_PRIORITY, SlaveServiceConfig
    from bridge.services.realtime import start_realtime_threads
    from devices.fri.driver import DEFAULT_PORT as FRI_PORT
    from devices.fri.driver import FRIRobot
    from devices.netft import RDT_PORT, NetFTSensor
    from sim_backends.standins.runner import SlaveStandins

    def load(ns: argparse.Namespace) -> SlaveServiceConfig:
        sim = {k: getattr(ns, k) for k in ("env", "task", "seed") if getattr(ns, k) is not None}
        return load_config(SlaveServiceConfig, ns.config, {"sim": sim})

    cfg = check_flags(load, args, {"env": "--env", "task": "--task", "seed": "--seed"})
    log = setup_logging("standins")
    ro, so, st = cfg.robot.options, cfg.sensor.options, cfg.standins
    if cfg.robot.driver != "fri" or cfg.sensor.driver != "netft":
        raise ConfigError(
            f'{args.config}: the stand-ins are for [robot] driver = "fri" and '
            f'[sensor] driver = "netft" (got {cfg.robot.driver}, '
            f"{cfg.sensor.driver})"
        )
    stop = stop_on_signals()
    # what the slave's fri and netft drivers will use: the table's values, else the drivers'
    fri_port = ro.get("port", FRI_PORT)
    # the simulated controller sends from the address and port the driver accepts (its
    # controller_host and controller_port) to where the driver listens (bind_host:port)
    fri_client = ro.get("bind_host", driver_default(FRIRobot, "bind_host"))
    fri_controller = ro.get("controller_host", driver_default(FRIRobot, "controller_host"))
    fri_controller_port = ro.get("controller_port") or fri_port
    try:
        send_period_ms = int(
            st.get("send_period_ms", driver_default(SlaveStandins, "send_period_ms"))
        )
        hw = SlaveStandins(
            env=cfg.sim.env,
            task=cfg.sim.task,
            seed=cfg.sim.seed,
            fri_port=fri_port,
            fri_client_host=fri_client,
            fri_controller_host=fri_controller,
            fri_controller_port=fri_controller_port,
            netft_port=so.get("port", RDT_PORT),
            send_period_ms=send_period_ms,
            model=ro.get("model", driver_default(FRIRobot, "model")),
            tool=ro.get("tool", driver_default(FRIRobot, "tool")),
            origin=ro.get("origin", driver_default(FRIRobot, "origin")),
            noise_std=float(st.get("noise_std", driver_default(SlaveStandins, "noise_std"))),
            # the simulated sensor is the one the [sensor] table describes: its calibration,
            # its mounting on the flange and the tool on it
            **{
                k: so.get(k, driver_default(NetFTSensor, k))
                for k in (
                    "counts_per_force",
                    "counts_per_torque",
                    "mount_rpy_deg",
                    "mount_offset",
                    "tool_mass",
                    "tool_com",
                    "gravity",
                )
            },
        )
        # their threads at SCHED_FIFO: the machine's load must not starve the simulated
        # hardware, whose real counterpart has processors of its own
        try:
            sched = start_realtime_threads(
                hw.start, int(st.get("rt_priority", STANDIN_RT_PRIORITY))
            )
        except BaseException:
            hw.close()  # a stand-in that did start stops (its thread at FIFO among them)
            raise
    except (OSError, ValueError) as e:
        print(f"ammt standins: {e}", file=sys.stderr)
        return 1
    try:
        p = hw.tool_world()
        log.info("threads: %s", sched)
        log.info(
            "ready: FRI controller on %s:%d sending to %s:%d every %d ms, Net F/T on "
            "127.0.0.1:%d, %s object; tool at (%.4f, %.4f, %.4f) m",
            fri_controller,
            hw.fri.port,
            fri_client,
            fri_port,
            send_period_ms,
            hw.netft.port,
            cfg.sim.env,
            *p,
        )
        while not stop.is_set():
            stop.wait(0.2)
    finally:
        hw.close()
    f = hw.fri
    log.info(
        "FRI stand-in: %d answers (%d late), %d commands applied, %d protocol violations; "
        "session %s, quality %s",
        f.received,
        f.late,
        f.applied,
        f.violation_count,
        f.state.name,
        f.quality.name,
    )
    log.info("stopped")
    return 0


def _add_service_parser(sub: Subparsers, role: str) -> None:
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
    p = sub.add_parser(
        role,
        help=f"run the {role} service",
        description=desc
        + (
            f" Config: TOML (configs/{role}.toml shows every key); flags override it. "
            "Exit 0 on a clean stop, 1 on a device or transport failure, 2 on a bad config."
        ),
    )
    p.add_argument(
        "-c",
        "--config",
        help=f"TOML config, configs/{role}.toml shows every key (default: none, the built-in "
        "defaults)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="TABLE.KEY=VALUE",
        help="set any config key, VALUE in TOML (repeatable; over the file, under the flags "
        "below; default: none), e.g. --set link.loss=0.01 --set watchdog.timeout_ms=100",
    )
    add_zenoh_args(
        p,
        f"Zenoh endpoint of the {other} or a router (repeatable; "
        + _from_config(role, "transport", "connect")
        + ")",
        mode_default=_from_config(role, "transport", "mode").removeprefix("default: "),
        listen_default=_from_config(role, "transport", "listen").removeprefix("default: "),
    )
    for f in CONFIG_FLAGS:
        if role in f.roles:
            p.add_argument(
                f.flag,
                dest=f.dest,
                help=f"{f.help} ({_from_config(role, f.table_of(role), f.key, f.unit)})",
                **f.kw,
            )
    add_output_dir_arg(
        p, "none; given, series.csv and summary.json are written there at exit", force=False
    )
    p.add_argument("--log", help=f"MCAP log of every exchange (default runs/{role}-<time>.mcap)")
    p.add_argument("--no-log", action="store_true", help="do not record")
    p.add_argument(
        "--key",
        metavar="FILE",
        help="pair key file (64 hex digits; `ammt key -o FILE`): every message then carries "
        "a MAC and unauthenticated ones are dropped; sets [pairing] key_file (default: the "
        "config's [pairing] key_file, else none: unauthenticated, with a warning)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow real drivers, and endpoints off this host, without a pair key or TLS "
        "(no authentication)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG (default INFO)")
    p.set_defaults(func=cmd_service)


def cmd_key(args: argparse.Namespace) -> int:
    """ammt key -o FILE: a fresh pair key."""
    from bridge.wire.auth import generate_key
    from bridge.wire.config import ConfigError

    path = Path(args.output)
    if path.exists() and not args.force:
        raise ConfigError(
            f"{path} exists: pass --force to replace it (both sides need the new one)"
        )
    generate_key(path)
    print(
        f"wrote a pair key to {path} (readable by you only); give both sides the same file",
        file=sys.stderr,
    )
    return 0


def _add_query_parsers(sub: Subparsers) -> None:
    roles_help = (
        "master, slave, or all (also '*': every role, one wildcard query, printed as "
        "{role: answer})"
    )
    for name, helptext in (
        ("status", "print a running service's status (JSON)"),
        ("link", "show or change a running service's egress link shim"),
    ):
        common = (
            " It connects as a Zenoh client to --connect: the slave's listening endpoint "
            "(peer set-up) or a router's (`ammt router`); either routes every service's "
            "answer to its clients. Exit 0 when every role asked answered, 1 when one did "
            "not, 2 on an error reply."
        )
        q = sub.add_parser(
            name,
            help=helptext,
            description=helptext + ". Settings are "
            "KEY=VALUE: delay_ms, jitter_ms, jitter_dist, jitter_corr, loss, "
            "loss_corr, duplicate, reorder, rate_kbps; without any, the current ones." + common
            if name == "link"
            else helptext + "; `router`: every reachable `ammt router`'s status." + common,
        )
        if name == "link":
            q.add_argument("role", choices=[*ALL_ROLES, *WILDCARDS], help=roles_help)
            q.add_argument(
                "settings",
                nargs="*",
                metavar="KEY=VALUE",
                help="link settings to change (delay_ms=100 loss=0.01 ...); none: print them",
            )
        else:
            q.add_argument(
                "role", choices=[*ALL_ROLES, *WILDCARDS, "router"], help=roles_help + ", router"
            )
        q.add_argument("--pair", default="demo", help="the pair to ask (default demo)")
        q.add_argument(
            "--connect",
            action="append",
            metavar="ENDPOINT",
            help=f"the slave's or a router's Zenoh endpoint (default {DEFAULT_TOOL_ENDPOINT})",
        )
        add_mode_arg(q, TOOL_MODE_DEFAULT.partition(";")[0])
        q.add_argument(
            "--timeout",
            type=finite_float(0.0, 600.0, lo_open=True, of="seconds"),
            default=2.0,
            help="seconds to wait for the answers (default 2)",
        )
        q.add_argument(
            "--key",
            metavar="FILE",
            help="the pair key file of a keyed pair (`ammt key -o FILE`): the query is "
            "sealed with it and only answers sealed with it are taken (default: none, for "
            "an unkeyed pair)",
        )
        add_security_args(q)
        q.set_defaults(func=cmd_query)


def add_parsers(sub: Subparsers) -> None:
    """ammt master, slave, status, link, key."""
    _add_service_parser(sub, "master")
    _add_service_parser(sub, "slave")
    _add_query_parsers(sub)
    k = sub.add_parser(
        "key",
        help="make a pair key (message authentication)",
        description="Write 32 random bytes as hex to FILE, readable by its owner only. Give "
        "master and slave the same file ([pairing] key_file or --key): every message then "
        "carries an HMAC-SHA256 MAC and unauthenticated ones are dropped.",
    )
    k.add_argument("-o", "--output", required=True, metavar="FILE", help="the key file to write")
    k.add_argument("--force", action="store_true", help="replace an existing file")
    k.set_defaults(func=cmd_key)


def add_demo_parsers(sub: Subparsers) -> None:
    """ammt standins, demo (registered after the log and devices commands, where `ammt
    --help` has always listed them)."""
    si = sub.add_parser(
        "standins",
        help="FRI and Net F/T stand-ins for a slave config's real drivers",
        description="Run a simulated KUKA controller (FRI, UDP) and a simulated ATI Net F/T "
        "(RDT, UDP) on 127.0.0.1, sharing one simulated object, for a slave config "
        "whose [robot] is fri and [sensor] is netft (configs/slave-sim-fri.toml). "
        "Ports, model, tool and origin come from those tables; the object from "
        "[sim]. Runs until SIGINT.",
    )
    si.add_argument("-c", "--config", required=True, help="the slave's TOML config")
    si.add_argument(
        "--env",
        choices=list(ENVIRONMENTS),
        help="the simulated object (default: the config's [sim])",
    )
    si.add_argument(
        "--task", choices=list(TASKS), help="the task (default: the config's [sim], else press)"
    )
    si.add_argument(
        "--seed",
        type=integer(),
        help="the simulated object's noise, >= 0 (default: the config's [sim], else 0)",
    )
    si.set_defaults(func=cmd_standins)

    d = sub.add_parser(
        "demo",
        help="master and slave as two processes over Zenoh on loopback",
        description="The main job: start `ammt slave` and `ammt master` as two processes with "
        "the simulated drivers on 127.0.0.1 (a free port, a fresh pair name), a "
        "one-way delay on each side's link shim, the virtual operator doing the "
        "task; then print a summary (stability, e_em, e_te, force jumps, measured "
        "delays, loop timing, rejects, watchdog events). Exit 0 when both "
        "services ran and stopped cleanly.",
    )
    d.add_argument(
        "-c",
        "--config",
        metavar="FILE",
        help="one TOML config for both services: the tables of configs/master.toml and "
        "configs/slave.toml in one file; [transport], [link], [control], [sim], [watchdog], "
        "[pairing] and [limits] go to both, [master], [device] and [subject] to the master, "
        "[slave], [robot], [sensor] and [standins] to the slave (written as OUT/master-"
        "config.toml and OUT/slave-config.toml); flags override it, and it overrides the "
        "demo's defaults. Not with --master-config/--slave-config",
    )
    d.add_argument(
        "--scheme",
        choices=[m.value for m in Scheme],
        help="control scheme of both services (default adaptive)",
    )
    d.add_argument(
        "--delay-ms",
        dest="delay_ms",
        type=finite_float(of="ms"),
        help="one-way delay each direction, ms, 0 to 60000 (default 50)",
    )
    d.add_argument("--task", choices=list(TASKS), help="the operator's task (default press)")
    d.add_argument(
        "--duration",
        type=finite_float(of="seconds"),
        help="longest the master runs, seconds; it stops earlier when the operator is "
        "done (the press takes about 12 s) (default 20)",
    )
    d.add_argument("--seed", type=integer(), help="virtual subject, >= 0 (default 0)")
    d.add_argument(
        "--rate-hz",
        "--master-rate",
        dest="master_rate",
        metavar="HZ",
        action=TypedFlag,
        type=finite_float(of="Hz"),
        help="the master's loop rate, Hz, 1 to 4000 (default 1000; as `ammt master "
        "--rate-hz`); --master-rate is an alias",
    )
    d.add_argument(
        "--env",
        choices=list(ENVIRONMENTS),
        help="the slave's simulated object (default quadratic, as `ammt slave --env`)",
    )
    d.add_argument(
        "--master-config", help="TOML config for the master, flags still apply (default: none)"
    )
    d.add_argument(
        "--slave-config", help="TOML config for the slave, flags still apply (default: none)"
    )
    add_output_dir_arg(
        d,
        'a new runs/demo-<date>-<time>-<pid>[-n], printed on stderr and in the JSON as "output"; '
        "it gets the logs, series and summaries",
    )
    d.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    d.add_argument(
        "--secure",
        action="store_true",
        help="mutual TLS with access control: a fresh CA and certificates in OUT/certs "
        "(as `ammt certs init`), the link tls/127.0.0.1",
    )
    d.set_defaults(func=cmd_demo)
