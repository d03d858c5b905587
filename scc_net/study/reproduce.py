"""`scc-net reproduce compression`: the paper's single-sensor result, next to the classical codecs and the bound.

Every scheme runs on the same noise realizations (seed streams keyed by seed and
episode), so `lqr_cost_excess` (cost minus the uncompressed cost of the same
episode) has a far smaller standard error than the cost itself. Writes, into --out:

    compression.json / compression.md   every point: cost, paired excess, est/rec error, bits to the bound
    claims.md                           the paper's claims and the project's own targets, each held or not
    compression.png                     reconstruction error, estimation error, LQR cost vs bits per slot
    trajectories.png                    one episode's paths: uc, no control, each learned codec at 6 bits/slot
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from scc_net.core.bound import (bits_to_bound, estimation_bound, format_bits_to_bound, lower_bound, reconstruction_bound, steady_state)
from scc_net.codecs.models import skip_scheme
from scc_net.codecs.registry import CODES, LEARNED
from scc_net.core.scenario import MAX_BITS, Scenario, load
from scc_net.study.compare import compare_point

SCENARIO = "paper-single"
RATED = CODES + LEARNED  # schemes evaluated at r = 1..6
LEVEL_METRIC = {"l1": "rec_mse", "l2": "est_mse", "l3": "lqr_cost"}
TRAJ_BITS = 6
# paper-multi: every sensor's codec of one scheme in the four-sensor loop, `equal` allocation.
MULTI = "paper-multi"
MULTI_SCHEMES = tuple(s for s in CODES if s != "pca") + ("gru-l1", "gru-l2", "gru-l3", "kgru-l1", "kgru-l2", "kgru-l3")
MULTI_BUDGETS = (2, 4, 8, 16)
FAMILIES = {"paper": ("gru", "ae", "GRU-AE", "AE"), "kalman-aided": ("kgru", "kae", "kGRU-AE", "kAE")}


def sem(a: np.ndarray) -> float:
    """The standard error of a mean over episodes."""
    return float(a.std(ddof=1) / math.sqrt(len(a)))


def compression(out: Path, models: Path | None = None, episodes: int = 200, seed: int = 0,
                progress: bool = True, jobs: int = 2, executor=None, resume: bool = False) -> dict:
    from scc_net.study.points import run_points

    scn, multi = load(SCENARIO), load(MULTI)
    t0 = time.perf_counter()
    points = [(SCENARIO, "uc", 0, None), (SCENARIO, "none", 0, None)] + [
        (SCENARIO, s, r, None) for s in RATED for r in range(1, MAX_BITS + 1)]
    points += [(MULTI, "uc", 0, None)] + [(MULTI, s, None, float(R)) for s in MULTI_SCHEMES for R in MULTI_BUDGETS]
    order = {p: i for i, p in enumerate(points)}
    todo = sorted(points, key=lambda p: (p[0] != MULTI, p[1] not in CODES))  # slow ones first
    done = run_points("compression", todo, _point, dict(scns={SCENARIO: scn, MULTI: multi}, episodes=episodes,
                      seed=seed, models=models), out, executor or jobs, resume=resume, progress=progress,
                      watch=(models,), desc="reproduce compression")
    done.sort(key=lambda pr: order[pr[0]])
    rows = [row for p, row in done if p[0] == SCENARIO]
    multi_rows = [row for p, row in done if p[0] == MULTI]
    for part in (rows, multi_rows):
        uc_cost = part[0]["_cost"]
        for row in part:
            ex_cost = row["_cost"] - uc_cost
            row |= {"lqr_cost_excess": float(ex_cost.mean()), "lqr_cost_excess_sem": sem(ex_cost)}
    grid = np.geomspace(0.25, 64, 49)
    ss = {regime: steady_state(scn, regime) for regime in ("good", "bad")}
    bound = [{"regime": regime, "J_uc": s["J_uc"], "rates": grid.tolist(), "J_lb": lower_bound(s, grid)}
             for regime, s in ss.items()]
    good = bound[0]
    base2, est_lb = estimation_bound(ss["good"], grid)
    levels = {"L1": {"rates": grid.tolist(), "lb": reconstruction_bound(scn, grid), "at_inf": 0.0},
              "L2": {"rates": grid.tolist(), "lb": est_lb, "at_inf": base2}}
    uc = rows[0]
    for row in multi_rows:
        row.pop("_cost")
    for row in rows:
        row.pop("_cost")
        if row["scheme"] in RATED:  # L3 by the paired LQR excess, L2 by est_mse's excess, L1 absolute (uc's is 0)
            R = row["bits_per_slot"]
            row["bits_to_bound"], row["bits_to_bound_at_least"] = bits_to_bound(
                row["lqr_cost"], uc["lqr_cost"], grid, np.array(good["J_lb"]) - good["J_uc"], R)
            for lv, m in (("l1", "rec_mse"), ("l2", "est_mse")):
                bd = levels[lv.upper()]
                row[f"bits_to_{lv}_bound"], row[f"bits_to_{lv}_bound_at_least"] = bits_to_bound(
                    row[m], uc[m], grid, np.array(bd["lb"]) - bd["at_inf"], R)
    res = {"scenario": scn.name, "episodes": episodes, "seed": seed, "slots": scn.slots,
           "models": str(models) if models else "models/", "rows": rows, "bound": bound, "level_bounds": levels,
           "multi": {"scenario": MULTI, "policy": "equal", "rows": multi_rows}}
    res["claims"] = claims(res)  # the files hold no timing: the same arguments give the same bytes on any executor
    out.mkdir(parents=True, exist_ok=True)
    (out / "compression.json").write_text(json.dumps(res, indent=1) + "\n")
    (out / "compression.md").write_text(table_md(res))
    (out / "claims.md").write_text(claims_md(res["claims"]))
    from scc_net.study.plots_repro import compression_figure, trajectory_panels
    compression_figure(res, out / "compression.png")
    trajectory_panels(scn, models, seed, TRAJ_BITS, out / "trajectories.png")
    res["wall_s"] = time.perf_counter() - t0
    return res


def _point(p: tuple, scns: dict[str, Scenario], episodes: int, seed: int, models: Path | None) -> tuple:
    """One point (r bits per element, or `equal` at a budget), `compare`'s: means, SEMs and the per-episode
    cost (`_cost`, for pairing with uc)."""
    torch.set_num_threads(1)  # a pool worker: the points run in parallel processes
    name, scheme, r, budget = p
    q = (scheme, "fixed", "rate", r) if budget is None else (scheme, "equal", "budget", budget)
    row = compare_point(q, scns[name], episodes, seed, models, None)
    return p, {"scheme": scheme, "r": r, "budget": budget, "bits_per_slot": row["bits_per_slot"],
               "lqr_cost": row["lqr_cost"], "lqr_cost_sem": sem(row["_cost"]), "est_mse": row["est_mse"],
               "rec_mse": row["rec_mse"], "_cost": row["_cost"]}


def _at(res: dict, scheme: str, bits: float) -> dict:
    return next(r for r in res["rows"] if r["scheme"] == scheme and abs(r["bits_per_slot"] - bits) < 1e-6)


def claims(res: dict) -> list[dict]:
    """Each paper claim and project target, checked against the measured rows: once for the paper's codecs
    (gru/ae) and once for the Kalman-aided ones (kgru/kae)."""
    bits = [r["bits_per_slot"] for r in res["rows"] if r["scheme"] == "gru-l1"]
    out = [c for fam in FAMILIES for c in _family_claims(res, bits, fam)]
    out += _classical_claims(res, bits) + _target_claims(res) + _bound_claims(res, bits)
    return out + (_multi_claims(res["multi"]) if res.get("multi") else [])


def _claim(claim: str, per_bits: list[bool], detail: str) -> dict:
    return {"claim": claim, "holds": all(per_bits), "holds_at": f"{sum(per_bits)}/{len(per_bits)} rates",
            "detail": detail}


def _family_claims(res: dict, bits: list[float], fam: str) -> list[dict]:
    """One family's recurrent codec against its feed-forward one, against every other code, and against uc."""
    rec, ff, REC, FF = FAMILIES[fam]
    uc = next(r for r in res["rows"] if r["scheme"] == "uc")["lqr_cost"]
    out = []
    for lv, m in LEVEL_METRIC.items():
        ok = [_at(res, f"{rec}-{lv}", b)[m] < _at(res, f"{ff}-{lv}", b)[m] for b in bits]
        out.append(_claim(f"[{fam}] {REC} beats {FF} at {lv.upper()} ({m})", ok, ", ".join(
            f"{b:.0f}b: {_at(res, f'{rec}-{lv}', b)[m]:.4g} vs {_at(res, f'{ff}-{lv}', b)[m]:.4g}" for b in bits)))
    for lv, m in LEVEL_METRIC.items():
        ok, det = [], []
        for b in bits:  # strictly: a tie with its own skip path is no gain
            others = [s for s in RATED if s != f"{rec}-{lv}"]
            best = min(others, key=lambda s: _at(res, s, b)[m])
            mine = _at(res, f"{rec}-{lv}", b)[m]
            ok.append(mine < _at(res, best, b)[m])
            det.append(f"{b:.0f}b: best other {best} {_at(res, best, b)[m]:.5g}, {rec}-{lv} {mine:.5g}")
        out.append(_claim(f"[{fam}] L{lv[1]} {REC} has the lowest {m} among compressed schemes", ok, "; ".join(det)))
    gap = [(_at(res, f"{rec}-l3", b)["lqr_cost"] / uc - 1) * 100 for b in bits]
    out.append(_claim(f"[{fam}] L3 {REC} LQR cost within 4.8% of uncompressed (paper)", [min(gap) <= 4.8],
                      f"best {min(gap):.1f}% (at {bits[int(np.argmin(gap))]:.0f} bits/slot); by rate " +
                      ", ".join(f"{b:.0f}b {g:.1f}%" for b, g in zip(bits, gap))))
    for lv in ("l1", "l2"):
        ok = [_at(res, f"{rec}-{lv}", b)["lqr_cost"] <= 2 * uc for b in bits]
        out.append(_claim(f"[{fam}] {REC}-{lv.upper()} stable: LQR cost within 2x of uncompressed at every rate", ok,
                          ", ".join(f"{b:.0f}b: {_at(res, f'{rec}-{lv}', b)['lqr_cost']:.4g}" for b in bits)))
    return out


def _classical_claims(res: dict, bits: list[float]) -> list[dict]:
    """Each level's own classical code is the best classical code there, and the Kalman-aided codecs never lose
    to it (their floor)."""
    single, out = load(SCENARIO), []
    for lv, m in LEVEL_METRIC.items():
        skip = skip_scheme(single, lv.upper())  # the level's own classical code
        best = [min(CODES, key=lambda s: _at(res, s, b)[m]) for b in bits]
        out.append(_claim(f"[classical] the paper's levels as classical codes: {skip} has the lowest {m} of the "
                          "classical codes", [x == skip for x in best],
                          ", ".join(f"{b:.0f}b: {x} {_at(res, x, b)[m]:.5g}" for b, x in zip(bits, best))))
        for arch in ("kgru", "kae"):
            mine = [_at(res, f"{arch}-{lv}", b)[m] for b in bits]
            out.append(_claim(f"Floor: {arch}-{lv} at or below its skip path {skip} on {m} at every rate",
                              [x <= _at(res, skip, b)[m] for x, b in zip(mine, bits)],
                              ", ".join(f"{b:.0f}b: {x:.5g} vs {_at(res, skip, b)[m]:.5g}" for x, b in zip(mine, bits))))
    return out


def _target_claims(res: dict) -> list[dict]:
    """kgru-l3 against the strongest classical code (sdp-dpcm) and against the bound."""
    ok, det = [], []
    for b in (3.0, 6.0, 18.0):
        k, sdp = _at(res, "kgru-l3", b), _at(res, "sdp-dpcm", b)
        ok.append(k["lqr_cost_excess"] <= sdp["lqr_cost_excess"])
        det.append(f"{b:.0f}b: {_pm(k['lqr_cost_excess'], k['lqr_cost_excess_sem'])} vs "
                   f"{_pm(sdp['lqr_cost_excess'], sdp['lqr_cost_excess_sem'])}")
    out = [_claim("Target: kgru-l3 paired excess at or below sdp-dpcm's at 3, 6, 18 bits/slot (the floor)", ok,
                  ", ".join(det))]
    ok, det = [], []
    for b in (3.0, 6.0):
        btb = _at(res, "kgru-l3", b).get("bits_to_bound")
        ok.append(btb is not None and btb <= 0.5)
        det.append(f"{b:.0f}b: {'-' if btb is None else f'{btb:.1f}'} bits beyond the bound")
    return out + [_claim("Target: kgru-l3 within 0.5 bit/slot of the bound at 3 and 6 bits/slot (the goal)", ok,
                         ", ".join(det))]


def _bound_claims(res: dict, bits: list[float]) -> list[dict]:
    """The L3, L1 and L2 bounds lie below every codec: a check of the bounds as much as of the codecs."""
    good = res["bound"][0]
    lb = [float(np.interp(b, good["rates"], good["J_lb"])) for b in bits]
    worst = [min(_at(res, s, b)["lqr_cost"] for s in RATED) for b in bits]
    out = [_claim("The bound (good regime) lies below every codec's cost at every rate", [w > j for w, j in zip(worst, lb)],
                  ", ".join(f"{b:.0f}b: J_lb {j:.2f} < best {w:.2f}" for b, j, w in zip(bits, lb, worst)))]
    for lv, m, what in (("L1", "rec_mse", "The L1 bound"), ("L2", "est_mse", "The L2 bound (good regime)")):
        bd = res["level_bounds"][lv]
        lb = [float(np.interp(b, bd["rates"], bd["lb"])) for b in bits]
        best = [min(RATED, key=lambda s: _at(res, s, b)[m]) for b in bits]
        out.append(_claim(f"{what} lies below every codec's {m} at every rate",
                          [_at(res, x, b)[m] > j for x, b, j in zip(best, bits, lb)],
                          ", ".join(f"{b:.0f}b: {j:.3f} < {x} {_at(res, x, b)[m]:.3f}" for b, j, x in zip(bits, lb, best))))
    return out


def _multi_claims(multi: dict) -> list[dict]:
    """paper-multi under equal: the Kalman-aided codecs stay stable and never lose to dpcm, their skip path."""
    mrows = multi["rows"]
    m_uc = next(r for r in mrows if r["scheme"] == "uc")["lqr_cost"]
    at = lambda s, R: next(r for r in mrows if r["scheme"] == s and r["budget"] == R)  # noqa: E731
    out = []
    for lv in ("l1", "l2", "l3"):
        ok = [at(f"kgru-{lv}", float(R))["lqr_cost"] <= 2 * m_uc for R in MULTI_BUDGETS]
        out.append(_claim(f"[paper-multi] kgru-{lv} stable under equal: LQR cost within 2x of uncompressed at budgets "
                          f"{', '.join(map(str, MULTI_BUDGETS))}", ok,
                          ", ".join(f"R={R}: {at(f'kgru-{lv}', float(R))['lqr_cost']:.4g}" for R in MULTI_BUDGETS)))
    for lv in ("l1", "l2"):  # L3's floor is the target below
        m = LEVEL_METRIC[lv]
        ok = [at(f"kgru-{lv}", float(R))[m] <= at("dpcm", float(R))[m] for R in MULTI_BUDGETS]
        out.append(_claim(f"[paper-multi] Floor: kgru-{lv} at or below its skip path dpcm on {m} at every budget "
                          "(each sensor's gate judges it alone, this the four together)", ok,
                          ", ".join(f"R={R}: {at(f'kgru-{lv}', float(R))[m]:.5g} vs {at('dpcm', float(R))[m]:.5g}"
                                    for R in MULTI_BUDGETS)))
    ok = [at("kgru-l3", float(R))["lqr_cost_excess"] <= at("dpcm", float(R))["lqr_cost_excess"] for R in MULTI_BUDGETS]
    out.append(_claim("[paper-multi] Target: kgru-l3 paired excess at or below dpcm's (its skip path)", ok, ", ".join(
        f"R={R}: {at('kgru-l3', float(R))['lqr_cost_excess']:.3f} vs {at('dpcm', float(R))['lqr_cost_excess']:.3f}"
        for R in MULTI_BUDGETS)))
    return out


def _pm(v: float | None, s: float | None, nd: int = 2) -> str:
    return "-" if v is None else (f"{v:.{nd}f}" if s is None else f"{v:.{nd}f} ± {s:.{nd}f}")


def table_md(res: dict) -> str:
    g, b = res["bound"]
    lines = [f"# Compression on {res['scenario']}: {res['episodes']} episodes x {res['slots']} slots, seed {res['seed']}",
             "", ("lqr_cost_excess = cost minus the uncompressed cost on the same noise (paired). bits to bound = "
                  "bits per slot beyond each level's bound for the same error: L3 the SDP bound on the LQR cost "
                  "(good regime), by the paired excess over uncompressed; L2 the same SDP on est_mse, by its "
                  "excess over uncompressed; L1 reverse water-filling on rec_mse (`scc-net bound --level`)."), "",
             "| scheme | bits/slot | lqr_cost ± sem | excess ± sem | est_mse | rec_mse | bits to bound L1 / L2 / L3 |",
             "|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        btb = " / ".join(format_bits_to_bound(r, k) for k in ("bits_to_l1_bound", "bits_to_l2_bound", "bits_to_bound"))
        lines.append(f"| {r['scheme']} | {r['bits_per_slot']:.0f} | {_pm(r['lqr_cost'], r['lqr_cost_sem'])} | "
                     f"{_pm(r['lqr_cost_excess'], r['lqr_cost_excess_sem'])} | {r['est_mse']:.3f} | "
                     f"{r['rec_mse']:.3f} | {btb} |")
    at = lambda bd, R: float(np.interp(R, bd["rates"], bd["J_lb"]))
    lines += ["", f"Bound (steady state, every observation at one encoder): good regime J_uc = {g['J_uc']:.2f}, "
              + ", ".join(f"J_lb({R}) = {at(g, R):.2f}" for R in (3, 6, 18)) + f"; bad regime J_uc = {b['J_uc']:.2f}, "
              + ", ".join(f"J_lb({R}) = {at(b, R):.2f}" for R in (3, 6, 18)) + ".", ""]
    if res.get("multi"):
        lines += [f"## {res['multi']['scenario']}: every sensor's codec of one scheme, `equal` allocation", "",
                  "| scheme | budget | lqr_cost ± sem | excess ± sem | est_mse | rec_mse |", "|---|---|---|---|---|---|"]
        for r in res["multi"]["rows"]:
            budget = "-" if r["budget"] is None else f"{r['budget']:.0f}"
            lines.append(f"| {r['scheme']} | {budget} | {_pm(r['lqr_cost'], r['lqr_cost_sem'])} | "
                         f"{_pm(r['lqr_cost_excess'], r['lqr_cost_excess_sem'])} | {r['est_mse']:.3f} | "
                         f"{r['rec_mse']:.3f} |")
        lines.append("")
    return "\n".join(lines)


def claims_md(cl: list[dict]) -> str:
    lines = ["| claim | holds | where | numbers |", "|---|---|---|---|"]
    lines += [f"| {c['claim']} | {'yes' if c['holds'] else '**no**'} | {c['holds_at']} | {c['detail']} |" for c in cl]
    return "\n".join(lines) + "\n"
