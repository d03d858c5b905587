"""One local Ray instance (scc-net's own start: 2 CPUs, no dashboard) serving tests/test_sweep.py's sweeps.

The test starts it inside a network namespace with only loopback up and sends it one JSON request a line on
stdin; it answers each on a stdout line that starts with `@@ ` (Ray's workers print there too):

    {"call": "compare", "kwargs": {...}}   scc_net.study.compare.compare(CompareConfig(...), <the Ray executor>)
    {"call": "sockets"}                 every listening socket of the namespace, and those off loopback

`--check-sockets`: start, run a tiny sweep, print the sockets, exit (in a namespace with an outside interface).
"""
from __future__ import annotations

import importlib
import json
import socket
import sys
from pathlib import Path

from scc_net.study.executor import RayExecutor, listening_sockets, off_loopback
from scc_net.study.compare import CompareConfig, compare


def handle(ex: RayExecutor, req: dict) -> dict:
    if req["call"] == "sockets":
        s = listening_sockets()
        return {"ok": True, "sockets": s, "off_loopback": off_loopback(s)}
    kw = dict(req["kwargs"])
    mod, _, name = kw.pop("fn", "scc_net.study.compare:compare_point").partition(":")
    extra = kw.pop("extra", None)
    res = compare(CompareConfig(out=Path(kw.pop("out")), **kw), ex, progress=False,
                  fn=getattr(importlib.import_module(mod), name), extra=extra)
    return {"ok": True, "stats": ex.stats, "rows": len(res["rows"])}


def main() -> None:
    ex = RayExecutor(None, num_cpus=2)
    ex.connect()
    if sys.argv[1:] == ["--check-sockets"]:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            compare(CompareConfig(scenario="paper-single", schemes=("dpcm",), rates=(1,), episodes=2, slots=20,
                                  out=Path(tmp)), ex, progress=False)
        s = listening_sockets()
        canary = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the check sees a socket off loopback
        canary.bind(("0.0.0.0", 0))
        seen = off_loopback(listening_sockets())
        canary.close()
        print("@@ " + json.dumps({"sockets": s, "off_loopback": off_loopback(s), "canary_seen": bool(seen)}),
              flush=True)
        return
    print("@@ " + json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        try:
            reply = handle(ex, json.loads(line))
        except Exception as e:  # noqa: BLE001 - the test reads it
            reply = {"ok": False, "type": type(e).__name__, "error": str(e)}
        print("@@ " + json.dumps(reply), flush=True)


if __name__ == "__main__":
    main()
