"""Figures of the reproduction runs (paper Figs. 3-4 layout): metric vs bits per slot, and trajectory panels."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import CTL, DPI, UNCTL, plt
from .rng import draw_tapes
from .scenario import Scenario
from .assemble import build
from .sim import rollout

STYLE = {  # scheme -> (colour, marker, linestyle)
    "pca": ("0.55", "x", ":"), "dpcm": ("black", "s", "-"), "sdp-dpcm": ("tab:brown", "D", "-"),
    "ae-l1": ("tab:blue", "o", "--"), "ae-l2": ("tab:orange", "o", "--"), "ae-l3": ("tab:green", "o", "--"),
    "gru-l1": ("tab:blue", "^", "-"), "gru-l2": ("tab:orange", "^", "-"), "gru-l3": ("tab:green", "^", "-"),
}


def compression_figure(res: dict, path: Path) -> None:
    rows = res["rows"]
    uc = next(r for r in rows if r["scheme"] == "uc")
    none = next(r for r in rows if r["scheme"] == "none")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    panels = (("rec_mse", "reconstruction error  E‖y − ŷ‖²/N_y"), ("est_mse", "estimation error  E‖x − x̂‖²/8"),
              ("lqr_cost", "LQR cost per slot"))
    for ax, (m, label) in zip(axes, panels):
        for scheme, (c, mk, ls) in STYLE.items():
            pts = [r for r in rows if r["scheme"] == scheme]
            if pts:
                ax.plot([p["bits_per_slot"] for p in pts], [p[m] for p in pts], color=c, marker=mk, ls=ls, label=scheme)
        if m != "rec_mse":
            ax.axhline(uc[m], color="tab:red", lw=1, ls="-.", label="uc (1280 bits/slot)")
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
    axes[2].legend(fontsize=7, ncol=2, loc="upper right")
    fig.suptitle(f"{res['scenario']}: {res['episodes']} episodes x {res['slots']} slots per point, seed {res['seed']}, "
                 f"every scheme on the same noise")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def trajectory_panels(scn: Scenario, models: Path | None, seed: int, bits: int, path: Path) -> None:
    """Episode 0 of `seed`: true (solid) and estimated (dotted) paths of both vehicles, desired path grey."""
    r = bits // scn.sensors[0].n_z
    rows = (["uc", "gru-l1", "gru-l2", "gru-l3", "dpcm"], ["no-control", "ae-l1", "ae-l2", "ae-l3", "sdp-dpcm"])
    panels = [(s, None if s in ("uc", "no-control") else r) for row in rows for s in row]
    fig, axes = plt.subplots(2, 5, figsize=(20, 8))
    tapes = draw_tapes(scn, seed, 1, scn.slots)
    for ax, (scheme, rr) in zip(axes.flat, panels):
        sys_, pol = build(scn, scheme, rate=rr or 0, models=models)
        tr = rollout(sys_, pol, tapes, scn.slots, hash_codewords=False, record=True).traj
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
