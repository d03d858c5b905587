"""`scc-net reproduce rate`: the paper's multi-sensor result (Fig. 5, Table II) against the model-based allocator.

On paper-multi, for R ∈ {2, 4, 8, 12, 16} bits per slot, every policy runs on the same
noise (seed streams keyed by seed and episode), with
    uc                         uncompressed, no budget (the reference)
    equal × codecs             equal split, with dpcm, dpcm-alloc(-l1, -l2), each level's kGRU-AE and the paper's
                               GRU-AE
    greedy-l1..3 × codecs      drift-plus-penalty on a Kalman model, no learning (dpcm, dpcm-alloc, the level's
                               own dpcm-alloc, kgru-l*)
    bc-l1..3[-…]               the PPO runs' clones of greedy (equal at L1), before any PPO
    ppo-l1..3[-…]              the shipped agents: over their level's kgru codecs (the paper's
                               pairing), -dpcm over dpcm, and over the level's own dpcm-alloc
                               (ppo-l1-dpcm-alloc-l1, ppo-l2-dpcm-alloc-l2, ppo-l3-dpcm-alloc)
    ppo-scratch-l1..3-dpcm     the paper's recipe (random init), for the record
    --policy P                 any other policy (a user's class), with dpcm
Writes into --out: rate.json / rate.md (every point, with its distance to the bound in bits),
allocation.md (average bits per sensor in each of the four noise scenarios at R = 4, the
paper's Table II layout), claims.md and rate.png (reconstruction error, estimation error,
LQR cost against R, with the all-good regime's bound).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from scc_net.codecs.registry import ALLOC_SCHEME
from scc_net.core.bound import bits_to_bound, format_bits_to_bound, lower_bound, steady_state
from scc_net.core.levels import LEVELS
from scc_net.core.scenario import Scenario, load
from scc_net.rate.assemble import build
from scc_net.rate.ppo import BUDGETS  # the agents' training budgets
from scc_net.rate.registry import level_scheme
from scc_net.study.compare import compare_point
from scc_net.study.reproduce import sem

SCENARIO = "paper-multi"
TABLE_BUDGET = 4.0
DIVERGED = 10  # an LQR cost over 10x the uncompressed one: the loop has lost the vehicle
BOUND_GRID = np.geomspace(0.25, 64, 49)


def paper_scheme(level: str) -> str:
    return f"gru-{level.lower()}"


# The three families of shipped agents: tag -> level -> (agent name suffix, the codecs it runs over).
FAMILIES = {
    "each level's kgru codecs": {lv: ("", level_scheme(lv)) for lv in LEVELS},
    "dpcm codecs": {lv: ("-dpcm", "dpcm") for lv in LEVELS},
    "each level's dpcm-alloc codes": {lv: ("-" + ALLOC_SCHEME[lv], ALLOC_SCHEME[lv]) for lv in LEVELS},
}


def agents(level: str) -> list[tuple[str, str]]:
    """(policy, scheme) of a level's trained agents and their clones of greedy, as shipped."""
    lo = level.lower()
    return [(f"{kind}-{lo}{suffix}", scheme) for suffix, scheme in (f[level] for f in FAMILIES.values())
            for kind in ("bc", "ppo")] + [(f"ppo-scratch-{lo}-dpcm", "dpcm")]


def points(extra: tuple[str, ...] = ()) -> list[tuple[str, str, float | None]]:
    """(policy, scheme, R) of every evaluation."""
    pts: list[tuple[str, str, float | None]] = [("uc", "uc", None)]
    for R in BUDGETS:
        pts += [("equal", "dpcm", R)] + [("equal", ALLOC_SCHEME[lv], R) for lv in ("L3", "L1", "L2")]
        pts += [("equal", f(lv), R) for f in (level_scheme, paper_scheme) for lv in LEVELS]
        pts += [(f"greedy-{lv.lower()}", s, R) for lv in LEVELS
                for s in dict.fromkeys(("dpcm", "dpcm-alloc", ALLOC_SCHEME[lv], level_scheme(lv)))]
        pts += [(pol, s, R) for lv in LEVELS for pol, s in agents(lv)]
        pts += [(pol, "dpcm", R) for pol in extra]
    return pts


def _point(p: tuple[str, str, float | None], scn: Scenario, episodes: int, seed: int, models: Path | None) -> dict:
    """One point, `compare`'s with the allocation: means, SEMs, bits per sensor in each noise segment, the
    per-episode metrics for pairing."""
    torch.set_num_threads(1)  # a pool worker: the points run in parallel processes
    policy, scheme, R = p
    q = ("uc", "fixed", "rate", 0) if policy == "uc" else (scheme, policy, "budget", R)
    row = compare_point(q, scn, episodes, seed, models, None, allocation=True)
    per_ep = row["_episode_bits"]
    return {"policy": policy, "scheme": scheme, "budget": R, "bits_per_slot": float(per_ep.mean()),
            "max_episode_bits_per_slot": float(per_ep.max()),
            "budget_met": None if R is None else bool(per_ep.max() <= R * 1.01 + 1e-9),
            "lqr_cost": row["lqr_cost"], "lqr_cost_sem": sem(row["_cost"]),
            "est_mse": row["est_mse"], "rec_mse": row["rec_mse"],
            "alloc": row["alloc"], "_per": {"lqr_cost": row["_cost"], "est_mse": row["_est"], "rec_mse": row["_rec"]}}


def _aided(policy: str) -> bool:
    """Runs the greedy allocator every slot (the slow points)."""
    return policy.startswith(("greedy", "bc-")) or (policy.startswith("ppo-") and "scratch" not in policy)


def rate(out: Path, models: Path | None = None, episodes: int = 64, seed: int = 0, progress: bool = True,
         jobs: int = 2, extra: tuple[str, ...] = (), executor=None, resume: bool = False) -> dict:
    from scc_net.study.points import run_points

    scn = load(SCENARIO)
    for pol in extra:  # a bad name fails here, by name, not in a pool worker
        build(scn, "dpcm", pol, budget=BUDGETS[0], models=models)
    t0 = time.perf_counter()
    pts = points(extra)
    order = {p: i for i, p in enumerate(pts)}
    todo = sorted(pts, key=lambda p: (not _aided(p[0]), -(p[2] or 0)))  # slowest first
    rows = run_points("rate", todo, _point, dict(scn=scn, episodes=episodes, seed=seed, models=models), out,
                      executor or jobs, resume=resume, progress=progress, watch=(models,), desc="reproduce rate")
    rows.sort(key=lambda r: order[(r["policy"], r["scheme"], r["budget"])])
    per = {(r["policy"], r["scheme"], r["budget"]): r.pop("_per") for r in rows}
    uc_cost = per["uc", "uc", None]["lqr_cost"]
    ss = steady_state(scn, "good")  # the all-good regime: a valid lower bound for the switching noise
    bound = {"regime": "good", "J_uc": ss["J_uc"], "rates": BOUND_GRID.tolist(), "J_lb": lower_bound(ss, BOUND_GRID)}
    for row in rows:
        ex_cost = per[row["policy"], row["scheme"], row["budget"]]["lqr_cost"] - uc_cost
        row |= {"lqr_cost_excess": float(ex_cost.mean()), "lqr_cost_excess_sem": sem(ex_cost)}
        if row["budget"] is not None:
            row["bits_to_bound"], row["bits_to_bound_at_least"] = bits_to_bound(
                row["lqr_cost"], rows[0]["lqr_cost"], BOUND_GRID, np.array(bound["J_lb"]) - ss["J_uc"],
                row["bits_per_slot"])
    res = {"scenario": scn.name, "episodes": episodes, "seed": seed, "slots": scn.slots, "bound": bound,
           "models": str(models) if models else "models/", "budgets": list(BUDGETS), "extra": list(extra),
           "segments": [["bad" if b else "good" for b in bad] for _, bad in scn.noise.segments], "rows": rows}
    res["claims"] = claims(res, per)
    out.mkdir(parents=True, exist_ok=True)
    res["wall_s"] = time.perf_counter() - t0
    (out / "rate.json").write_text(json.dumps(res, indent=1) + "\n")
    (out / "rate.md").write_text(table_md(res))
    (out / "allocation.md").write_text(allocation_md(res))
    (out / "claims.md").write_text(claims_md(res["claims"]))
    rate_figure(res, out / "rate.png")
    return res


def _at(res: dict, policy: str, scheme: str, R: float | None = TABLE_BUDGET) -> dict:
    return next(r for r in res["rows"] if r["policy"] == policy and r["scheme"] == scheme and r["budget"] == R)


def _bad(res: dict) -> np.ndarray:
    """(segments, S) True where sensor s is in the bad state."""
    return np.array([[st == "bad" for st in seg] for seg in res["segments"]])


def _paired(per: dict, a: tuple, b: tuple, metric: str) -> tuple[float, float]:
    """Mean and SEM of a − b on the same episodes."""
    d = per[a][metric] - per[b][metric]
    return float(d.mean()), sem(d)


def claims(res: dict, per: dict) -> list[dict]:
    """The paper's claims at R = 4 and the project's own targets, each held or not, with the numbers."""
    uc = _at(res, "uc", "uc", None)["lqr_cost"]
    out = [c for tag in FAMILIES for c in _family_claims(res, per, uc, tag)]
    return out + _budget_claims(res, uc)


def _claim(claim: str, holds: bool, detail: str) -> dict:
    return {"claim": claim, "holds": bool(holds), "detail": detail}


def _family_claims(res: dict, per: dict, uc: float, tag: str) -> list[dict]:
    """One family of agents: the paper's cost claims at R = 4, its allocation claims, and each agent against
    its teacher and its clone."""
    fam, bad = FAMILIES[tag], _bad(res)
    sch = {lv: scheme for lv, (_, scheme) in fam.items()}
    name = {lv: f"ppo-{lv.lower()}{suffix}" for lv, (suffix, _) in fam.items()}
    ppo = {lv: _at(res, name[lv], sch[lv]) for lv in LEVELS}
    J = {lv: ppo[lv]["lqr_cost"] for lv in LEVELS}
    gap = (J["L3"] / uc - 1) * 100
    out = [_claim(f"[{tag}] R = 4: L3's LQR cost within 33% of uncompressed (paper 33.0%)", gap <= 33.0,
                  f"{name['L3']} {J['L3']:.4g} vs uc {uc:.4g}: {gap:+.1f}%" + _diverged(J["L3"], uc))]
    for lv, paper in (("L1", 71.5), ("L2", 14.1)):
        red = (1 - J["L3"] / J[lv]) * 100
        stable = max(J["L3"], J[lv]) <= DIVERGED * uc  # comparing two diverged loops says nothing
        out.append(_claim(f"[{tag}] R = 4: L3's LQR cost at least {paper}% below {lv}'s (paper {paper}%)",
                          stable and red >= paper, f"{name['L3']} {J['L3']:.4g} vs {name[lv]} {J[lv]:.4g}: "
                          f"{red:.1f}% below" + _diverged(max(J["L3"], J[lv]), uc)))
    share = {lv: np.array(ppo[lv]["alloc"]) for lv in LEVELS}  # (segments, S)
    ctl = share["L3"][:, :2].sum() / max(share["L3"].sum(), 1e-12) * 100
    out.append(_claim(f"[{tag}] L3 gives nearly all bits (>= 90%) to sensors 1-2 (paper 97%)", ctl >= 90,
                      f"{ctl:.1f}% of {name['L3']}'s bits go to sensors 1-2"))
    good = share["L2"][~bad].sum() / max(share["L2"].sum(), 1e-12) * 100
    out.append(_claim(f"[{tag}] L2 favours sensors in the good state (> 50% of bits; paper 76%)", good > 50,
                      f"{good:.1f}% of {name['L2']}'s bits go to good-state sensors"))
    spread = {lv: float(share[lv].mean(0).std()) for lv in LEVELS}
    out.append(_claim(f"[{tag}] L1 spreads bits most evenly across sensors (least std of the average per sensor)",
                      spread["L1"] < min(spread["L2"], spread["L3"]),
                      ", ".join(f"{lv} {v:.2f}" for lv, v in spread.items()) + " bits"))
    for lv, rival, metric in (("L3", "greedy-l3", "lqr_cost"), ("L2", "greedy-l2", "est_mse"), ("L1", "equal", "rec_mse")):
        out += _agent_claims(res, per, tag, name[lv], sch[lv], rival, metric)
    return out


def _agent_claims(res: dict, per: dict, tag: str, agent: str, scheme: str, rival: str, metric: str) -> list[dict]:
    """A deployed agent never above its teacher, and (what PPO and the gate add) below teacher and clone somewhere."""
    clone = "bc" + agent[3:]
    diffs = {R: _paired(per, (agent, scheme, R), (rival, scheme, R), metric) for R in res["budgets"]}
    gain = {R: _paired(per, (agent, scheme, R), (clone, scheme, R), metric) for R in res["budgets"]}
    said = lambda d: "; ".join(f"R={R:g}: {m:+.3g} ± {e:.2g}" for R, (m, e) in d.items())  # noqa: E731
    return [_claim(f"[{tag}] Target: {agent} at or below {rival} on {metric} at every budget "
                   "(paired difference <= 2 SEM)", all(m <= 2 * e for m, e in diffs.values()), said(diffs)),
            _claim(f"[{tag}] The deployed agent beats its teacher ({agent} below {rival} on {metric} by more than "
                   "2 SEM at some budget: what PPO and the gate add to the classical allocator)",
                   any(m < -2 * e for m, e in diffs.values()), said(diffs)),
            _claim(f"[{tag}] The deployed agent beats its clone ({agent}, PPO gated to its teacher where no gain "
                   f"was shown, below {clone} on {metric} by more than 2 SEM at some budget)",
                   any(m < -2 * e for m, e in gain.values()), said(gain))]


def _budget_claims(res: dict, uc: float) -> list[dict]:
    """The project's targets over every policy: near uc at R = 4, nothing diverges at the lowest budget, every
    budget met."""
    at4 = [r for r in res["rows"] if r["budget"] == TABLE_BUDGET]
    best = min(at4, key=lambda r: r["lqr_cost"])
    gap = (best["lqr_cost"] / uc - 1) * 100
    out = [_claim("Target: R = 4, the best policy with the best codec within 10% of uncompressed LQR cost", gap <= 10,
                  f"{best['policy']} + {best['scheme']}: {best['lqr_cost']:.4g} vs uc {uc:.4g}, {gap:+.1f}%"
                  + (f"; {best['bits_to_bound']:.1f} bits per slot from the bound" if best.get("bits_to_bound") else ""))]
    low = min(res["budgets"])
    for who, pick in (("shipped agent", lambda p: p.startswith(("ppo-", "bc-"))),
                      ("agent of today's recipe (ppo-*, bc-*, not the paper's ppo-scratch-*)",
                       lambda p: p.startswith(("ppo-", "bc-")) and "scratch" not in p)):
        rows = [r for r in res["rows"] if r["budget"] == low and pick(r["policy"])]
        worst = max(rows, key=lambda r: r["lqr_cost"])
        out.append(_claim(f"Target: no {who} diverges at R = {low:g} (LQR cost under {DIVERGED}x uc)",
                          worst["lqr_cost"] <= DIVERGED * uc,
                          f"worst: {worst['policy']} + {worst['scheme']} {worst['lqr_cost']:.4g}"))
    met = [r for r in res["rows"] if r["budget"] is not None]
    out.append(_claim("Every policy meets its budget in every episode (bits per slot <= 1.01 R)",
                      all(r["budget_met"] for r in met),
                      f"{sum(r['budget_met'] for r in met)}/{len(met)} points; worst episode at "
                      f"{max(r['max_episode_bits_per_slot'] / r['budget'] for r in met):.4f} R"))
    return out


def _diverged(J: float, uc: float) -> str:
    return f" (diverged: over {DIVERGED}x uc)" if J > DIVERGED * uc else ""


def _pm(v: float, s: float) -> str:
    return f"{v:.4g} ± {s:.2g}"


def table_md(res: dict) -> str:
    lines = [f"# Rate adaptation on {res['scenario']}: {res['episodes']} episodes x {res['slots']} slots per point, "
             f"seed {res['seed']}", "",
             "excess = LQR cost minus the uncompressed cost on the same noise (paired). bits to bound = R − R_lb, "
             "where the all-good regime's bound has the same excess J_lb(R_lb) − J_uc ('>': below the grid's "
             "0.25 bits).", "",
             "| R | policy | codecs | bits/slot | lqr_cost ± sem | excess ± sem | bits to bound | est_mse | rec_mse "
             "| budget met |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        R = "-" if r["budget"] is None else f"{r['budget']:g}"
        btb = format_bits_to_bound(r, nd=2)
        lines.append(f"| {R} | {r['policy']} | {r['scheme']} | {r['bits_per_slot']:.3f} | "
                     f"{_pm(r['lqr_cost'], r['lqr_cost_sem'])} | {_pm(r['lqr_cost_excess'], r['lqr_cost_excess_sem'])}"
                     f" | {btb} | {r['est_mse']:.4g} | {r['rec_mse']:.4g} | "
                     f"{'-' if r['budget_met'] is None else r['budget_met']} |")
    return "\n".join(lines) + "\n"


def allocation_md(res: dict) -> str:
    """Average bits per sensor per noise scenario at R = 4, one block per level (paper Table II)."""
    segs = res["segments"]
    head = " | ".join(f"Scen. {i + 1} [{'/'.join(st[0] for st in seg)}]" for i, seg in enumerate(segs))
    lines = [f"# Average bits per sensor at R = {TABLE_BUDGET:g} ({res['episodes']} episodes)", ""]
    blocks = [(f"ppo over {tag}", lambda lv, fam=fam: (f"ppo-{lv.lower()}{fam[lv][0]}", fam[lv][1]))
              for tag, fam in FAMILIES.items()]
    blocks += [("greedy over dpcm", lambda lv: (f"greedy-{lv.lower()}", "dpcm")),
               ("the paper's recipe (ppo-scratch) over dpcm", lambda lv: (f"ppo-scratch-{lv.lower()}-dpcm", "dpcm"))]
    for title, pick in blocks:
        lines += [f"## {title}", "", f"| level | sensor | {head} |", "|---|---|" + "---|" * len(segs)]
        for lv in LEVELS:
            a = np.array(_at(res, *pick(lv))["alloc"])
            for s in range(a.shape[1]):
                lines.append(f"| {lv if s == 0 else ''} | {s + 1} | " + " | ".join(f"{v:.2f}" for v in a[:, s]) + " |")
        lines.append("")
    return "\n".join(lines)


def claims_md(cl: list[dict]) -> str:
    lines = ["| claim | holds | numbers |", "|---|---|---|"]
    lines += [f"| {c['claim']} | {'yes' if c['holds'] else '**no**'} | {c['detail']} |" for c in cl]
    return "\n".join(lines) + "\n"


def rate_figure(res: dict, path: Path) -> None:
    """Three rows of (reconstruction, estimation, LQR cost) against R: dpcm codecs, each level's dpcm-alloc code,
    each level's kgru codecs;
    the LQR panels also draw the bound, paired like the excess: uc + J_lb(R) − J_uc (all-good regime)."""
    from scc_net.record.plots import DPI, plt

    colour = {"L1": "tab:blue", "L2": "tab:orange", "L3": "tab:green"}
    uc = _at(res, "uc", "uc", None)
    R = res["budgets"]
    dpcm = [("equal", "dpcm", "black", "s", "-", "equal")]
    kgru, alloc = [], []
    for lv in LEVELS:
        c, lo, own, a = colour[lv], lv.lower(), level_scheme(lv), ALLOC_SCHEME[lv]
        alloc += [(f"ppo-{lo}-{a}", a, c, "^", "-", f"ppo-{lo}-{a}"),
                  (f"greedy-{lo}", a, c, "x", ":", f"greedy-{lo} + {a}"),
                  ("equal", a, c, "o", "--", f"equal + {a}")]
        dpcm += [(f"ppo-{lo}-dpcm", "dpcm", c, "^", "-", f"ppo-{lo}-dpcm"),
                 (f"greedy-{lo}", "dpcm", c, "x", ":", f"greedy-{lo}"),
                 (f"ppo-scratch-{lo}-dpcm", "dpcm", c, "v", "--", f"ppo-scratch-{lo}-dpcm (paper's recipe)")]
        kgru += [(f"ppo-{lo}", own, c, "^", "-", f"ppo-{lo} + {own}"),
                 (f"greedy-{lo}", own, c, "x", ":", f"greedy-{lo} + {own}"),
                 ("equal", own, c, "o", "--", f"equal + {own}")]
    grid = np.array(res["bound"]["rates"])
    keep = (grid >= min(R)) & (grid <= max(R))
    bound = uc["lqr_cost"] + np.array(res["bound"]["J_lb"])[keep] - res["bound"]["J_uc"]
    fig, axes = plt.subplots(3, 3, figsize=(15, 12.6))
    panels = (("rec_mse", "reconstruction error  E‖y − ŷ‖²/N_y"), ("est_mse", "estimation error  E‖x − x̂‖²/8"),
              ("lqr_cost", "LQR cost per slot"))
    families = ((dpcm, "dpcm"), (alloc, "each level's dpcm-alloc code"), (kgru, "each level's kGRU-AE (models/)"))
    for row, (lines, family) in enumerate(families):
        for ax, (m, label) in zip(axes[row], panels):
            for policy, scheme, c, mk, ls, name in lines:
                ax.plot(R, [_at(res, policy, scheme, b)[m] for b in R], color=c, marker=mk, ls=ls, label=name, lw=1.2)
            if m != "rec_mse":
                ax.axhline(uc[m], color="tab:red", lw=1, ls="-.", label="uc (no budget)")
            if m == "lqr_cost":
                ax.plot(grid[keep], bound, color="tab:purple", lw=1.5, label="bound: uc + J_lb(R) − J_uc (all good)")
            ax.set_yscale("log")  # some policies diverge at R = 2; log keeps the rest readable
            ax.set(xlabel="budget R (bits per slot, all sensors)", title=f"{label}\n{family}", xticks=R)
            ax.grid(alpha=0.3)
        axes[row][2].legend(fontsize=7, ncol=2, loc="upper right")
    fig.suptitle(f"{res['scenario']}: {res['episodes']} episodes x {res['slots']} slots per point, seed "
                 f"{res['seed']}, every policy on the same noise")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
