"""Emulator speed: lockstep slots per second against the Zenoh hop floor, and realtime jitter.

    python bench/emulator.py [--slots 300] [--rt-slots 100] [--json]
    python bench/emulator.py --sensors 4,16,64,256 [--sensor-slots 40] [--per-process K] [--realtime] [--json]

1. Lockstep: `scc-net run` on paper-multi with dpcm (equal budget 4); slots per
   second of the plant's slot loop (process start-up excluded); the same with the
   shipped kgru-l3 codecs, and with no codec work (`none`, no recorder); and on the
   large scene, crossing (ten objects, n_x = 28, six sensors; dpcm, equal budget 12).
   Start-up: from the command to the start of slot 0 (the launcher's start message).
2. Hop floor, measured in the same run of this script: the same processes and
   chain of hops (plant -> S sensors -> link shim -> fusion -> controller ->
   plant) over the same `scc_net.emulator.transport.Node`s, passing empty messages with no
   compute. The ratio lockstep / floor says what the codecs, the filter and
   Python cost on top of the transport.
3. Realtime: `scc-net run --mode realtime` at dt = 0.1 s, slot-start lateness
   (median, p99) of the plant against its schedule.
4. `--sensors`: the scale in sensors alone. For each S, the paper's two vehicles seen by S sensors
   (n_y = 20, C drawn from c_seed, alternately on the controlled and the autonomous vehicle, N_z = 1), dpcm
   under equal at one bit per sensor and slot, lockstep, no recorder: slots per second and milliseconds per
   slot, start-up (command to slot 0), and the run's peak memory, the sum of its processes' PSS
   (/proc/<pid>/smaps_rollup: pages the forked services share are split among them, not counted S times),
   sampled every second. Then the time per slot each sensor adds (least squares over the S given) and the
   ratio of the largest S's slot time to the smallest's. A scene the machine cannot hold is refused by
   `scc-net run` before start-up; its line is printed. `--per-process K` hosts K sensors to a process (default:
   `scc-net run`'s, from S and the cores); `--realtime` runs each S at dt = 0.1 s instead and prints the
   sensor deadlines missed (the shim's count over S x slots) and the plant's slot-start lateness.
Numbers, not assertions: nothing here fails on a slow machine.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from scc_net.emulator.launcher import free_port, new_run_id

ROLES = ("plant", "link", "fusion", "controller")


async def _role(role: str, run_id: str, endpoint: str, slots: int, S: int, keys: str) -> None:
    """One process of the floor chain: wait for the upstream message(s) of slot t, pass an empty one on.

    Same topics and credentials as the emulator's services, so the launcher's router filters them alike."""
    from scc_net.emulator.security import load
    from scc_net.emulator.service import Inbox
    from scc_net.emulator.transport import Node
    from scc_net.emulator.wire import header, T

    names = [*ROLES, *[f"sensor-{s}" for s in range(S)]]
    node = Node(run_id, role, load(Path(keys) / f"{role}.json", run_id, role), connect=[endpoint])
    if role == "plant":
        ins = [Inbox(node, "controller/u", slots)]
    elif role.startswith("sensor-"):
        ins = [Inbox(node, f"plant/obs/{role[7:]}", slots)]
    elif role == "link":
        ins = [Inbox(node, f"sensor/{s}/tx", slots) for s in range(S)]
    elif role == "fusion":
        ins = [Inbox(node, f"link/rx/{s}", slots) for s in range(S)]
    else:
        ins = [Inbox(node, "fusion/estimate", slots)]
    start = node.inbox("ctl")
    await node.announce([n for n in names if n != role] + ["launcher"])
    await start.get()
    t0 = time.time()
    for t in range(slots):
        if role == "plant":
            for s in range(S):
                node.put(f"plant/obs/{s}", header(T.OBS, t))
            await ins[0].get(t)
        else:
            for q in ins:
                await q.get(t)
            if role.startswith("sensor-"):
                node.put(f"sensor/{role[7:]}/tx", header(T.CODEWORD, t))
            elif role == "link":
                for s in range(S):
                    node.put(f"link/rx/{s}", header(T.RX, t))
            elif role == "fusion":
                node.put("fusion/estimate", header(T.ESTIMATE, t))
            else:
                node.put("controller/u", header(T.CONTROL, t))
    if role == "plant":
        node.put("plant/stats", json.dumps({"loop_s": time.time() - t0}).encode())
    await asyncio.sleep(0.5)
    node.close()


async def _floor(slots: int, keys: str, S: int = 4) -> float:
    from scc_net.emulator.security import issue
    from scc_net.emulator.transport import Node

    run_id, port = new_run_id("floor", 0), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    roles = [*ROLES, *[f"sensor-{s}" for s in range(S)]]
    node = Node(run_id, "launcher", issue(run_id, roles, Path(keys)), listen=[endpoint])
    done = node.inbox("plant/stats")
    procs = [subprocess.Popen([sys.executable, __file__, "--role", r, run_id, endpoint, str(slots), str(S), keys])
             for r in roles]
    try:
        await node.announce(roles, timeout=120)
        await node.wait_ready(roles, timeout=120)
        node.put("ctl", b"go")
        _, data, _, _ = await asyncio.wait_for(done.get(), 300)
        return slots / json.loads(data)["loop_s"]
    finally:
        for p in procs:
            p.wait(timeout=30)
        node.close()


def _run(args: list[str]) -> dict:
    """`scc-net run ARGS` as a user types it; adds startup_s, from the command to the start of slot 0."""
    with tempfile.TemporaryDirectory() as out:
        t0 = time.time()
        res = subprocess.run([sys.executable, "-m", "scc_net", "run", *args, "--json", "--no-progress", "--out", out],
                             capture_output=True, text=True, check=True)
    m = json.loads(res.stdout)
    m["startup_s"] = m["started_at"] - t0
    return m


def many_sensors(S: int, path: Path) -> Path:
    """The paper's scene with S sensors, as a scenario file."""
    sensors = "\n".join(f'    {{ c_seed = {s + 1}, n_y = 20, sees = "{("ctl", "unctl")[s % 2]}", n_z = 1 }},'
                        for s in range(S))
    path.write_text(f'name = "sensors-{S}"\ndescription = "the paper\'s vehicles, {S} sensors"\nslots = 500\n'
                    f'dt = 0.1\nprocess_noise = 1.0\nsigma0 = 0.0001\nq_goal = 1.0\nr_goal = 1.0\n'
                    f'sensors = [\n{sensors}\n]\n\n[initial]\nvelocity = "fixed"\nv_ctl = [1.0, 0.0]\n'
                    f'v_unctl = [0.0, 1.0]\n\n[noise]\nmodel = "markov"\ngood = 1.0\nbad = 30.0\nstay = 0.9\n')
    return path


def _tree_pss_mib(root: int) -> float:
    """Sum of PSS over `root` and its descendants, in MiB (processes gone meanwhile count 0)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        todo += children.get(pid, [])
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1]) / 1024
        except OSError:
            pass
    return total


def sensor_scale(counts: list[int], slots: int, per_process: int | None = None, realtime: bool = False) -> list[dict]:
    """One run per S (`many_sensors`), with its slot rate, start-up and peak PSS (realtime: its deadline misses
    and lateness instead of the rate); or its refusal."""
    rows = []
    for S in counts:
        with tempfile.TemporaryDirectory() as tmp:
            scn = many_sensors(S, Path(tmp) / f"sensors-{S}.toml")
            cmd = [sys.executable, "-m", "scc_net", "run", "--scenario", str(scn), "--scheme", "dpcm", "--budget",
                   str(S), "--slots", str(slots), "--no-record", "--json", "--no-progress", "--out", tmp,
                   "--mode", "realtime" if realtime else "lockstep"]
            cmd += ["--sensors-per-process", str(per_process)] if per_process else []
            t0 = time.time()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            peak = 0.0
            while proc.poll() is None:  # once a second: reading 260 processes' smaps is itself a load
                peak = max(peak, _tree_pss_mib(proc.pid))
                time.sleep(1.0)
            out, err = proc.communicate()
        if proc.returncode != 0:
            line = next((ln for ln in err.strip().splitlines() if "error" in ln), "(no message)")
            killed = " (a service killed: out of memory? see dmesg)" if "code -9" in line else ""
            rows.append({"sensors": S, "refused": line + killed})
            print(f"S = {S:4d}: {rows[-1]['refused']}", flush=True)
            continue
        m = json.loads(out)
        if m.get("silent"):  # realtime: services still at work at the run's end, their counters missing
            rows.append({"sensors": S, "silent": m["silent"]})
            print(f"S = {S:4d}: silent at the end of the run: {', '.join(m['silent'])}", flush=True)
            continue
        rows.append({"sensors": S, "slots_per_s": m["slots_per_s"], "ms_per_slot": 1e3 / m["slots_per_s"],
                     "startup_s": m["started_at"] - t0, "peak_pss_mib": peak})
        r = rows[-1]
        if realtime:
            r["deadline_misses"] = sum(c["deadline_misses"] for c in m["shim"])
            r["deadlines"] = S * slots
            r["lateness_ms"] = m["slot_start_jitter_ms"]
            print(f"S = {S:4d}: {r['deadline_misses']} of {r['deadlines']} sensor deadlines missed "
                  f"({100 * r['deadline_misses'] / r['deadlines']:.2f} %), slot-start lateness {r['lateness_ms']}, "
                  f"start-up {r['startup_s']:5.1f} s, peak PSS {r['peak_pss_mib']:7.0f} MiB", flush=True)
            continue
        print(f"S = {S:4d}: {r['slots_per_s']:7.2f} slots/s, {r['ms_per_slot']:8.1f} ms per slot, start-up "
              f"{r['startup_s']:5.1f} s, peak PSS {r['peak_pss_mib']:7.0f} MiB", flush=True)
    return rows


def _slope(rows: list[dict]) -> dict:
    """Milliseconds per slot each sensor adds (least squares over the runs that ran), and largest S / smallest."""
    ran = [r for r in rows if "ms_per_slot" in r]
    if len(ran) < 2:
        return {}
    S = [r["sensors"] for r in ran]
    ms = [r["ms_per_slot"] for r in ran]
    mean_s, mean_ms = sum(S) / len(S), sum(ms) / len(ms)
    slope = sum((a - mean_s) * (b - mean_ms) for a, b in zip(S, ms)) / sum((a - mean_s) ** 2 for a in S)
    return {"ms_per_sensor_slot": slope, "ratio": ms[-1] / ms[0], "between": [S[0], S[-1]]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slots", type=int, default=300, help="lockstep slots for the emulator and the floor")
    ap.add_argument("--rt-slots", type=int, default=100, help="realtime slots at dt = 0.1 s")
    ap.add_argument("--sensors", metavar="S,S,...", help="only the scale in sensors (4 below), for these S")
    ap.add_argument("--sensor-slots", type=int, default=40, help="slots of each --sensors run")
    ap.add_argument("--per-process", type=int, default=None, metavar="K",
                    help="--sensors: sensors to a process (default: scc-net run's)")
    ap.add_argument("--realtime", action="store_true", help="--sensors: realtime at dt = 0.1 s, deadline misses")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--role", nargs=6, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role:
        role, run_id, endpoint, slots, S, keys = a.role
        asyncio.run(_role(role, run_id, endpoint, int(slots), int(S), keys))
        return
    if a.sensors:
        rows = sensor_scale([int(x) for x in a.sensors.split(",")], a.sensor_slots, a.per_process, a.realtime)
        fit = {} if a.realtime else _slope(rows)
        if a.json:
            print(json.dumps({"rows": rows, **fit, "loadavg_1min": round(os.getloadavg()[0], 2)}))
        elif fit:
            print(f"each sensor adds {fit['ms_per_sensor_slot']:.2f} ms per slot; S = {fit['between'][1]} takes "
                  f"{fit['ratio']:.1f}x the time per slot of S = {fit['between'][0]} "
                  f"(1-minute load average {os.getloadavg()[0]:.2f})")
        return
    multi = ["--scenario", "paper-multi", "--budget", "4", "--slots", str(a.slots)]
    lock = _run([*multi, "--scheme", "dpcm"])
    with tempfile.TemporaryDirectory() as keys:
        floor = asyncio.run(_floor(a.slots, keys))
    large = _run(["--scenario", "crossing", "--budget", "12", "--slots", str(a.slots), "--scheme", "dpcm"])
    with tempfile.TemporaryDirectory() as keys:
        floor6 = asyncio.run(_floor(a.slots, keys, S=6))
    learned = _run([*multi, "--scheme", "kgru-l3"])
    bare = _run([*multi, "--scheme", "none", "--no-record"])
    rt = _run(["--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "4", "--slots", str(a.rt_slots),
               "--mode", "realtime"])
    res = {
        "lockstep_slots_per_s": lock["slots_per_s"],
        "floor_slots_per_s": floor,
        "lockstep_over_floor": floor / lock["slots_per_s"],
        "kgru_l3_slots_per_s": learned["slots_per_s"],
        "crossing_slots_per_s": large["slots_per_s"],
        "floor6_slots_per_s": floor6,
        "none_no_record_slots_per_s": bare["slots_per_s"],
        "startup_s": lock["startup_s"],
        "kgru_l3_startup_s": learned["startup_s"],
        "realtime_jitter_ms": rt["slot_start_jitter_ms"],
        "realtime_deadline_misses": sum(c["deadline_misses"] for c in rt["shim"]),
        "realtime_control_misses": rt["control_misses"],
        "slots": a.slots,
        "loadavg_1min": round(os.getloadavg()[0], 2),
    }
    if a.json:
        print(json.dumps(res))
        return
    print(f"lockstep emulator (paper-multi, dpcm, 4 sensors, recorder): {res['lockstep_slots_per_s']:8.1f} slots/s")
    print(f"hop floor (same chain, empty messages):                     {res['floor_slots_per_s']:8.1f} slots/s")
    print(f"emulator time per slot / floor's:                           {res['lockstep_over_floor']:8.2f} x")
    print(f"lockstep, crossing (n_x = 28, 6 sensors, dpcm):             {res['crossing_slots_per_s']:8.1f} slots/s")
    print(f"hop floor with 6 sensors:                                   {res['floor6_slots_per_s']:8.1f} slots/s")
    print(f"lockstep, kgru-l3 codecs:                                   {res['kgru_l3_slots_per_s']:8.1f} slots/s")
    print(f"lockstep, no codec work (none), no recorder:                {res['none_no_record_slots_per_s']:8.1f} slots/s")
    print(f"start-up, command to slot 0: dpcm {res['startup_s']:.2f} s, kgru-l3 {res['kgru_l3_startup_s']:.2f} s")
    j = res["realtime_jitter_ms"]
    print(f"realtime dt = 0.1 s, slot-start lateness: median {j['median']:.3f} ms, p99 {j['p99']:.3f} ms, "
          f"max {j['max']:.3f} ms; deadline misses {res['realtime_deadline_misses']}, "
          f"control misses {res['realtime_control_misses']}")
    print(f"(1-minute load average {res['loadavg_1min']}: numbers are wall-clock)")


if __name__ == "__main__":
    main()
