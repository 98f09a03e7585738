"""What the command groups of the `ammt` command line share."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, TypeVar

from bridge.wire.config import ConfigError, describe_range, show

if TYPE_CHECKING:
    from typing import TypeAlias

    # what `ArgumentParser.add_subparsers()` returns; each group adds its commands to it
    Subparsers: TypeAlias = argparse._SubParsersAction[argparse.ArgumentParser]


def default_out(kind: str) -> Path:
    """The default output directory of a run: runs/<kind>-<time>-<pid> (not created; see
    `output_dir`, which makes it unique among runs started in the same second)."""
    return Path("runs") / f"{kind}-{stamp()}-{os.getpid()}"


def make_unique_dir(base: Path) -> Path:
    """Create `base`, or `base-2`, `base-3`, ... the first that does not exist yet (an
    exclusive mkdir: two runs never get the same directory)."""
    base.parent.mkdir(parents=True, exist_ok=True)
    n = 1
    while True:
        path = base if n == 1 else base.with_name(f"{base.name}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            n += 1
            continue
        return path


def refuse_existing(given: str | os.PathLike[str], force: bool, directory: bool) -> None:
    """The one rule for explicit outputs: a default path never overwrites anything (it is
    made unique), and a path given with -o that is already there (a file; for a directory,
    one that holds anything) is refused in one line, exit 2, unless --force."""
    path = Path(given)
    if directory:
        if path.exists() and not path.is_dir():
            raise ConfigError(f"-o {path}: is a file, not a directory")
        if force or not path.is_dir() or not any(path.iterdir()):
            return
        raise ConfigError(
            f"-o {path}: the directory exists and is not empty; pass --force to write into "
            "it, or name a new one"
        )
    if path.is_dir():
        raise ConfigError(f"-o {path}: is a directory, not a file")
    if path.exists() and not force:
        raise ConfigError(f"-o {path}: the file exists; pass --force to replace it")


@contextlib.contextmanager
def written_then_renamed(final: Path) -> Iterator[Path]:
    """The path to write `final` at: a hidden sibling, renamed onto `final` when the block
    ends, removed when it raises (Ctrl-C too), so that a cut-off file never sits under the
    final name (a cut-off MCAP does not open in Foxglove, and nothing says why)."""
    tmp = final.with_name(f".{final.name}.part-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def output_dir(
    kind: str, given: str | os.PathLike[str] | None, force: bool = False
) -> Iterator[Path]:
    """The output directory of a run: `given` (-o/--output; see `refuse_existing`), else a
    fresh runs/<kind>-<time>-<pid>[-n]; printed on stderr ("ammt: output in DIR"), also
    with --json. When the run raises, a directory this made is removed again if the run
    left it empty (`remove_if_empty`), so a failed run leaves no empty directories behind."""
    if given:
        refuse_existing(given, force, directory=True)
    path = Path(given) if given else default_out(kind)
    # the directories this makes (the run's, and its parents that are not there yet)
    made = [d for d in (path, *path.parents) if not d.exists()]
    if given:
        path.mkdir(parents=True, exist_ok=True)
    else:
        path = make_unique_dir(path)
        made.append(path)
    print(f"ammt: output in {path}", file=sys.stderr, flush=True)
    try:
        yield path
    except BaseException:
        if path in made:
            remove_if_empty(path)
            for d in made:  # runs/, when this made it and it is empty now
                with contextlib.suppress(OSError):
                    d.rmdir()
        raise


def unique_file(base: Path) -> Path:
    """`base`, or `base-2`, `base-3`, ... (before the suffix) the first that does not
    exist: a default output file is never one that is there already. Not created; the pid
    or time in the default names keeps two processes apart."""
    n = 1
    while True:
        path = base if n == 1 else base.with_name(f"{base.stem}-{n}{base.suffix}")
        if not path.exists():
            return path
        n += 1


def output_file(given: str | os.PathLike[str] | None, default: Path, force: bool = False) -> Path:
    """The output file of a command: `given` (-o/--output; see `refuse_existing`), else
    `unique_file(default)` (nothing is created here: whoever writes it makes its directory,
    so a command that fails first leaves nothing behind); printed on stderr ("ammt: output
    in FILE")."""
    if given:
        refuse_existing(given, force, directory=False)
    path = Path(given) if given else unique_file(default)
    print(f"ammt: output in {path}", file=sys.stderr, flush=True)
    return path


def tool_key(args: argparse.Namespace) -> bytes | None:
    """The pair key a tool's `--key FILE` names (None without it); a file that cannot be
    used is a `ConfigError` naming the flag."""
    path = getattr(args, "key", None)
    if not path:
        return None
    from bridge.wire.auth import PairKeyError, load_key

    try:
        return load_key(path)
    except PairKeyError as e:
        raise ConfigError(f"argument --key: {e}") from None


def stamp() -> str:
    """The time part of default output names: <date>-<time>, local time."""
    return time.strftime("%Y%m%d-%H%M%S")


def remove_if_empty(path: Path) -> None:
    """Remove `path` if it holds nothing but empty directories and empty files (what a run
    that failed early leaves: an empty MCAP log, an empty folder)."""
    if not path.is_dir():
        return
    for f in path.rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            return
    shutil.rmtree(path, ignore_errors=True)


class TypedFlag(argparse.Action):
    """An argparse `store` action that remembers which of its option strings the user typed
    (in `args._typed[dest]`), so an error can name `--master-rate` or `--rate-hz`, whichever
    was given."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: object,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)
        typed = dict(getattr(namespace, "_typed", {}))
        typed[self.dest] = option_string or self.dest
        namespace._typed = typed


def typed_flag(args: argparse.Namespace, dest: str, default: str) -> str:
    """The option string the user typed for `dest` (`TypedFlag`), else `default`."""
    return str(getattr(args, "_typed", {}).get(dest, default))


def comma_list(values: list[str] | str | None) -> list[str] | None:
    """A list flag given as `a,b`, `a b` or `a, b` (nargs="+"): the names, in order."""
    if values is None:
        return None
    if isinstance(values, str):
        values = [values]
    return [x.strip() for v in values for x in v.split(",") if x.strip()]


MAX_JOBS = 1024


def add_output_dir_arg(p: argparse.ArgumentParser, default: str, force: bool = True) -> None:
    """`-o/--output DIR` (alias `--out`, into `args.out`); `default` says what happens
    without; `force`: and `--force` (`refuse_existing`)."""
    p.add_argument(
        "-o",
        "--output",
        "--out",
        dest="out",
        metavar="DIR",
        help=f"output directory (default {default}); --out is an alias"
        + ("; one that exists and is not empty is refused without --force" if force else ""),
    )
    if force:
        add_force_arg(p, "write into an -o directory that is not empty")


def add_force_arg(p: argparse.ArgumentParser, what: str) -> None:
    """`--force`: what an explicit output that exists may then be (`refuse_existing`)."""
    p.add_argument("--force", action="store_true", help=f"{what} (default: refuse it)")


def add_jobs_arg(p: argparse.ArgumentParser) -> None:
    """`--jobs N` for the experiments' process pool (`bridge.sim.pool.map_runs`)."""
    p.add_argument(
        "--jobs",
        type=integer(1, MAX_JOBS),
        help="worker processes (default: every core this process may use; 1: no pool)",
    )


def delays_flag(values: list[str] | None, example: str) -> tuple[float, ...] | None:
    """`--delays` of the experiments: one-way delays in ms, 0 to 10000, comma- or
    space-separated, none twice (None when the flag is absent). ConfigError (exit 2) names
    the flag; `example` is a valid value for the message, like "1,25,50,100"."""
    from bridge.wire.config import check_number

    names = comma_list(values)
    if names is None:
        return None
    if not names:
        raise ConfigError("argument --delays: no delay given")
    out = []
    for x in names:
        try:
            v = float(x)
            check_number("delay", v, 0.0, 10_000.0, unit="ms")
        except ValueError:
            raise ConfigError(
                f"argument --delays: {x!r}: expected delays in ms from 0 to 10000, "
                f"like {example} or {example.replace(',', ' ')}"
            ) from None
        out.append(v)
    if len(set(out)) != len(out):
        raise ConfigError(f"argument --delays: {' '.join(values or [])!r}: a delay is given twice")
    return tuple(out)


def names_flag(
    flag: str, values: list[str] | None, allowed: Sequence[str], what: str
) -> tuple[str, ...] | None:
    """A comma- or space-separated list of `what`s from `allowed`, none twice (None when the
    flag is absent), like the experiments' `--schemes`. ConfigError (exit 2) names `flag`."""
    names = comma_list(values)
    if names is None:
        return None
    if not names:
        raise ConfigError(f"argument {flag}: no {what} given")
    bad = [x for x in names if x not in allowed]
    if bad:
        raise ConfigError(
            f"argument {flag}: unknown {', '.join(bad)}; allowed: {', '.join(allowed)}"
        )
    if len(set(names)) != len(names):
        raise ConfigError(f"argument {flag}: {','.join(names)}: a {what} is given twice")
    return tuple(names)


MODES = ("peer", "client", "router")
"""Zenoh's session modes, the choices of every command's --mode."""

TOOL_MODE_DEFAULT = (
    "client of --connect (a peer sees only what it is connected to; a client gets every "
    "answer its router or peer routes); peer with --listen only"
)
"""What the tools (status, link, record, replay) take when --mode is not given."""


def add_mode_arg(p: argparse.ArgumentParser, default: str) -> None:
    """--mode: one set of choices everywhere; `default` says what happens without it."""
    p.add_argument("--mode", choices=MODES, help=f"Zenoh session mode (default: {default})")


def add_zenoh_args(
    p: argparse.ArgumentParser,
    connect_help: str,
    mode_default: str = TOOL_MODE_DEFAULT,
    listen_default: str = "none",
) -> None:
    """--connect, --listen and --mode, shared by the services, record and replay."""
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help=connect_help)
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default: "
        f"{listen_default})",
    )
    add_mode_arg(p, mode_default)
    add_security_args(p)


def add_security_args(p: argparse.ArgumentParser) -> None:
    """--tls-ca, --tls-cert, --tls-key: mutual TLS and access control (replacing the
    config's [security] table; files from `ammt certs init`)."""
    g = p.add_argument_group(
        "security",
        "mutual TLS with access control by certificate (all three together; make them with "
        "`ammt certs init`); every endpoint is then tls/HOST:PORT",
    )
    none = "default: the config's [security] table, else no TLS"
    g.add_argument("--tls-ca", metavar="FILE", help=f"the CA certificate, ca.pem ({none})")
    g.add_argument(
        "--tls-cert",
        metavar="FILE",
        help=f"this process's certificate, master.pem, ... ({none})",
    )
    g.add_argument("--tls-key", metavar="FILE", help=f"its private key, master.key, ... ({none})")


def security_overrides(args: argparse.Namespace) -> dict[str, str]:
    """The [security] keys the flags give ({} without any)."""
    given = {k: getattr(args, f"tls_{k}", None) for k in ("ca", "cert", "key")}
    return {k: v for k, v in given.items() if v}


def _quote(s: str) -> str:
    return s if s and s.isprintable() and " " not in s and len(s) <= 40 else show(s)


def finite_float(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    of: str | None = None,
) -> Callable[[str], float]:
    """An argparse `type=`: a finite float in the range (None: no bound on that side), else
    "argument --duration: must be a finite number of seconds >= 0, got nan" and exit 2.

    Flags that set a config key take no range here: the config's dataclass checks the value
    (`check_flags` names the flag), so a flag and its key have one range."""
    allowed = describe_range(lo, hi, lo_open=lo_open, hi_open=hi_open, of=of)

    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            v = math.nan
        ok = math.isfinite(v)
        if ok and lo is not None:
            ok = v > lo if lo_open else v >= lo
        if ok and hi is not None:
            ok = v < hi if hi_open else v <= hi
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {_quote(s)}")
        return v

    parse.__name__ = "finite_float"
    return parse


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse `type=`: an integer in [lo, hi] (None: no bound on that side)."""
    allowed = describe_range(lo, hi, integer=True)

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {_quote(s)}") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {_quote(s)}")
        return v

    parse.__name__ = "integer"
    return parse


T = TypeVar("T")


def check_flags(
    load: Callable[[argparse.Namespace], T], args: argparse.Namespace, flags: dict[str, str]
) -> T:
    """`load(args)` (a config from the files and the flags), naming the flag when the flags
    make it fail: `flags` maps an attribute of `args` to its flag ("rate_hz": "--rate-hz").

    On a `ConfigError`, the config without the flags is tried first: its own error is the one
    to fix. Then each given flag alone (the others unset): the first that fails on its own is
    named, "argument --rate-hz: rate_hz = 9000.0: must be ...". Otherwise the flags only fail
    together, and the error says which were given."""
    try:
        return load(args)
    except ConfigError as e:
        first = e
    given = [dest for dest in flags if getattr(args, dest, None) is not None]
    if not given:
        raise first

    def only(keep: set[str]) -> argparse.Namespace:
        ns = argparse.Namespace(**vars(args))
        for dest in given:
            if dest not in keep:
                setattr(ns, dest, None)
        return ns

    load(only(set()))  # raises the config's own error, if it has one
    for dest in given:
        try:
            load(only({dest}))
        except ConfigError as e:
            raise ConfigError(f"argument {flags[dest]}: {e.detail}", detail=e.detail) from None
    names = ", ".join(flags[d] for d in given)
    raise ConfigError(f"{first} (with {names})", detail=first.detail) from None


DEFAULT_TOOL_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where `ammt status`, `link`, `record` and `replay` connect unless told: the README's slave
(peer set-up) or router on this machine."""
ALL_ROLES = ("master", "slave")
WILDCARDS = ("all", "*")


def tool_transport(args: argparse.Namespace, pair: str = "demo") -> Any:
    """The `TransportConfig` of a tool (status, link, record, replay): a client of the
    --connect endpoint (the slave's or a router's), or what --mode and --listen say; a bad
    value is a `ConfigError`."""
    from bridge.net.security import SecurityConfig
    from bridge.net.transport import TOOL_MODE, TransportConfig

    listen = tuple(getattr(args, "listen", None) or ())
    mode = args.mode or ("peer" if listen else TOOL_MODE)
    connect = tuple(args.connect or (() if listen else (DEFAULT_TOOL_ENDPOINT,)))
    try:
        o = security_overrides(args)
        sec = SecurityConfig(o.get("ca", ""), o.get("cert", ""), o.get("key", ""))
        return TransportConfig(pair=pair, mode=mode, listen=listen, connect=connect, security=sec)
    except ValueError as e:
        raise ConfigError(str(e)) from None


class Parser(argparse.ArgumentParser):
    """argparse's parser whose error about an option's value is one line, naming the flag
    and where its help is (argparse prints the whole usage first: 7-9 lines for a bad
    number); other errors (an unknown option, a missing argument) keep the usage, which
    shows the right spelling. Every subcommand's parser is one of these."""

    def error(self, message: str) -> NoReturn:
        if message.startswith("argument ") and ": " in message:
            self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        super().error(message)
