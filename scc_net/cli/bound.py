"""`scc-net bound`: the steady-state lower bound of each level's error, as a table or JSON (`scc_net.core.bound`)."""
from __future__ import annotations

import argparse
import json
import math
import sys

from scc_net.core.bound import BOUNDED, DEFAULT_RATES, REGIME_MEANING, bound_table
from scc_net.core.scenario import PRESETS, ScenarioError, load


def add_bound_parser(subparsers) -> argparse.ArgumentParser:
    """Register `bound` on the subparsers of `scc-net`; returns its parser."""
    p = subparsers.add_parser("bound", help="steady-state lower bound of each level's error (L3: J_lb(R), the "
                              "LQR cost) per noise regime", description=(
        "Print J_uc (the uncompressed steady-state LQG cost, from the steady-state Kalman filter) and the "
        "rate-cost lower bound J_lb(R) (Tanaka et al., TAC 2017/2018) at R bits per slot over all sensors, "
        "with every observation at one encoder, for each noise regime: good (a valid lower bound for the "
        "switching system), bad (its worst regime, not a lower bound) and, for a schedule, each segment. "
        "--level L2 bounds the estimation error est_mse the same way (the SDP over the whole state); --level L1 "
        "the reconstruction error rec_mse, one long-run row over the noise regimes' mix (reverse water-filling "
        "on y's innovation covariance)."))
    p.add_argument("--scenario", default="paper-multi", metavar="NAME|FILE",
                   help=f"preset ({', '.join(PRESETS)}) or a TOML file (default: %(default)s)")
    p.add_argument("--rates", default=",".join(f"{r:g}" for r in DEFAULT_RATES), metavar="R1,R2,...",
                   help="bits per slot over all sensors, comma-separated (default: %(default)s)")
    p.add_argument("--level", default="L3", choices=tuple(BOUNDED), help=(
        "the semantic level whose error is bounded: L3 the LQR cost (default), L2 the estimation error "
        "est_mse (the same SDP over the whole state), L1 the reconstruction error rec_mse (reverse "
        "water-filling on the innovation, over the regime mix)"))
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    return p


def _parse_rates(text: str) -> list[float]:
    try:
        rates = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        rates = []
    if not rates or any(not (r > 0 and math.isfinite(r)) for r in rates):
        raise ValueError(f"--rates {text!r}: expected comma-separated positive numbers of bits per slot")
    return rates


def _fmt(v: float) -> str:
    return "inf" if math.isinf(v) else f"{v:.2f}"


def format_table(res: dict) -> str:
    rates, rows = res["rates"], res["regimes"]
    what, base = BOUNDED[res["level"]]
    head = ["regime", "sigma2", base] + [f"R={r:g}" for r in rates]
    body = [[r["regime"], ",".join(f"{v:g}" for v in r["sigma2"]), _fmt(r["J_uc"])] + [_fmt(v) for v in r["J_lb"]]
            for r in rows]
    w = [max(len(x[i]) for x in [head] + body) for i in range(len(head))]
    line = lambda cells: "  ".join(c.ljust(w[0]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(cells))
    title = (f"{res['level']} lower bound, {res['scenario']}: {what} at R bits per slot over all {res['sensors']} "
             f"sensor(s), every observation at one encoder (valid for distributed encoders); "
             f"{base} from the steady-state Kalman filter")
    out = [title, line(head)]
    out += [line(b) for b in body]
    out += [f"{r['regime']}: {r['meaning']}" for r in rows if not r["regime"].startswith("seg")]
    out.append(f"data-rate limit: {res['min_rate_bits']:.3f} bits per slot (Σ log2|λ| over the controlled objects' "
               "eigenvalues with |λ| >= 1; below it no code keeps the cost bounded)")
    if res["level"] == "L1":
        out.append("L1's bound is the long-run one only: its target y carries the noise, so a regime alone "
                   "bounds only its own slots")
    if any(r["regime"].startswith("seg") for r in rows):
        out.append(f"seg1..: {REGIME_MEANING['seg']}")
    kind = "water-fillings" if res["level"] == "L1" else "SDPs"
    out.append(f"({sum(len(r['J_lb']) for r in rows)} {kind} in {res['solve_s']:.2f} s)")
    return "\n".join(out)


def cmd_bound(args: argparse.Namespace) -> int:
    """`scc-net bound`: the table (or JSON, inf as null); 2 and one line on stderr on a bad argument."""
    try:
        rates = _parse_rates(args.rates)
        res = bound_table(load(args.scenario), rates, args.level)
    except (ScenarioError, ValueError, RuntimeError) as e:
        print(f"scc-net: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        for r in res["regimes"]:
            r["J_lb"] = [None if math.isinf(v) else v for v in r["J_lb"]]
        print(json.dumps(res), flush=True)
    else:
        print(format_table(res), flush=True)
    return 0
