"""Figures of the reproduction runs (paper Figs. 3-4 layout): metric vs bits per slot, and trajectory panels."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from scc_net.record.plots import CTL, DPI, UNCTL, plt
from scc_net.core.scenario import Scenario
from scc_net.rate.assemble import build
from scc_net.core.sim import evaluate

STYLE = {  # scheme -> (colour, marker, linestyle)
    "pca": ("0.55", "x", ":"), "dpcm": ("black", "s", "-"), "dpcm-alloc": ("tab:pink", "d", "-"),
    "dpcm-alloc-l1": ("tab:purple", "d", ":"), "dpcm-alloc-l2": ("tab:gray", "d", ":"),
    "sdp-dpcm": ("tab:brown", "D", "-"), "sdp-dpcm-l2": ("tab:red", "D", ":"),
    "ae-l1": ("tab:blue", "o", "--"), "ae-l2": ("tab:orange", "o", "--"), "ae-l3": ("tab:green", "o", "--"),
    "gru-l1": ("tab:blue", "^", "-"), "gru-l2": ("tab:orange", "^", "-"), "gru-l3": ("tab:green", "^", "-"),
    "kae-l1": ("tab:cyan", "P", "--"), "kae-l2": ("gold", "P", "--"), "kae-l3": ("tab:olive", "P", "--"),
    "kgru-l1": ("navy", "*", "-"), "kgru-l2": ("darkorange", "*", "-"), "kgru-l3": ("darkgreen", "*", "-"),
}
CONTENDERS = ("dpcm", "dpcm-alloc", "dpcm-alloc-l1", "dpcm-alloc-l2", "sdp-dpcm", "sdp-dpcm-l2", "kae-l1", "kae-l2",
              "kae-l3", "kgru-l1", "kgru-l2", "kgru-l3")


def _level_bound(ax, res: dict, metric: str) -> None:
    """L1's bound under rec_mse, L2's (good regime) under est_mse: what no codec of any kind gets below."""
    lv = {"rec_mse": "L1", "est_mse": "L2"}.get(metric)
    if lv and lv in res.get("level_bounds", {}):
        bd = res["level_bounds"][lv]
        R = np.array(bd["rates"])
        keep = (R >= 2) & (R <= 20)
        line, = ax.plot(R[keep], np.array(bd["lb"])[keep], color="tab:purple", lw=1.5,
                        label=f"{lv} bound" + (" (good regime)" if lv == "L2" else "") + ": no code gets below")
        ax.legend(handles=[line], fontsize=7, loc="best")


def compression_figure(res: dict, path: Path) -> None:
    """Top: every scheme (log scale, the paper's codecs far above). Bottom: the classical and Kalman-aided
    codecs only, with the LQR cost as paired excess over uncompressed next to the bound's excess."""
    rows = res["rows"]
    uc = next(r for r in rows if r["scheme"] == "uc")
    none = next(r for r in rows if r["scheme"] == "none")
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
    panels = (("rec_mse", "reconstruction error  E‖y − ŷ‖²/N_y"), ("est_mse", "estimation error  E‖x − x̂‖²/8"),
              ("lqr_cost", "LQR cost per slot"))
    for ax, (m, label) in zip(axes[0], panels):
        for scheme, (c, mk, ls) in STYLE.items():
            pts = [r for r in rows if r["scheme"] == scheme]
            if pts:
                ax.plot([p["bits_per_slot"] for p in pts], [p[m] for p in pts], color=c, marker=mk, ls=ls, label=scheme)
        if m != "rec_mse":
            ax.axhline(uc[m], color="tab:red", lw=1, ls="-.", label="uc (1280 bits/slot)")
        _level_bound(ax, res, m)
        if m == "lqr_cost":
            for bd, ls in zip(res["bound"], ("-", ":")):
                R = np.array(bd["rates"])
                keep = (R >= 2) & (R <= 20)
                ax.plot(R[keep], np.array(bd["J_lb"])[keep], color="tab:purple", ls=ls, lw=1.5,
                        label=f"J_lb(R), {bd['regime']} regime" + (" (lower bound)" if bd["regime"] == "good" else
                                                                    " (not a bound)"))
        ax.set_yscale("log")
        ax.set(xlabel="bits per slot  R = N_z r", title=label, xticks=[3, 6, 9, 12, 15, 18])
        ax.grid(alpha=0.3)
        ax.text(0.02, 0.02, f"none: {none[m]:.3g}", transform=ax.transAxes, fontsize=8, color="0.3")
    axes[0, 2].legend(fontsize=6, ncol=3, loc="upper right")
    zoom = (("rec_mse", "reconstruction error (classical and Kalman-aided)"),
            ("est_mse", "estimation error (classical and Kalman-aided)"),
            ("lqr_cost_excess", "LQR cost − uncompressed, same noise (paired)"))
    for ax, (m, label) in zip(axes[1], zoom):
        for scheme in CONTENDERS:
            c, mk, ls = STYLE[scheme]
            pts = [r for r in rows if r["scheme"] == scheme]
            if pts:
                ax.plot([p["bits_per_slot"] for p in pts], [max(p[m], 1e-3) for p in pts], color=c, marker=mk, ls=ls,
                        label=scheme)
        _level_bound(ax, res, m)
        if m == "lqr_cost_excess":
            good = res["bound"][0]
            R = np.array(good["rates"])
            keep = (R >= 2) & (R <= 20)
            ax.plot(R[keep], np.maximum(np.array(good["J_lb"])[keep] - good["J_uc"], 1e-3), color="tab:purple",
                    lw=1.5, label="bound: J_lb(R) − J_uc, good regime")
        ax.set_yscale("log")
        ax.set(xlabel="bits per slot  R = N_z r", title=label, xticks=[3, 6, 9, 12, 15, 18])
        ax.grid(alpha=0.3)
    axes[1, 2].legend(fontsize=7, ncol=2, loc="upper right")
    fig.suptitle(f"{res['scenario']}: {res['episodes']} episodes x {res['slots']} slots per point, seed {res['seed']}, "
                 f"every scheme on the same noise")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def trajectory_panels(scn: Scenario, models: Path | None, seed: int, bits: int, path: Path) -> None:
    """Episode 0 of `seed`: true (solid) and estimated (dotted) paths of both vehicles, desired path grey."""
    r = bits // scn.sensors[0].n_z
    rows = (["uc", "gru-l1", "gru-l2", "gru-l3", "dpcm"], ["no-control", "ae-l1", "ae-l2", "ae-l3", "sdp-dpcm"],
            ["kgru-l1", "kgru-l2", "kgru-l3", "kae-l2", "kae-l3"])
    panels = [(s, None if s in ("uc", "no-control") else r) for row in rows for s in row]
    fig, axes = plt.subplots(3, 5, figsize=(20, 12))
    for ax, (scheme, rr) in zip(axes.flat, panels):
        tr = evaluate(*build(scn, scheme, rate=rr or 0, models=models), 1, seed, record=True).traj
        x, xh, xd = tr["x"][0], tr["x_hat"][0], tr["x_des"][0]
        ax.plot(xd[:, 0], xd[:, 1], color="0.6", lw=3, alpha=0.5, label="desired (ctl)")
        for o, c, name in ((0, CTL, "target 1 (controlled)"), (4, UNCTL, "target 2 (autonomous)")):
            ax.plot(x[:, o], x[:, o + 1], color=c, lw=1.2, label=f"{name} true")
            ax.plot(xh[:, o], xh[:, o + 1], color=c, lw=1, ls=":", label=f"{name} estimate")
        cost = float(tr["cost"][0].mean())
        ax.set_title(f"{scheme}" + (f" @ {bits} bits/slot" if rr else "") + f"   J = {cost:.1f}", fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"{scn.name}, episode 0 of seed {seed}: true (solid) and estimated (dotted) positions")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
