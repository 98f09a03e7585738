"""`ammt master|slave --set TABLE.KEY=VALUE`: any config key from the command line, with
the config's own checks, under the dedicated flags; and the flags' help states each
default from the config classes."""

from __future__ import annotations

import pytest

from bridge.app.cli import build_parser, parse_args
from bridge.app.cli.services import CONFIG_FLAGS, load_service_config
from bridge.services.config import MasterServiceConfig, SlaveServiceConfig
from bridge.wire.config import ConfigError


def config(*argv: str):
    args = parse_args(list(argv))
    return load_service_config(args, args.command)


def test_set_reaches_any_table_and_a_flag_wins():
    cfg = config("master", "--set", "watchdog.timeout_ms=80", "--set", "link.loss=0.01", "--no-log")
    assert cfg.watchdog.timeout_ms == 80.0 and cfg.link.loss == 0.01
    assert config("slave", "--set", "link.delay_ms=25", "--delay-ms", "30").link.delay_ms == 30.0
    cfg = config("slave", "--set", 'transport.connect=["tcp/127.0.0.1:7500"]')
    assert tuple(cfg.transport.connect) == ("tcp/127.0.0.1:7500",)
    assert config("master", "--set", "control.scheme=mmt").control.scheme.value == "mmt"


@pytest.mark.parametrize(
    "item,says",
    [
        ("nosuch.key=1", "no table [nosuch]"),
        ("link=1", "TABLE.KEY=VALUE"),
        ("link.nosuch=1", "nosuch"),
        ("link.delay_ms=-5", "delay_ms"),
        ("link.delay_ms=nan", "delay_ms"),
        ("master.rate_hz=1e300", "rate_hz"),
    ],
)
def test_a_bad_set_is_one_error_naming_it(item, says):
    with pytest.raises(ConfigError) as e:
        config("master", "--set", item)
    text = str(e.value)
    assert says in text and "\n" not in text, text


@pytest.mark.parametrize("role", ["master", "slave"])
def test_each_flags_help_gives_the_configs_default(role):
    defaults = (MasterServiceConfig if role == "master" else SlaveServiceConfig)()
    sub = next(a for a in build_parser()._actions if getattr(a, "choices", None))
    p = sub.choices[role]
    helps = {o: a.help for a in p._actions for o in a.option_strings}
    for f in CONFIG_FLAGS:
        if role not in f.roles:
            assert f.flag not in helps
            continue
        v = getattr(getattr(defaults, f.table_of(role)), f.key)
        v = getattr(v, "value", v)
        shown = f"{v:g}" if isinstance(v, float) else str(v)
        assert f"[{f.table_of(role)}] {f.key} of the config, else {shown}" in helps[f.flag]
