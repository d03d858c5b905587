"""`scc-net compare`: schemes x policies x rates (or budgets) on any scenario, every point on the same noise.

Each point runs episodes 0..E-1 of one seed, so every scheme meets the same noise and its cost is paired
with uc's (the uncompressed reference, always run): the table gives each metric, the paired excess over uc
with its standard error, and how many more bits than the rate-cost bound the point needs for its cost
(`bound.bits_to_bound`, against the bound's good regime). Points run through `points.run_points`, so on
any executor and resumable. Writes <out>/compare.{json,md,csv} and compare.png: cost against bits per
slot, with the bound J_lb(R) and the data-rate theorem's minimum as a vertical line.
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
import numpy as np

from scc_net.core import bound
from scc_net.core.scenario import load
from scc_net.core.sim import evaluate
from scc_net.rate.assemble import build
from scc_net.study.executor import Executor
from scc_net.study.points import EVALUATION, run_points


@dataclass
class CompareConfig:
    """What `compare` runs; the CLI reads its defaults from here."""

    scenario: str = "cartpole"
    schemes: tuple[str, ...] = ("dpcm", "sdp-dpcm")
    policies: tuple[str, ...] = ("fixed",)
    rates: tuple[int, ...] = (1, 2, 3)  # bits per latent element, with the fixed policy
    budgets: tuple[float, ...] = ()  # bits per slot over all sensors, with the other policies
    episodes: int = 8
    slots: int | None = None
    seed: int = 0
    models: Path | None = None
    out: Path = Path("compare")


METRICS = ("lqr_cost", "est_mse", "rec_mse", "bits_per_slot")


LOST = 1e3  # an episode whose cost is over this many times uc's mean has lost the loop (its state diverged)


def _sem(a: np.ndarray) -> float:
    """The standard error of the mean, scaled first: a lost loop's costs reach 1e300, whose squares overflow."""
    if len(a) < 2:
        return math.nan
    scale = float(np.max(np.abs(a))) if np.all(np.isfinite(a)) else math.inf
    if not 0 < scale < math.inf:
        return 0.0 if scale == 0 else math.nan
    return float((a / scale).std(ddof=1) / math.sqrt(len(a)) * scale)


def compare_point(p: tuple[str, str, str, float], scn, episodes: int, seed: int, models: Path | None,
                  slots: int | None, allocation: bool = False) -> dict:
    """One point (scheme, policy, "rate" | "budget", value): its metrics and per-episode costs (`_cost`, `_est`,
    for pairing with uc). `allocation`: also each episode's bits per slot, and the bits per sensor in each
    noise segment (`reproduce rate`'s Table II)."""
    scheme, policy, kind, v = p
    rate, budget = (int(v), None) if kind == "rate" else (None, float(v))
    ro = evaluate(*build(scn, scheme, policy, rate=rate, budget=budget, models=models), episodes, seed, slots,
                  record=allocation)
    cost, est = ro.cost.numpy(), ro.est.numpy()
    row = {"scheme": scheme, "policy": policy, kind: v, "bits_per_slot": float(ro.bits.sum(-1).mean()),
           "lqr_cost": float(cost.mean()), "lqr_cost_sem": _sem(cost), "est_mse": float(est.mean()),
           "est_mse_sem": _sem(est), "rec_mse": float(ro.rec.mean()), "_cost": cost, "_est": est,
           "_rec": ro.rec.mean(-1).numpy()}
    if allocation:
        bits = ro.traj["bits"].astype(float)  # (E, T, S)
        segs = scn.noise.segments
        edges = np.cumsum([0] + [n for n, _ in segs]) if segs else [0, slots or scn.slots]
        row["alloc"] = [bits[:, a:b].mean((0, 1)).tolist() for a, b in zip(edges[:-1], edges[1:])]
        row["_episode_bits"] = bits.sum(-1).mean(-1)  # (E,) average bits per slot of each episode
    return row


def point_label(p: tuple[str, str, str, float]) -> str:
    """A point's name in the progress bar, the log and its record's file: scheme/r under the fixed policy
    (uc/0, dpcm/2), scheme/policy/R under the others (dpcm/greedy-l3/4)."""
    scheme, policy, _, v = p
    return f"{scheme}/{v:g}" if policy == "fixed" else f"{scheme}/{policy}/{v:g}"


def points_of(cfg: CompareConfig) -> list[tuple[str, str, str, float]]:
    pts = [("uc", "fixed", "rate", 0)]
    if cfg.budgets:
        return pts + [(s, p, "budget", float(b)) for s in cfg.schemes for p in cfg.policies for b in cfg.budgets]
    return pts + [(s, "fixed", "rate", int(r)) for s in cfg.schemes for r in cfg.rates]


def _bound(scn, top: float) -> dict | None:
    """J_lb(R) on a grid from just above the data-rate minimum to past the largest rate, in the good regime
    (a valid lower bound for the switching noise); None where the SDP cannot be set up (`reason`)."""
    r_min = bound.min_rate_bits(scn)
    lo = max(r_min * 1.02, 0.05)
    R = np.geomspace(lo, max(4 * top, 8 * lo), 14)
    try:
        ss = bound.steady_state(scn, "good")
    except ValueError as e:
        return {"reason": str(e).splitlines()[0]}
    got = []
    for r in R:  # one at a time: just above the minimum the SDP can be too ill-conditioned to solve
        try:
            got.append((float(r), bound.lower_bound(ss, [r])[0]))
        except (ValueError, RuntimeError):
            continue
    if not got:
        return {"reason": "the rate-cost SDP failed at every rate of the grid"}
    return {"R": [r for r, _ in got], "J_lb": [j for _, j in got], "J_uc": float(ss["J_uc"])}


def compare(cfg: CompareConfig, executor: Executor | int = 2, resume: bool = False, progress: bool = True,
            fn=compare_point, extra: dict | None = None) -> dict:
    """Run the points, write the table, the CSV, the JSON and the figure under cfg.out; return the result
    (with `wall_s`, which the files leave out: the same config gives the same JSON bytes on any executor).
    `fn`: the point function, compare_point or one that wraps it and takes `extra`'s arguments too."""
    if cfg.episodes < 2:
        raise ValueError("--episodes: expected at least 2 (standard errors need two)")
    scn = load(cfg.scenario)
    t0 = time.perf_counter()
    rows = run_points("compare", points_of(cfg), fn,
                      {"scn": scn, "episodes": cfg.episodes, "seed": cfg.seed, "models": cfg.models, "slots": cfg.slots,
                       **(extra or {})},
                      cfg.out, executor, resume=resume, progress=progress, watch=(cfg.models,), needs=EVALUATION,
                      desc="compare", label=point_label)
    uc_cost, uc_est = rows[0]["_cost"], rows[0]["_est"]
    bnd = _bound(scn, max(r["bits_per_slot"] for r in rows[1:]) if len(rows) > 1 else 8.0)
    for row in rows:
        row.pop("_rec")
        ex, ee = row.pop("_cost") - uc_cost, row.pop("_est") - uc_est
        row |= {"lqr_cost_excess": float(ex.mean()), "lqr_cost_excess_sem": _sem(ex),
                "est_mse_excess": float(ee.mean()), "est_mse_excess_sem": _sem(ee)}
        cost = ex + uc_cost
        row["episodes_lost"] = int(np.sum(~(cost < LOST * rows[0]["lqr_cost"])))
        row["lost"] = row["episodes_lost"] > 0
        if bnd and "R" in bnd and row["scheme"] != "uc" and not row["lost"]:
            R, J = np.array(bnd["R"]), np.array(bnd["J_lb"])
            ok = np.isfinite(J)
            b, least = bound.bits_to_bound(row["lqr_cost"], rows[0]["lqr_cost"], R[ok], J[ok] - bnd["J_uc"],
                                           row["bits_per_slot"])
            row |= {"bits_to_bound": b, "bits_to_bound_at_least": least}
    res = {"scenario": scn.name, "episodes": cfg.episodes, "seed": cfg.seed, "slots": cfg.slots or scn.slots,
           "n_x": scn.n_x, "sensors": scn.S, "min_rate_bits": bound.min_rate_bits(scn), "bound": bnd, "rows": rows}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(res, indent=1, allow_nan=True) + "\n")
    (out / "compare.md").write_text(markdown(res))
    write_csv(res, out / "compare.csv")
    figure(res, out / "compare.png")
    return res | {"wall_s": time.perf_counter() - t0}


COLUMNS = ("scheme", "policy", "rate", "budget", "bits_per_slot", "lqr_cost", "lqr_cost_sem", "lqr_cost_excess",
           "lqr_cost_excess_sem", "est_mse", "est_mse_excess", "est_mse_excess_sem", "rec_mse", "bits_to_bound", "episodes_lost")


def write_csv(res: dict, path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for r in res["rows"]:
            w.writerow(["" if r.get(k) is None else r[k] for k in COLUMNS])


def _g(v: float | None, nd: int = 4) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}g}"


def markdown(res: dict) -> str:
    head = ("| scheme | policy | rate / budget | bits/slot | LQR cost | excess over uc (± SEM) | est_mse | "
            "est excess (± SEM) | rec_mse | bits to bound |")
    lines = [f"# compare: {res['scenario']}", "",
             f"{res['episodes']} episodes of {res['slots']} slots, seed {res['seed']}, every point on the same noise; "
             f"n_x = {res['n_x']}, {res['sensors']} sensor(s). Data-rate minimum: {res['min_rate_bits']:.3f} bits per "
             "slot (Σ log2|λ| over the controlled objects' unstable eigenvalues).", "", head,
             "|" + "---|" * 10]
    for r in res["rows"]:
        rb = f"r = {r['rate']}" if "rate" in r else f"R = {r['budget']:g}"
        lines.append(f"| {r['scheme']} | {r['policy']} | {rb} | {_g(r['bits_per_slot'])} | {_g(r['lqr_cost'])} | "
                     f"{_g(r['lqr_cost_excess'])} ± {_g(r['lqr_cost_excess_sem'], 2)} | {_g(r['est_mse'])} | "
                     f"{_g(r['est_mse_excess'])} ± {_g(r['est_mse_excess_sem'], 2)} | {_g(r['rec_mse'])} | "
                     f"{_lost(r, res['episodes']) if r['lost'] else bound.format_bits_to_bound(r)} |")
    b = res["bound"]
    lines += ["", "bits to bound: how many more bits per slot than the rate-cost bound (good regime, every observation "
              "at one encoder) the point needs for its cost; ≈ 0: as good as uncompressed; > x: beyond the bound's grid; "
              f"lost in k of E: k episodes cost over {LOST:g} times uc's mean (the loop lost the state there; the mean is theirs)."
              if b and "R" in b else f"No rate-cost bound: {b['reason'] if b else 'not computed'}.", ""]
    return "\n".join(lines)


def _lost(r: dict, E: int) -> str:
    return f"lost in {r['episodes_lost']} of {E}"


def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8), layout="constrained")
    rows = [r for r in res["rows"] if r["scheme"] != "uc"]
    uc = res["rows"][0]["lqr_cost"]
    ceiling = LOST * uc  # lost points are drawn there, as crosses: their costs (up to 1e300) say nothing more
    for key in dict.fromkeys((r["scheme"], r["policy"]) for r in rows):
        mine = sorted((r["bits_per_slot"], min(r["lqr_cost"], ceiling), r["lost"]) for r in rows
                      if (r["scheme"], r["policy"]) == key)
        line, = ax.plot([b for b, _, _ in mine], [c for _, c, _ in mine], "-", lw=1.2,
                        label=key[0] if key[1] == "fixed" else f"{key[0]} / {key[1]}")
        for b, c, lost in mine:
            ax.plot(b, c, "x" if lost else "o", color=line.get_color(), ms=7 if lost else 5)
    if any(r["lost"] for r in rows):
        ax.axhline(ceiling, color="0.6", lw=0.8, ls="-.", label=f"lost (x): cost over {LOST:g} x uc, drawn here")
    ax.axhline(uc, color="0.3", ls=":", label=f"uc ({uc:.3g})")
    b = res["bound"]
    if b and "R" in b:
        ok = [(r, j) for r, j in zip(b["R"], b["J_lb"]) if math.isfinite(j)]
        if ok:
            ax.plot(*zip(*ok), "k--", lw=1.2, label="rate-cost bound J_lb(R)")
    if res["min_rate_bits"] > 0:
        ax.axvline(res["min_rate_bits"], color="tab:red", lw=1.2,
                   label=f"data-rate minimum ({res['min_rate_bits']:.2f} bits)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("bits per slot (all sensors)")
    ax.set_ylabel("LQR cost (mean over episodes)")
    ax.set_title(f"{res['scenario']}: {res['episodes']} episodes x {res['slots']} slots", fontsize=10)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_list(text: str, kind: type, flag: str) -> tuple:
    try:
        vals = tuple(kind(t) for t in text.split(",") if t.strip())
    except ValueError:
        vals = ()
    if not vals or any(isinstance(v, float) and not (v > 0 and math.isfinite(v)) for v in vals) \
            or any(isinstance(v, int) and not 0 <= v <= 6 for v in vals):
        what = "integers in 0..6 (bits per latent element)" if kind is int else "positive numbers (bits per slot)"
        raise ValueError(f"{flag} {text!r}: expected comma-separated {what}")
    return vals



