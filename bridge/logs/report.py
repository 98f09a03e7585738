"""`ammt report FILE -o DIR`: the paper-style panels and metrics of one log, as PNGs and one
self-contained HTML page (figures embedded, no network needed to view it)."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from bridge.control.metrics import compute_metrics
from bridge.logs.reader import read_log, tick_columns
from bridge.wire.messages import SlaveToMaster


def _series(path: str | Path) -> tuple[dict, dict, dict]:
    msgs, meta, complete = read_log(path)
    tk = tick_columns(msgs, "/master/tick")
    if not len(tk["t_ns"]):
        raise ValueError(
            f"{path}: no /master/tick channel (a master or simulator log is needed for the report)"
        )
    control = json.loads(meta.get("control.master", {}).get("params", "{}"))
    n = tuple(control.get("normal", (0.0, 0.0, 1.0)))
    t = tk["t_ns"].astype(np.int64)
    s = {
        "t_ns": t,
        "t_s": (t - t[0]) * 1e-9,
        "x_m": tk["p_m"] @ np.array(n),
        "f_m": tk["f_m"] * tk["scale"],
        "f_md": tk["f_md"],
        "k_md": tk["k_md"],
        "E_m": tk["E_m"],
        "master_mode": tk["mode"],
        "window": tk["window"].astype(float),
        "jump": tk["jump"],
    }
    # f_e and x_s at the slave, aligned on the master's time by the slave's send time
    rx = [
        m
        for m in msgs
        if m.topic == "/s2m/state"
        and m.metadata.get("role") == "master"
        and m.metadata.get("direction") == "rx"
    ]
    delays = {}
    offset = int(meta.get("clock", {}).get("monotonic_to_unix_offset_ns", 0))
    # the slave's send times are on its clock: the master's last estimate of it (/clock)
    # takes them onto the master's (a simulator log has one clock and no /clock channel)
    clock = [
        json.loads(m.data)
        for m in msgs
        if m.topic == "/clock" and m.metadata.get("role") == "master"
    ]
    peer_ns = float((clock[-1].get("offset_ms") or 0.0) * 1e6) if clock else 0.0
    if rx:
        dec = [SlaveToMaster.from_log(m.data) for m in rx]
        ts = np.array([d.t_send_ns for d in dec], dtype=np.int64) - int(round(peer_ns))
        order = np.argsort(ts)
        fe = np.array([d.f_e for d in dec])
        xs = np.array([d.x_s for d in dec]) @ np.array(n)
        s["f_e"] = np.interp(t, ts[order], fe[order])
        s["x_s"] = np.interp(t, ts[order], xs[order])
        arr = np.array([m.log_time - offset for m in rx], dtype=np.int64)
        d_ms = (arr - np.array([m.publish_time - offset for m in rx]) + peer_ns) * 1e-6
        delays["s2m"] = d_ms
    else:
        s["f_e"] = np.zeros_like(s["f_m"])
        s["x_s"] = np.full_like(s["x_m"], np.nan)
    tx = [m for m in msgs if m.topic == "/m2s/state" and m.metadata.get("direction") == "rx"]
    if tx:
        delays["m2s"] = np.array([(m.log_time - m.publish_time) * 1e-6 for m in tx])
    info = {"complete": complete, "meta": meta, "delays": delays}
    return s, info, control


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


def make_report(path: str | Path, out: str | Path, progress: bool | None = None) -> Path:
    """The report of the log at `path` in `out` (index.html, the PNGs, metrics.json).
    `progress`: a tqdm bar of the steps on stderr (default: when stderr is a terminal)."""
    import sys

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bridge.logs.style import COLORS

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
    s, info, control = _series(path)
    out.mkdir(parents=True, exist_ok=True)
    step("log read")
    ident, fields = run_identity_of(path, info["meta"])
    sim = fields["role"] == "sim"
    j = ~np.isnan(s["jump"])
    jumps = np.c_[s["t_s"][j], s["jump"][j]]
    m = compute_metrics(
        s,
        jumps,
        np.zeros((0, 2)),
        f_target=4.0,
        f_sn=float(control.get("f_sn", 0.1)),
        completed=True,
    )
    mm = 1e3
    figs: dict[str, tuple[Path, str]] = {}

    def save(name: str, fig, caption: str) -> None:
        fig.suptitle(ident, fontsize=8)
        fig.savefig(out / f"{name}.png", dpi=100)
        plt.close(fig)
        figs[name] = (out / f"{name}.png", caption)
        step(name)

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

    fig, a = plt.subplots(figsize=(9, 4.6), constrained_layout=True)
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
    a.set_xlabel("time (s)")
    a.set_ylabel("force (N)")
    a2 = a.twinx()
    a2.plot(s["t_s"], s["x_m"] * mm, "--", lw=0.8, color=COLORS["master"], label="$x_m$ (right)")
    a2.plot(s["t_s"], s["x_s"] * mm, "--", lw=0.8, color=COLORS["slave"], label="$x_s$ (right)")
    a2.set_ylabel("position along normal (mm)")
    h1, l1 = a.get_legend_handles_labels()
    h2, l2 = a2.get_legend_handles_labels()
    legend_below(a, h1 + h2, l1 + l2)
    a.set_title("(a) force and position over time")
    save(
        "a_force_position",
        fig,
        "(a) Force and position over time. Solid: the force the master renders to the "
        "operator (f_m, N) and the force measured at the slave (f_e, N, on the master's "
        "time by the slave's send time); dashed: the positions along the contact normal "
        "(mm, right axis). Ticks on f_m mark the updates of the object model.",
    )

    fig, a = plt.subplots(figsize=(6, 4.4), constrained_layout=True)
    a.plot(s["x_m"] * mm, s["f_m"], color=COLORS["master"], label="master ($x_m$, $f_m$)")
    a.plot(s["x_s"] * mm, s["f_e"], color=COLORS["slave"], label="slave ($x_s$, $f_e$)")
    a.set_xlabel("position along normal (mm)")
    a.set_ylabel("force (N)")
    legend_below(a)
    a.set_title("(b) force versus position")
    save(
        "b_force_vs_position",
        fig,
        "(b) Force versus position along the normal: the object the operator feels at the "
        "master against the one the slave touches.",
    )

    fig, a = plt.subplots(figsize=(6, 4), constrained_layout=True)
    a.plot(s["t_s"], s["E_m"] * 1e3, color=COLORS["energy"])
    a.axhline(0, color="k", lw=0.5)
    a.set_xlabel("time (s)")
    a.set_ylabel("$E_m$ (mJ)")
    a.set_title("(c) energy stored in the master, eq. (30)")
    save(
        "c_energy",
        fig,
        "(c) Energy stored in the master, E_m (mJ), eq. (30); it going far below zero is "
        "the passivity violation behind an unstable contact.",
    )

    k = np.where(s["master_mode"] > 0, s["k_md"], np.nan)
    if np.any(np.isfinite(k) & (k != 0)):
        fig, a = plt.subplots(figsize=(6, 4), constrained_layout=True)
        a.plot(s["t_s"], k / 1e3, drawstyle="steps-post", color=COLORS["stiffness"])
        a.set_xlabel("time (s)")
        a.set_ylabel("$k_{md}$ (N/mm)")
        a.set_title("(d) stiffness rendered by the master")
        save(
            "d_stiffness",
            fig,
            "(d) Stiffness of the object model the master renders, k_md (N/mm), while in "
            "model mode.",
        )
    else:
        step("no model")

    notes: list[str] = []
    if info["delays"]:
        fig, a = plt.subplots(figsize=(6, 4.4), constrained_layout=True)
        for key, d in info["delays"].items():
            a.hist(
                d,
                bins=80,
                alpha=0.6,
                color=COLORS[key],
                label=f"{key} (median {np.median(d):.4g} ms)",
            )
        a.set_xlabel("one-way delay (ms)")
        a.set_ylabel("messages")
        legend_below(a)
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
                f"{key} {np.min(d):.4g} to {np.max(d):.4g} ms" for key, d in info["delays"].items()
            )
            cap += (
                f" This is a simulator log: the link delay is exactly the configured "
                f"{fields['delay']}, but a message is taken in only on the receiver's next "
                "control tick, and sender and receiver tick at their own periods (master "
                "and slave), so each measured delay is the configured one plus the wait for "
                "that tick: lines one tick apart, a comb, not jitter "
                f"({spans})."
            )
        save("e_delays", fig, cap)
    else:
        step("no delays")
        notes.append("no messages between master and slave in this log: no delay histogram")

    metrics = m.as_dict()
    for key, d in info["delays"].items():
        metrics[f"delay_{key}_ms_p50"] = float(np.median(d))
        metrics[f"delay_{key}_ms_p99"] = float(np.percentile(d, 99))
    dt = np.diff(s["t_ns"]) * 1e-3
    if len(dt):
        metrics["master_period_us_p50"] = float(np.median(dt))
        metrics["master_period_us_p99"] = float(np.percentile(dt, 99))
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
        for p, cap in figs.values()
    )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>ammt report: "
        f"{esc(ident)}</title><style>body{{font-family:sans-serif;"
        f"max-width:1100px;margin:auto}}table{{border-collapse:collapse}}td{{border:1px "
        f"solid #ccc;padding:2px 8px}}td.n{{text-align:right}}img{{max-width:100%}}"
        f"figcaption{{font-size:90%;color:#333}}</style></head><body>"
        f"<h1>ammt report</h1><p><b>{esc(ident)}</b></p>"
        f"<p>{'complete log' if info['complete'] else 'log cut off (recovered part)'}"
        f"; stability verdict: <b>{'stable' if m.stable else 'UNSTABLE'}</b> "
        f"(definition in bridge/control/metrics.py)</p>"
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
