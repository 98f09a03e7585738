"""Writing a run to disk: the time series as CSV, the paper-style figure as PNG."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from bridge.sim.simulator import COLUMNS, SimResult


def write_csv(result: SimResult, path: Path) -> Path:
    s = result.series
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        cols = [s[c] for c in COLUMNS]
        for row in zip(*cols, strict=True):
            w.writerow([f"{v:.9g}" for v in row])
    return path


def write_summary(result: SimResult, path: Path) -> Path:
    path.write_text(json.dumps(result.summary(), indent=2) + "\n")
    return path


def plot_run(result: SimResult, path: Path, title: str | None = None) -> Path:
    """Four panels like the paper's Figs. 8-14: (a) force and position over time, (b) force
    versus position, (c) master energy E_m, (d) model stiffness. Positions in mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, c = result.series, result.config
    t = s["t_s"]
    mm = 1e3
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    a = ax[0, 0]
    a.plot(t, s["f_m"], color="tab:blue", label="$f_m$ (master)")
    a.plot(t, s["f_e"], color="tab:red", label="$f_e$ (slave, measured)")
    a.set_xlabel("time (s)")
    a.set_ylabel("force (N)")
    a2 = a.twinx()
    a2.plot(t, s["x_m"] * mm, color="tab:blue", ls="--", lw=0.9, label="$x_m$")
    a2.plot(t, s["x_s"] * mm, color="tab:red", ls="--", lw=0.9, label="$x_s$")
    a2.set_ylabel("position along normal (mm)")
    h1, l1 = a.get_legend_handles_labels()
    h2, l2 = a2.get_legend_handles_labels()
    a.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8)
    a.set_title("(a) force and position over time")

    a = ax[0, 1]
    a.plot(s["x_m"] * mm, s["f_m"], color="tab:blue", label="master ($x_m$, $f_m$)")
    a.plot(s["x_s"] * mm, s["f_e"], color="tab:red", label="slave ($x_s$, $f_e$)")
    a.set_xlabel("position along normal (mm)")
    a.set_ylabel("force (N)")
    a.legend(fontsize=8)
    a.set_title("(b) force versus position")

    a = ax[1, 0]
    a.plot(t, s["E_m"] * 1e3, color="tab:green")
    a.axhline(0.0, color="k", lw=0.5)
    a.set_xlabel("time (s)")
    a.set_ylabel("$E_m$ (mJ)")
    a.set_title("(c) energy stored in the master, eq. (30)")

    a = ax[1, 1]
    k = np.where(s["master_mode"] > 0, s["k_md"], np.nan)
    a.plot(t, k / 1e3, color="tab:purple", drawstyle="steps-post")
    if 0 < len(result.jumps) <= 150:  # more marks than that hide the force trace
        ax[0, 0].plot(
            result.jumps[:, 0],
            np.interp(result.jumps[:, 0], t, s["f_m"]),
            "k|",
            ms=6,
            label="model updates",
        )
    a.set_xlabel("time (s)")
    a.set_ylabel("model stiffness $k_{md}$ (N/mm)")
    a.set_title("(d) estimated stiffness rendered by the master")

    m = result.metrics
    verdict = "stable" if m.stable else "UNSTABLE"
    fig.suptitle(
        title
        or (
            f"{c.scheme.value}, {c.task}, {c.env}, {c.delay_ms:g} ms one way, seed {c.seed}: "
            f"{verdict}; max jump {m.max_force_jump_N:.3g} N, e_em {m.e_em:.3g}, "
            f"e_te {m.e_te:.3g}"
        ),
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
