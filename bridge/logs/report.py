"""`ammt report FILE -o DIR`: the paper-style panels and metrics of one log, as PNGs and one
self-contained HTML page (figures embedded, no network needed to view it)."""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bridge.control.metrics import Metrics, SlaveMetrics, compute_metrics, slave_metrics
from bridge.control.tasks import TASKS, Phase
from bridge.logs.reader import read_log, tick_columns
from bridge.logs.session import aligned_send_times
from bridge.wire.messages import MasterToSlave, SlaveToMaster
from bridge.wire.units import F_TARGET


@dataclass
class LogRun:
    """What the metrics of one run rest on, read from its log: the series (master rows at
    the run's record rate, f_e and x_s at the slave beside them), the model updates' and
    resets' force changes (t_s, N), the task's target force, the contact threshold, whether
    the task was completed, and the log's delays and metadata."""

    series: dict[str, np.ndarray]
    jumps: np.ndarray
    resets: np.ndarray
    f_target: float
    f_sn: float
    completed: bool
    complete: bool
    meta: dict
    delays: dict[str, np.ndarray]
    tick_t_ns: np.ndarray
    """Every tick's time (the loop's periods), not only the series' rows."""

    def metrics(self) -> Metrics:
        """The run's metrics by `compute_metrics`, the function the run's own summary
        (the simulator's, the master's) used."""
        return compute_metrics(
            self.series,
            self.jumps,
            self.resets,
            f_target=self.f_target,
            f_sn=self.f_sn,
            completed=self.completed,
        )


def _config(meta: dict) -> dict:
    with _suppress():
        cfg = json.loads(meta.get("config", {}).get("json", "{}"))
        if isinstance(cfg, dict):
            return cfg
    return {}


def _every(rate_hz: object, record_rate_hz: object) -> int:
    """Every how many ticks the run's series took a row (`record_rate_hz`)."""
    try:
        return max(1, int(round(float(rate_hz) / float(record_rate_hz))))  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return 1


def _changes(t_ns: np.ndarray, col: np.ndarray) -> np.ndarray:
    j = ~np.isnan(col)
    return np.c_[(t_ns[j] - t_ns[0]) * 1e-9, col[j]].reshape(-1, 2)


@dataclass
class SlaveRun:
    """What a slave's own log shows of a run: its tick series (t_s, f_e, x_s, the
    position command x_sd, its mode, the stiffness estimate k, whether it held for the
    master's silence) and, as the m2s messages arrived, the master's x_m and model force
    f_md; the delays and metadata."""

    series: dict[str, np.ndarray]
    received: dict[str, np.ndarray]
    f_sn: float
    complete: bool
    meta: dict
    delays: dict[str, np.ndarray]
    tick_t_ns: np.ndarray

    def metrics(self) -> SlaveMetrics:
        s = self.series
        return slave_metrics(s["t_s"], s["f_e"], s["k"], s["holding"], self.f_sn)


def read_run(path: str | Path) -> LogRun | SlaveRun:
    """The run in the log at `path`: a `LogRun` for a master's or the simulator's log, a
    `SlaveRun` for a slave's. Raises ValueError for a log with neither's ticks.

    A simulator log gives its summary's series exactly: one row every `record_rate_hz`
    from the first tick, f_e as the slave's latest tick at that time (one clock). A
    master's log: the rows at its record rate, f_e and x_s from the s2m messages it took,
    on its time by the slave's send time through the last clock estimate it logged (its
    summary uses its final estimate in memory, so the two can differ by that estimate's
    last change)."""
    msgs, meta, complete = read_log(path)
    tk = tick_columns(msgs, "/master/tick")
    if len(tk["t_ns"]):
        return _master_run(msgs, meta, complete, tk)
    st = tick_columns(msgs, "/slave/tick")
    if len(st["t_ns"]):
        return _slave_run(msgs, meta, complete, st)
    raise ValueError(
        f"{path}: no /master/tick or /slave/tick channel (not a service's or simulator log)"
    )


def _rx(msgs: list, topic: str, role: str) -> list:
    return [
        m
        for m in msgs
        if m.topic == topic
        and m.metadata.get("role") == role
        and m.metadata.get("direction") == "rx"
    ]


def _peer_offset_ns(msgs: list, meta: dict, role: str) -> float:
    """The peer's clock minus this side's, as its last /clock record estimated it (0 in a
    simulator log: one clock, no /clock channel)."""
    clock = [
        json.loads(m.data) for m in msgs if m.topic == "/clock" and m.metadata.get("role") == role
    ]
    return float((clock[-1].get("offset_ms") or 0.0) * 1e6) if clock else 0.0


def _mono_offset(meta: dict) -> int:
    """A service log's log_time minus its monotonic clock (0 in a simulator log)."""
    return int(meta.get("clock", {}).get("monotonic_to_unix_offset_ns", 0))


def _delays_ms(rx: list, meta: dict, peer_ns: float) -> np.ndarray:
    """One-way delays of received messages: arrival on this side's clock minus the
    sender's publish time taken onto it."""
    offset = _mono_offset(meta)
    arr = np.array([m.log_time - offset for m in rx], dtype=np.int64)
    return (arr - np.array([m.publish_time - offset for m in rx]) + peer_ns) * 1e-6


def _master_run(msgs: list, meta: dict, complete: bool, tk: dict) -> LogRun:
    control = json.loads(meta.get("control.master", {}).get("params", "{}"))
    cfg = _config(meta)
    sim = meta.get("run", {}).get("role") == "sim"
    n = np.array(tuple(control.get("normal", (0.0, 0.0, 1.0))))
    t_all = tk["t_ns"].astype(np.int64)
    if sim:
        every = _every(cfg.get("master_rate_hz"), cfg.get("record_rate_hz"))
        task_name = cfg.get("task")
    else:
        loop: dict = cfg["master"] if isinstance(cfg.get("master"), dict) else {}
        every = _every(loop.get("rate_hz"), loop.get("record_rate_hz"))
        world: dict = cfg["sim"] if isinstance(cfg.get("sim"), dict) else {}
        task_name = world.get("task")
    rows = slice(None, None, every)
    t = t_all[rows]
    s = {
        "t_ns": t,
        "t_s": (t - t_all[0]) * 1e-9,
        "x_m": tk["p_m"][rows] @ n,
        "f_m": (tk["f_m"] * tk["scale"])[rows],
        "f_md": tk["f_md"][rows],
        "k_md": tk["k_md"][rows],
        "E_m": tk["E_m"][rows],
        "master_mode": tk["mode"][rows],
        "window": tk["window"][rows].astype(float),
    }
    if sim:
        st = tick_columns(msgs, "/slave/tick")
        ts = st["t_ns"].astype(np.int64)
        if len(ts):
            # the simulator steps the slave first at a shared time: its latest tick <= t
            i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, None)
            s["f_e"] = st["f_e"][i]
            s["x_s"] = st["p_s"][i] @ n
    delays: dict[str, np.ndarray] = {}
    rx = _rx(msgs, "/s2m/state", "master")
    peer_ns = _peer_offset_ns(msgs, meta, "master")
    if rx:
        if "f_e" not in s:
            dec = [SlaveToMaster.from_log(m.data) for m in rx]
            t_send = np.array([d.t_send_ns for d in dec], dtype=np.int64)
            arrival = np.array([m.log_time for m in rx], dtype=np.int64) - _mono_offset(meta)
            ts = aligned_send_times(meta, t_send, arrival)
            if ts is None:  # a log from before the record: the last /clock estimate
                ts = t_send - int(round(peer_ns))
            order = np.argsort(ts)
            fe = np.array([d.f_e for d in dec])
            xs = np.array([d.x_s for d in dec]) @ n
            s["f_e"] = np.interp(t, ts[order], fe[order])
            s["x_s"] = np.interp(t, ts[order], xs[order])
        delays["s2m"] = _delays_ms(rx, meta, peer_ns)
    if "f_e" not in s:
        s["f_e"] = np.zeros_like(s["f_m"])
        s["x_s"] = np.full_like(s["x_m"], np.nan)
    m2s = [m for m in msgs if m.topic == "/m2s/state" and m.metadata.get("direction") == "rx"]
    if m2s:
        delays["m2s"] = np.array([(m.log_time - m.publish_time) * 1e-6 for m in m2s])
    phase = tk["phase"]
    return LogRun(
        series=s,
        jumps=_changes(t_all, tk["jump"]),
        resets=_changes(t_all, tk["reset_jump"]),
        f_target=TASKS[task_name]().f_target if task_name in TASKS else F_TARGET,
        f_sn=float(control.get("f_sn", 0.1)),
        # as each summary decides it: the simulator by the operator's last phase, the
        # master service once its simulated operator was done
        completed=bool(len(phase))
        and (int(phase[-1]) >= Phase.RELEASE if sim else bool(np.any(phase == Phase.DONE))),
        complete=complete,
        meta=meta,
        delays=delays,
        tick_t_ns=t_all,
    )


def _slave_run(msgs: list, meta: dict, complete: bool, st: dict) -> SlaveRun:
    control = json.loads(meta.get("control.slave", {}).get("params", "{}"))
    n = np.array(tuple(control.get("normal", (0.0, 0.0, 1.0))))
    t = st["t_ns"].astype(np.int64)
    s = {
        "t_ns": t,
        "t_s": (t - t[0]) * 1e-9,
        "f_e": st["f_e"],
        "x_s": st["p_s"] @ n,
        "x_sd": st["x_sd"] @ n,
        "slave_mode": st["mode"],
        "k": st["k"],
        "holding": st["holding"].astype(bool),
    }
    rx = _rx(msgs, "/m2s/state", "slave")
    delays: dict[str, np.ndarray] = {}
    received: dict[str, np.ndarray] = {}
    if rx:
        dec = [MasterToSlave.from_log(m.data) for m in rx]
        arrival = np.array([m.log_time for m in rx], dtype=np.int64) - _mono_offset(meta)
        received = {
            "t_s": (arrival - t[0]) * 1e-9,
            "x_m": np.array([d.x_m for d in dec]) @ n,
            "f_md": np.array([d.f_md for d in dec]),
        }
        delays["m2s"] = _delays_ms(rx, meta, _peer_offset_ns(msgs, meta, "slave"))
    return SlaveRun(
        series=s,
        received=received,
        f_sn=float(control.get("f_sn", 0.1)),
        complete=complete,
        meta=meta,
        delays=delays,
        tick_t_ns=t,
    )


UNITS = (
    ("_mJ", "mJ"),
    ("_J", "J"),
    ("_N", "N"),
    ("_ms_p50", "ms"),
    ("_ms_p99", "ms"),
    ("_us_p50", "µs"),
    ("_us_p99", "µs"),
    ("_ms", "ms"),
    ("_hz", "Hz"),
    ("_s", "s"),
)
"""A metric's unit from the end of its key."""

LABELS = {
    "stable": ("stability verdict", ""),
    "task_completed": ("task completed", ""),
    "max_force_jump_N": ("largest jump of the rendered force", "N"),
    "model_updates": ("object model updates", ""),
    "max_reset_jump_N": ("largest force jump at a model reset", "N"),
    "e_em": ("e_em, force tracking error, eq. (37)", "(ratio)"),
    "e_te": ("e_te, task error, eq. (38)", "(ratio)"),
    "energy_J": ("final master energy E_m", "mJ"),
    "peak_energy_J": ("peak master energy E_m", "mJ"),
    "min_energy_J": ("lowest master energy E_m", "mJ"),
    "max_abs_force_N": ("largest force", "N"),
    "osc_rms_N": ("force oscillation RMS", "N"),
    "contact_losses": ("contact losses", ""),
    "mean_force_window_N": ("mean force in the task window", "N"),
    "window_s": ("task window", "s"),
    "contact_s": ("longest contact (f_e >= f_sn)", "s"),
    "stiffness_estimates": ("stiffness estimates sent", ""),
    "holding_s": ("held for the master's silence", "s"),
    "slave_period_us_p50": ("slave tick period, median", "µs"),
    "slave_period_us_p99": ("slave tick period, p99", "µs"),
    "master_period_us_p50": ("master tick period, median", "µs"),
    "master_period_us_p99": ("master tick period, p99", "µs"),
}
"""Metric key: (what it is, unit). Energies in J are shown in mJ."""


def _fmt(v: object, digits: int = 4) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v != v:
            return "n/a"
        return f"{v:.{digits}g}"
    return "n/a" if v is None else str(v)


def metric_rows(metrics: dict) -> list[tuple[str, str, str, str]]:
    """(key, what it is, value rounded, unit) per metric; energies in mJ."""
    rows = []
    for k, v in metrics.items():
        label, unit = LABELS.get(k, ("", ""))
        if k.startswith("delay_"):
            d, _, q = k[len("delay_") :].partition("_ms_")
            label, unit = f"one-way delay {d}, {'median' if q == 'p50' else q}", "ms"
        if not unit:
            unit = next((u for suf, u in UNITS if k.endswith(suf)), "")
        if unit == "mJ" and k.endswith("_J") and isinstance(v, (int, float)):
            v = float(v) * 1e3
        rows.append((k, label, _fmt(v), unit))
    return rows


def run_identity_of(path: str | Path, meta: dict) -> tuple[str, dict[str, str]]:
    """The run's identity line (scheme, task, env, delay, link settings, date) and its
    fields, from the log's "run" and "link" metadata (the file's date when none is stored)."""
    import datetime

    from bridge.logs.style import run_identity

    run = dict(meta.get("run", {}))
    link = dict(meta.get("link", {}))
    cfg = {}
    with _suppress():
        cfg = json.loads(meta.get("config", {}).get("json", "{}"))
    sim_cfg = cfg.get("sim") if isinstance(cfg.get("sim"), dict) else {}
    env = run.get("env") or cfg.get("env") or sim_cfg.get("env")
    task = run.get("task") or cfg.get("task") or sim_cfg.get("task")
    delay = run.get("delay_ms") or link.get("delay_ms")
    date = datetime.datetime.fromtimestamp(Path(path).stat().st_mtime).strftime("%Y-%m-%d %H:%M")
    link_num = {k: _num(v) for k, v in link.items()}
    ident = run_identity(
        str(run.get("scheme", "?")),
        str(task or "?"),
        env,
        None if delay is None else float(delay),
        None if run.get("seed") is None else int(run["seed"]),
        link=link_num,
        date=date,
    )
    fields = {
        "role": str(run.get("role", "?")),
        "scheme": str(run.get("scheme", "?")),
        "task": str(task or "?"),
        "env": str(env or "?"),
        "delay": "?" if delay is None else f"{float(delay):g} ms one way",
        "link settings": ", ".join(f"{k}={v}" for k, v in link.items())
        or ("none (simulator: the delay above, no loss)" if run.get("role") == "sim" else "?"),
        "seed": str(run.get("seed", "?")),
        "date": date,
        "log": Path(path).name,
        "ammt": str(run.get("ammt", "?")),
    }
    return ident, fields


def _num(v: object) -> object:
    try:
        f = float(str(v))
        return int(f) if f == int(f) else f
    except (TypeError, ValueError, OverflowError):
        return v


def _suppress():
    import contextlib

    return contextlib.suppress(ValueError, TypeError, AttributeError)


HEADLINE_PT = 8
"""The font size of the run's identity line above each figure."""


def fit_headline(text: str, width_in: float, pt: float = HEADLINE_PT) -> str:
    """`text` broken into lines that fit a figure `width_in` wide at `pt` points (a
    character of DejaVu Sans is at most about 0.62 em wide on average in these lines)."""
    import textwrap

    return textwrap.fill(text, width=max(20, int(width_in * 72 / (pt * 0.62))))


class _Panels:
    """The report's figures: each saved as a PNG in `out` under the run's identity line,
    and kept with its caption for the page."""

    def __init__(self, out: Path, ident: str, step: Callable[[str], None]) -> None:
        import matplotlib.pyplot as plt

        self.plt = plt
        self.out, self.ident, self.step = out, ident, step
        self.figs: dict[str, tuple[Path, str]] = {}

    def new(self, w: float, h: float):
        return self.plt.subplots(figsize=(w, h), constrained_layout=True)

    def save(self, name: str, fig, caption: str) -> None:
        fig.suptitle(fit_headline(self.ident, fig.get_figwidth()), fontsize=HEADLINE_PT)
        fig.savefig(self.out / f"{name}.png", dpi=100)
        self.plt.close(fig)
        self.figs[name] = (self.out / f"{name}.png", caption)
        self.step(name)

    @staticmethod
    def legend_below(a, handles=None, labels=None, ncol: int = 2) -> None:
        from matplotlib.transforms import ScaledTranslation

        fig = a.figure
        kw = dict(
            loc="upper center",
            bbox_to_anchor=(0.5, 0.0),
            bbox_transform=a.transAxes + ScaledTranslation(0, -0.5, fig.dpi_scale_trans),
            ncol=ncol,
            fontsize=8,
        )
        if handles is None:
            a.legend(**kw)
        else:
            a.legend(handles, labels, **kw)

    def force_position(self):
        """A wide figure of force (N) against time with a twin axis of position (mm):
        (fig, force axes, position axes)."""
        fig, a = self.new(9, 4.6)
        a.set_xlabel("time (s)")
        a.set_ylabel("force (N)")
        a2 = a.twinx()
        a2.set_ylabel("position along normal (mm)")
        return fig, a, a2

    def stiffness(self, t_s, k, symbol: str, title: str, caption: str) -> None:
        """Panel (d): a stiffness (N/m) against time, where it is known (NaN elsewhere);
        no panel when it never is."""
        from bridge.logs.style import COLORS

        if not np.any(np.isfinite(k)):
            self.step("no stiffness")
            return
        fig, a = self.new(6, 4)
        a.plot(t_s, k / 1e3, drawstyle="steps-post", color=COLORS["stiffness"])
        a.set_xlabel("time (s)")
        a.set_ylabel(f"{symbol} (N/mm)")
        a.set_title(title)
        self.save("d_stiffness", fig, caption)

    def twin_legend(self, a, a2) -> None:
        h1, l1 = a.get_legend_handles_labels()
        h2, l2 = a2.get_legend_handles_labels()
        self.legend_below(a, h1 + h2, l1 + l2)


MM = 1e3


def _master_panels(run: LogRun, P: _Panels) -> None:
    from bridge.logs.style import COLORS

    s, jumps = run.series, run.jumps
    fig, a, a2 = P.force_position()
    a.plot(s["t_s"], s["f_m"], color=COLORS["master"], label="$f_m$ force rendered by the master")
    a.plot(s["t_s"], s["f_e"], color=COLORS["slave"], label="$f_e$ force measured at the slave")
    if 0 < len(jumps) <= 150:
        a.plot(
            jumps[:, 0],
            np.interp(jumps[:, 0], s["t_s"], s["f_m"]),
            "|",
            color=COLORS["updates"],
            ms=6,
            label="ticks on $f_m$: object model updated",
        )
    a2.plot(s["t_s"], s["x_m"] * MM, "--", lw=0.8, color=COLORS["master"], label="$x_m$ (right)")
    a2.plot(s["t_s"], s["x_s"] * MM, "--", lw=0.8, color=COLORS["slave"], label="$x_s$ (right)")
    P.twin_legend(a, a2)
    a.set_title("(a) force and position over time")
    P.save(
        "a_force_position",
        fig,
        "(a) Force and position over time. Solid: the force the master renders to the "
        "operator (f_m, N) and the force measured at the slave (f_e, N, on the master's "
        "time by the slave's send time); dashed: the positions along the contact normal "
        "(mm, right axis). Ticks on f_m mark the updates of the object model.",
    )

    fig, a = P.new(6, 4.4)
    a.plot(s["x_m"] * MM, s["f_m"], color=COLORS["master"], label="master ($x_m$, $f_m$)")
    a.plot(s["x_s"] * MM, s["f_e"], color=COLORS["slave"], label="slave ($x_s$, $f_e$)")
    a.set_xlabel("position along normal (mm)")
    a.set_ylabel("force (N)")
    P.legend_below(a)
    a.set_title("(b) force versus position")
    P.save(
        "b_force_vs_position",
        fig,
        "(b) Force versus position along the normal: the object the operator feels at the "
        "master against the one the slave touches.",
    )

    fig, a = P.new(6, 4)
    a.plot(s["t_s"], s["E_m"] * 1e3, color=COLORS["energy"])
    a.axhline(0, color="k", lw=0.5)
    a.set_xlabel("time (s)")
    a.set_ylabel("$E_m$ (mJ)")
    a.set_title("(c) energy stored in the master, eq. (30)")
    P.save(
        "c_energy",
        fig,
        "(c) Energy stored in the master, E_m (mJ), eq. (30); it going far below zero is "
        "the passivity violation behind an unstable contact.",
    )

    k = np.where(s["master_mode"] > 0, s["k_md"], np.nan)
    P.stiffness(
        s["t_s"],
        np.where(k != 0, k, np.nan),
        "$k_{md}$",
        "(d) stiffness rendered by the master",
        "(d) Stiffness of the object model the master renders, k_md (N/mm), while in model mode.",
    )


def _slave_panels(run: SlaveRun, P: _Panels) -> None:
    from bridge.control.slave import SlaveMode
    from bridge.logs.style import COLORS

    s, r = run.series, run.received
    fig, a, a2 = P.force_position()
    a.plot(s["t_s"], s["f_e"], color=COLORS["slave"], label="$f_e$ force measured by the slave")
    if r:
        a.plot(
            r["t_s"],
            r["f_md"],
            color=COLORS["master"],
            lw=0.8,
            label="$f_{md}$ the master's model force, as it arrived",
        )
    a2.plot(s["t_s"], s["x_s"] * MM, "--", lw=0.8, color=COLORS["slave"], label="$x_s$ (right)")
    a2.plot(s["t_s"], s["x_sd"] * MM, ":", lw=0.8, color="k", label="$x_{sd}$ command (right)")
    if r:
        a2.plot(
            r["t_s"], r["x_m"] * MM, "--", lw=0.8, color=COLORS["master"], label="$x_m$ (right)"
        )
    P.twin_legend(a, a2)
    a.set_title("(a) force and position at the slave")
    P.save(
        "a_force_position",
        fig,
        "(a) The slave's view of the run. Solid: the force the slave measured (f_e, N) and "
        "the master's model force as each m2s message arrived (f_md, N); dashed and "
        "dotted: the robot's position, its position command and the master's position "
        "as it arrived, along the contact normal (mm, right axis).",
    )

    fig, a = P.new(6, 4.4)
    a.plot(s["x_s"] * MM, s["f_e"], color=COLORS["slave"])
    a.set_xlabel("position along normal (mm)")
    a.set_ylabel("force (N)")
    a.set_title("(b) force versus position at the slave")
    P.save(
        "b_force_vs_position",
        fig,
        "(b) Force against position along the normal at the slave: the object it touched.",
    )

    fig, a = P.new(6, 4)
    a.plot(s["t_s"], s["slave_mode"], drawstyle="steps-post", color=COLORS["slave"])
    a.set_yticks([int(v) for v in SlaveMode], [v.name for v in SlaveMode], fontsize=7)
    hold = s["holding"]
    if hold.any():
        a.fill_between(
            s["t_s"],
            0,
            1,
            where=hold,
            transform=a.get_xaxis_transform(),
            color="0.85",
            label="holding: the master silent",
        )
        P.legend_below(a)
    a.set_xlabel("time (s)")
    a.set_title("(c) the slave's mode")
    P.save(
        "c_mode",
        fig,
        "(c) The slave's mode over time (bridge.control.slave.SlaveMode); shaded where it "
        "held the robot because the master was silent.",
    )

    P.stiffness(
        s["t_s"],
        np.where(s["k"] > 0, s["k"], np.nan),
        "$k$",
        "(d) stiffness estimated by the slave",
        "(d) The slave's stiffness estimate k (N/mm), which it sends to the master.",
    )


def _delay_panel(run: LogRun | SlaveRun, P: _Panels, fields: dict[str, str]) -> list[str]:
    """The delay histogram (e); the notes for the page when there is none."""
    from bridge.logs.style import COLORS

    if not run.delays:
        P.step("no delays")
        return ["no messages between master and slave in this log: no delay histogram"]
    sim = fields["role"] == "sim"
    fig, a = P.new(6, 4.4)
    for key, d in run.delays.items():
        a.hist(
            d, bins=80, alpha=0.6, color=COLORS[key], label=f"{key} (median {np.median(d):.4g} ms)"
        )
    a.set_xlabel("one-way delay (ms)")
    a.set_ylabel("messages")
    P.legend_below(a)
    a.set_title(
        "measured one-way delays"
        + ("\n(simulator: the set delay + the wait for the receiver's tick)" if sim else ""),
        fontsize=10,
    )
    cap = (
        "(e) One-way delays of the messages, from the sender's publish time to the "
        "receiver's log time (ms): m2s master to slave, s2m slave to master."
    )
    if sim:
        spans = ", ".join(
            f"{key} {np.min(d):.4g} to {np.max(d):.4g} ms" for key, d in run.delays.items()
        )
        cap += (
            f" This is a simulator log: the link delay is exactly the configured "
            f"{fields['delay']}, but a message is taken in only on the receiver's next "
            "control tick, and sender and receiver tick at their own periods (master "
            "and slave), so each measured delay is the configured one plus the wait for "
            "that tick: lines one tick apart, a comb, not jitter "
            f"({spans})."
        )
    P.save("e_delays", fig, cap)
    return []


def make_report(path: str | Path, out: str | Path, progress: bool | None = None) -> Path:
    """The report of the log at `path` in `out` (index.html, the PNGs, metrics.json): a
    master's or the simulator's log with the paper's panels and metrics, a slave's with
    what the slave saw. `progress`: a tqdm bar of the steps on stderr (default: when
    stderr is a terminal)."""
    import sys

    import matplotlib

    matplotlib.use("Agg")

    if progress is None:
        progress = sys.stderr.isatty()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=7, desc="report", unit="step", file=sys.stderr, leave=False, delay=2)

    def step(what: str) -> None:
        if bar is not None:
            bar.set_postfix_str(what)
            bar.update(1)

    out = Path(out)
    run = read_run(path)
    out.mkdir(parents=True, exist_ok=True)
    step("log read")
    ident, fields = run_identity_of(path, run.meta)
    P = _Panels(out, ident, step)
    m: Metrics | SlaveMetrics
    if isinstance(run, SlaveRun):
        _slave_panels(run, P)
        m, side = run.metrics(), "slave"
    else:
        _master_panels(run, P)
        m, side = run.metrics(), "master"
    notes = _delay_panel(run, P, fields)

    metrics = m.as_dict()
    for key, d in run.delays.items():
        metrics[f"delay_{key}_ms_p50"] = float(np.median(d))
        metrics[f"delay_{key}_ms_p99"] = float(np.percentile(d, 99))
    dt = np.diff(run.tick_t_ns) * 1e-3
    if len(dt):
        metrics[f"{side}_period_us_p50"] = float(np.median(dt))
        metrics[f"{side}_period_us_p99"] = float(np.percentile(dt, 99))
    metrics = {
        k: (float(f"{v:.6g}") if isinstance(v, float) and v == v else v) for k, v in metrics.items()
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    esc = html.escape
    rows = "".join(
        f"<tr><td>{esc(label or k)}</td><td class=n>{esc(v)}</td><td>{esc(unit)}</td>"
        f"<td><code>{esc(k)}</code></td></tr>"
        for k, label, v, unit in metric_rows(metrics)
    )
    runrows = "".join(f"<tr><td>{esc(k)}</td><td>{esc(v)}</td></tr>" for k, v in fields.items())
    imgs = "".join(
        f'<figure><img alt="{esc(cap)}" src="data:image/png;base64,'
        f'{base64.b64encode(p.read_bytes()).decode()}"><figcaption>{esc(cap)}</figcaption>'
        "</figure>"
        for p, cap in P.figs.values()
    )
    verdict_of = (
        "the slave's verdict on the force it measured (bridge.control.metrics.slave_metrics: "
        "a slave's log has no rendered force and no task window)"
        if side == "slave"
        else "definition in bridge/control/metrics.py"
    )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>ammt report: "
        f"{esc(ident)}</title><style>body{{font-family:sans-serif;"
        f"max-width:1100px;margin:auto}}table{{border-collapse:collapse}}td{{border:1px "
        f"solid #ccc;padding:2px 8px}}td.n{{text-align:right}}img{{max-width:100%}}"
        f"figcaption{{font-size:90%;color:#333}}</style></head><body>"
        f"<h1>ammt report{' (slave log)' if side == 'slave' else ''}</h1>"
        f"<p><b>{esc(ident)}</b></p>"
        f"<p>{'complete log' if run.complete else 'log cut off (recovered part)'}"
        f"; stability verdict: <b>{'stable' if m.stable else 'UNSTABLE'}</b> "
        f"({esc(verdict_of)})</p>"
        f"<h2>Run</h2><table>{runrows}</table>"
        f"<h2>Metrics</h2><table><tr><th>metric</th><th>value</th><th>unit</th>"
        f"<th>key in metrics.json</th></tr>{rows}</table>"
        f"<h2>Figures</h2>{imgs}" + "".join(f"<p>{esc(n)}</p>" for n in notes) + "</body></html>"
    )
    (out / "index.html").write_text(page)
    step("page")
    if bar is not None:
        bar.close()
    return out / "index.html"
