"""Figures of one emulator run, from its MCAP recording: `scc-net plot FILE [--out DIR]`.

    trajectories.png  the scene: true, estimated and desired paths of the objects with a planar position
                      (coloured by role, labelled by name); every other object's states over time
    bits.png          bits per sensor per slot (granted, admitted), bad noise state shaded; virtual queue V
    cost.png          per-slot LQR cost J_t and its running mean; estimation error against the filter's Sigma

A truncated recording is plotted up to its last complete slot and says so in every title.
"""
from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.patheffects import withStroke  # noqa: E402

from scc_net.core import layout  # noqa: E402
from scc_net.record.recording import Recording  # noqa: E402

CTL, UNCTL = "tab:blue", "tab:red"  # as in the paper's Fig. 3
PASSIVE = "tab:green"
ROLE_COLORS = {"controlled": CTL, "autonomous": UNCTL, "passive": PASSIVE}  # an object's colour
BAD = "#fbd3bd"  # shading of slots in the bad noise state
GRANT = "0.62"  # granted bits: a grey step area under the admitted line
SMOOTH_ABOVE = 150  # slots: above this, admitted bits are drawn as a moving mean
DPI = 130
FILES = ("trajectories.png", "bits.png", "cost.png")


# ---------------------------------------------------------------- helpers


def _title(rec: Recording, what: str) -> tuple[str, str | None]:
    """The figure's title (what, scenario, scheme, seed, budget, run id) and, if truncated, a warning line."""
    spec = rec.spec
    scn = spec.get("scenario", {}).get("name", "?")
    if spec.get("budget") is not None:
        rate = f"budget R = {spec['budget']:g} bits/slot"
    elif spec.get("rate") is not None:
        rate = f"rate r = {spec['rate']} bits/element"
    else:
        rate = f"policy {spec.get('policy') or 'default'}"
    head = (f"{what}: {scn} · scheme {spec.get('scheme', '?')} · seed {spec.get('seed', '?')} · {rate}\n"
            f"run {spec.get('run_id', '?')}")
    if not rec.truncated:
        return head, None
    reason = textwrap.shorten(rec.truncated, 95, placeholder=" ...")
    return head, f"TRUNCATED recording: {rec.complete_slots} of {spec.get('slots', '?')} slots plotted\n({reason})"


def _suptitle(fig: Figure, rec: Recording, what: str) -> None:
    head, warn = _title(rec, what)
    if warn is None:
        fig.suptitle(head, fontsize=11)
    else:
        fig.suptitle(head + "\n" + warn, fontsize=10.5, color="firebrick")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True in a 1-D boolean array."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[::2].tolist(), d[1::2].tolist()))


def _moving_mean(v: np.ndarray, w: int) -> np.ndarray:
    """Moving mean over w slots, len(v) - w + 1 values (full windows only)."""
    return np.convolve(v, np.ones(w) / w, "valid")


def _lost(rec: Recording, T: int) -> dict[int, tuple[list[int], list[int]]]:
    """Per sensor: origin slots and bits of the codewords the link admitted and then lost."""
    out: dict[int, tuple[list[int], list[int]]] = {}
    for r in rec.topic("link/rx/"):
        b = r.body
        if b.get("status") == "LOST" and 0 <= b.get("origin_slot", -1) < T:
            sl, bits = out.setdefault(int(b["sensor"]), ([], []))
            sl.append(int(b["origin_slot"]))
            bits.append(int(b["bits"]))
    return out


def _maybe_log(ax, v: np.ndarray, decades: float = 2.0) -> None:
    """Log y scale if the positive values span more than `decades` (from the 2nd percentile up, so a
    near-zero first slot does not decide), with the axis clipped there."""
    pos = v[np.isfinite(v) & (v > 0)]
    if len(pos) > 1:
        lo, hi = np.percentile(pos, 2), pos.max()
        if hi / lo > 10 ** decades:
            ax.set_yscale("log")
            ax.set_ylim(lo / 2, hi * 2)


def _empty(ax, msg: str = "no complete slot in the recording") -> None:
    ax.text(0.5, 0.5, msg, ha="center", va="center", transform=ax.transAxes, color="0.4")


def _slot_axis(ax, dt: float | None) -> None:
    ax.set_xlabel("slot t" + (f"   (dt = {dt:g} s)" if dt else ""))


# a panel's legend in its title row, right-aligned, so that it never hides data
_ABOVE = dict(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=2, frameon=False, fontsize=9,
              borderaxespad=0.1, borderpad=0.2)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# ---------------------------------------------------------------- figures


def _plane(ax, parts: list[layout.Part], d: dict[str, np.ndarray]) -> None:
    """The planar objects' paths: true solid, estimate dotted, desired dashed (a passive object has
    none), start and end marked, each labelled with its name at its end."""
    T = len(d["x"])
    for p in parts if T else []:
        color, sl = ROLE_COLORS[p.role], slice(p.start, p.start + 2)
        x, xh = d["x"][:, sl], d["x_hat"][:, sl]
        if p.role != "passive":
            ax.plot(d["x_des"][:, p.start], d["x_des"][:, p.start + 1], ls="--", lw=1.3, color=color, alpha=0.75)
        ax.plot(xh[:, 0], xh[:, 1], ls=":", lw=1.4, color=color)
        ax.plot(x[:, 0], x[:, 1], ls="-", lw=1.2, color=color, alpha=0.85)
        ax.plot(*x[0], "o", ms=8, mfc="white", mec=color, mew=2, zorder=5)
        ax.plot(*x[-1], "s", ms=7, color=color, zorder=5)
        ax.annotate(p.name, x[-1], xytext=(5, 4), textcoords="offset points", color=color, fontsize=8.5, zorder=6,
                    path_effects=[withStroke(linewidth=2.5, foreground="white")])  # legible across other paths
    if T == 0:
        _empty(ax)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]")
    k = dict(color="0.25")
    roles = [(r, [p.name for p in parts if p.role == r]) for r in ROLE_COLORS]
    handles = [Line2D([], [], color=ROLE_COLORS[r], lw=3, label=textwrap.shorten(f"{r}: {', '.join(names)}", 40,
                                                                                  placeholder=" ..."))
               for r, names in roles if names]
    handles += [Line2D([], [], ls="-", lw=1.2, label="true  x", **k),
                Line2D([], [], ls=":", lw=1.4, label="estimate  x̂", **k),
                Line2D([], [], ls="--", lw=1.3, label="desired  x_des", **k),
                Line2D([], [], ls="", marker="o", ms=8, mfc="white", mec="0.25", mew=2, label="start"),
                Line2D([], [], ls="", marker="s", ms=7, label=f"end (slot {max(T - 1, 0)})", **k)]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=9)


def _states(ax, p: layout.Part, d: dict[str, np.ndarray], dt: float | None) -> None:
    """An object without a planar position: each state over the slots, true solid, estimate dashed."""
    T = len(d["x"])
    t = np.arange(T)
    for j, name in enumerate(p.state_names if T else ()):
        ax.plot(t, d["x"][:, p.start + j], color=f"C{j}", lw=1.2, label=name)
        ax.plot(t, d["x_hat"][:, p.start + j], color=f"C{j}", lw=1.2, ls="--")
    if T:
        ax.legend(**{**_ABOVE, "ncols": len(p.state_names)})
        ax.set_xlim(-0.5, T - 0.5)
    else:
        _empty(ax)
    ax.set_title(f"{p.name} ({p.role}, {p.dynamics}): true solid, estimate dashed", fontsize=9, loc="left", pad=3)
    ax.grid(True, alpha=0.3)
    _slot_axis(ax, dt)


def plot_trajectories(rec: Recording, d: dict[str, np.ndarray], path: Path) -> Path:
    parts = layout.parts(rec.spec["scenario"])
    planar, others = [p for p in parts if p.planar], [p for p in parts if not p.planar]
    heights = ([3.0] if planar else []) + [1.0] * len(others)
    fig = plt.figure(figsize=(8.5 if not others else 10, (7.4 if planar else 1.6) + 2.6 * len(others)),
                     layout="constrained")
    axes = fig.subplots(len(heights), 1, gridspec_kw={"height_ratios": heights}, squeeze=False)[:, 0]
    if planar:
        _plane(axes[0], planar, d)
    for ax, p in zip(axes[1:] if planar else axes, others):
        _states(ax, p, d, rec.spec["scenario"].get("dt"))
    _suptitle(fig, rec, "Trajectories")
    return _save(fig, path)


def _sees(sees, parts: list[layout.Part]) -> str:
    """The objects a sensor sees, by name: `sees` is a list of names, or one of the paper's words
    both (every object), ctl (the controlled ones), unctl (the others)."""
    if isinstance(sees, str):
        names = [p.name for p in parts if sees == "both" or (p.role == "controlled") == (sees == "ctl")]
    else:
        names = [str(n) for n in sees]
    return textwrap.shorten(", ".join(names), 60, placeholder=" ...")


def plot_bits(rec: Recording, d: dict[str, np.ndarray], path: Path) -> Path:
    S, T = rec.n_sensors, len(d["x"])
    sensors = rec.spec["scenario"]["sensors"]
    parts = layout.parts(rec.spec["scenario"])
    n_z = np.array([int(s.get("n_z", 1)) for s in sensors], float)
    granted = d["r"] * n_z[None, :]
    admitted, offered = d["bits_admitted"], d["bits_offered"]
    t = np.arange(T)
    fig, axes = plt.subplots(S + 1, 1, figsize=(10, 1.55 * S + 2.9), sharex=True, layout="constrained",
                             gridspec_kw={"height_ratios": [1] * S + [1.3]})
    top = max(1.0, float(np.nanmax(np.concatenate([granted.ravel(), admitted.ravel(), offered.ravel(), [0]]))))
    # many slots: admitted bits as a moving mean over a multiple of 4 slots, so that time-sharing
    # patterns of period 2 or 4 average out instead of zigzagging
    w = 1 if T <= SMOOTH_ABOVE else 4 * int(np.ceil(T / 280))
    lost = _lost(rec, T)
    for s, ax in enumerate(axes[:S]):
        for a, b in _runs(d["bad"][:, s]):
            ax.axvspan(a - 0.5, b - 0.5, color=BAD, lw=0, zorder=0)
        if T:
            ax.fill_between(t, granted[:, s], step="mid", color=GRANT, alpha=0.55, lw=0, zorder=1)
            if w == 1:
                ax.step(t, admitted[:, s], where="mid", color=CTL, lw=1.3, zorder=3)
            else:
                ax.plot(t[: T - w + 1] + (w - 1) / 2, _moving_mean(admitted[:, s], w), color=CTL, lw=1.6, zorder=3)
            rej = np.flatnonzero(admitted[:, s] < offered[:, s])
            ax.plot(rej, offered[rej, s], "x", color="firebrick", ms=5, mew=1.3, zorder=4)
            ls, lb = lost.get(s, ([], []))
            ax.plot(ls, lb, "v", color="darkorange", mec="saddlebrown", mew=0.6, ms=5, zorder=4)
        else:
            _empty(ax)
        link = sensors[s].get("link")
        sees = f", sees {_sees(sensors[s]['sees'], parts)}" if "sees" in sensors[s] else ""
        desc = f"sensor {s}  (n_z = {int(n_z[s])}" + sees
        desc += (", link " + ", ".join(f"{k}={v}" for k, v in link.items()) if link else "") + ")"
        mean = f"mean {granted[:, s].mean():.2f} granted, {admitted[:, s].mean():.2f} admitted" if T else ""
        ax.set_title(desc, fontsize=9, loc="left", pad=3)
        ax.set_title(mean, fontsize=8.5, loc="right", pad=3, color="0.3")
        ax.set_ylim(-0.05 * top, top * 1.15)
        ax.set_ylabel("bits")
        ax.grid(True, axis="y", alpha=0.3)
    axq = axes[S]
    budget = rec.spec.get("budget")
    if T and np.isfinite(d["V"]).any():
        axq.plot(t, d["V"], color="tab:purple", lw=1.0 if T > SMOOTH_ABOVE else 1.5, zorder=3)
        axq.axhline(0, color="0.3", lw=0.8, ls="--", zorder=2)
        tot = granted.sum(1).mean()
        note = (f"budget R = {budget:g} bits/slot;  mean granted Σ_s r·n_z = {tot:.3g} bits/slot"
                if budget is not None else f"no budget (fixed rate);  mean granted {tot:.3g} bits/slot")
        axq.text(0.01, 0.95, note, transform=axq.transAxes, va="top", fontsize=9,
                 bbox=dict(boxstyle="round,pad=0.3", fc="white", ec="0.7", alpha=0.9))
        lo, hi = np.nanmin(d["V"]), np.nanmax(d["V"])
        pad = max(1.0, 0.15 * (hi - lo))
        axq.set_ylim(lo - pad, hi + 2.2 * pad)  # headroom for the note
    else:
        _empty(axq, "no virtual queue in the recording" if T else "no complete slot in the recording")
    axq.set_title("virtual queue  V_{t+1} = V_t + Σ_s R_t^s − R", fontsize=9, loc="left", pad=3)
    axq.set_ylabel("V [bits]")
    axq.grid(True, alpha=0.3)
    _slot_axis(axq, rec.spec["scenario"].get("dt"))
    if T:
        axq.set_xlim(-0.5, T - 0.5)
    handles = [Patch(fc=GRANT, alpha=0.55, label="granted  r·n_z"),
               Line2D([], [], color=CTL, lw=1.5,
                      label="admitted" + (f" ({w}-slot mean)" if w > 1 else "")),
               Line2D([], [], ls="", marker="x", color="firebrick", mew=1.3, label="offered, rejected by the shim"),
               Line2D([], [], ls="", marker="v", color="darkorange", mec="saddlebrown", mew=0.6,
                      label="admitted, lost on the link"),
               Patch(fc=BAD, label="bad noise state")]
    fig.legend(handles=handles, loc="outside lower center", ncols=5, frameon=False, fontsize=9)
    _suptitle(fig, rec, "Bits per sensor")
    return _save(fig, path)


def plot_cost(rec: Recording, d: dict[str, np.ndarray], path: Path) -> Path:
    T = len(d["x"])
    n_x = sum(p.n for p in layout.parts(rec.spec["scenario"]))
    t = np.arange(T)
    fig, (axc, axe, axs) = plt.subplots(3, 1, figsize=(10, 9), sharex=True, layout="constrained",
                                        gridspec_kw={"height_ratios": [1.2, 1, 1]})
    if T == 0:
        for ax in (axc, axe, axs):
            _empty(ax)
    else:
        cost = d["cost"]
        run_mean = np.cumsum(cost) / (t + 1)
        axc.plot(t, cost, color=CTL, lw=0.9, alpha=0.75, label="J_t = eᵀQe + uᵀRu")
        axc.plot(t, run_mean, color="black", lw=1.8, label=f"running mean  (final {run_mean[-1]:.4g})")
        _maybe_log(axc, cost)
        axc.legend(**_ABOVE)

        err = d["x"] - d["x_hat"]
        mse = (err ** 2).sum(1) / n_x
        tr = np.trace(d["Sigma"], axis1=1, axis2=2)
        axe.plot(t, mse, color=UNCTL, lw=1.0, label=f"‖x − x̂‖²/{n_x}  (mean {mse.mean():.4g})")
        axe.plot(t, tr / n_x, color="0.2", lw=1.4, ls="--", label=f"tr Σ / {n_x}  (filter's expected value)")
        _maybe_log(axe, np.concatenate([mse, tr / n_x]))
        axe.legend(**_ABOVE)

        nrm = np.sqrt((err ** 2).sum(1))
        axs.plot(t, nrm, color=UNCTL, lw=1.0, label="‖x − x̂‖")
        axs.plot(t, np.sqrt(np.maximum(tr, 0)), color="0.2", lw=1.4, ls="--", label="√tr Σ  (reference)")
        axs.legend(**_ABOVE)
        axs.set_xlim(-0.5, T - 0.5)
    axc.set_title("LQR cost of the controlled objects (true deviation)", fontsize=9, loc="left", pad=3)
    axc.set_ylabel("J_t")
    axe.set_title(f"estimation error (squared, per state element: n_x = {n_x})", fontsize=9, loc="left", pad=3)
    axe.set_ylabel("[(state units)²]")
    axs.set_title("estimation error norm against the filter's √tr Σ", fontsize=9, loc="left", pad=3)
    axs.set_ylabel("[state units]")
    for ax in (axc, axe, axs):
        ax.grid(True, alpha=0.3, which="major")
    _slot_axis(axs, rec.spec["scenario"].get("dt"))
    _suptitle(fig, rec, "Cost and estimation")
    return _save(fig, path)


def plot_recording(recording: Recording, out_dir: Path | str) -> list[Path]:
    """Write trajectories.png, bits.png and cost.png for a recording into out_dir; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = recording.series()
    with plt.rc_context({"font.size": 9.5, "axes.titlesize": 10, "legend.handlelength": 2.4}):
        return [plot_trajectories(recording, d, out / FILES[0]),
                plot_bits(recording, d, out / FILES[1]),
                plot_cost(recording, d, out / FILES[2])]
