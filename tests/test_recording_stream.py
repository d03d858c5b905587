"""Reading recordings: damage before the end fails verify, a cut tail only warns; info, verify and the
launcher's collector hold a bounded amount of memory however long the run."""
from __future__ import annotations

import json
import tomllib
import tracemalloc
from dataclasses import asdict
from pathlib import Path

import numpy as np

from scc_net.record import recording
from scc_net.emulator import wire
from scc_net.cli.main import main
from scc_net.emulator.launcher import _ingest, collector, summarize
from scc_net.core.scenario import dumps, load
from scc_net.emulator.service import RunSpec

from .conftest import copy_recording

SAMPLE = Path(__file__).parents[1] / "scc_net/samples/paper-multi-dpcm-b6.mcap"


def _verify(capsys, path: Path) -> tuple[int, dict, list[str]]:
    """rc, the report, and stderr's lines but the note a machine of other kernels adds (tests/test_verify.py)."""
    rc = main(["replay", str(path), "--verify", "--json"])
    out, err = capsys.readouterr()
    return rc, json.loads(out), [ln for ln in err.strip().splitlines() if not ln.startswith("scc-net: note:")]


def test_one_flipped_bit_mid_file_fails_naming_the_slot(capsys, tmp_path):
    data = bytearray(SAMPLE.read_bytes())
    data[len(data) // 2] ^= 0x10
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    rc, m, err = _verify(capsys, bad)
    assert rc == 1 and not m["ok"] and m["truncated"] is None
    assert "damaged at slot" in m["damaged"] and 0 < m["slots_checked"] < 100
    assert f"slot {m['slots_checked']}" in m["damaged"]  # the first slot it could not check
    assert len(err) == 1 and err[0].startswith("scc-net: error:") and "damaged at slot" in err[0]


def test_a_cut_tail_is_a_warning(capsys, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SAMPLE.read_bytes()[: SAMPLE.stat().st_size * 6 // 10])
    rc, m, err = _verify(capsys, cut)
    assert rc == 0 and m["ok"] and m["damaged"] is None and m["truncated"]
    assert 30 < m["slots_checked"] < 100
    assert len(err) == 1 and err[0].startswith("scc-net: warning:") and "incomplete" in err[0]


def test_messages_out_of_order_across_publishers_still_verify(capsys, tmp_path):
    """The recorder hears publishers over separate links: a control can land after the next slots' truth."""
    late = tmp_path / "late.mcap"
    with copy_recording(SAMPLE, late) as (messages, write):
        held = []  # (release after this truth slot, channel, message)
        for ch, msg in messages:
            if ch.topic == "controller/u":
                held.append((json.loads(msg.data)["slot"] + 2, ch.id, msg))
                continue
            write(ch.id, msg)
            if ch.topic == "plant/truth":
                t = json.loads(msg.data)["slot"]
                for item in [h for h in held if h[0] <= t]:
                    held.remove(item)
                    write(item[1], item[2])
        for _, cid, msg in held:
            write(cid, msg)
    rc, m, _ = _verify(capsys, late)
    assert rc == 0 and m["ok"] and m["slots_checked"] == 100, m


# ---------------------------------------------------------------- memory

SCN = load("paper-multi")
S = SCN.S


def _slot_messages(t: int, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """One slot's traffic, shaped as a real run's (scheme none: every sensor sends 0 bits)."""
    msgs = [("plant/noise", wire.encode_flags(wire.T.NOISE, t, np.zeros(S))),
            ("rate/grant", wire.encode_grant(t, np.zeros(S))),
            ("rate/queue", wire.encode_floats(wire.T.QUEUE, t, np.zeros(1)))]
    for s, sen in enumerate(SCN.sensors):
        cw = wire.Codeword(t, s, 0, b"")
        msgs += [(f"plant/obs/{s}", wire.encode_obs(t, s, False, rng.normal(size=sen.n_y))),
                 (f"sensor/{s}/tx", wire.encode_codeword(cw)),
                 (f"link/rx/{s}", wire.encode_rx(cw, wire.RxStatus.EMPTY, t)),
                 ("fusion/decoded", wire.encode_floats(wire.T.DECODED, t, np.array([s, 0.0]), np.zeros(sen.n_y)))]
    u = rng.normal(size=2)
    msgs += [("fusion/estimate", wire.encode_floats(wire.T.ESTIMATE, t, rng.normal(size=8), np.eye(8), np.zeros(S))),
             ("controller/u", wire.encode_floats(wire.T.CONTROL, t, u)),
             ("plant/applied", wire.encode_floats(wire.T.CONTROL, t, u)),
             ("plant/truth", wire.encode_floats(wire.T.TRUTH, t, rng.normal(size=18), np.array([1.0, 0.0])))]
    return msgs


def _synthetic(path: Path, slots: int) -> None:
    spec = RunSpec(run_id="synthetic", scenario=tomllib.loads(dumps(SCN)), scheme="none", policy=None, rate=0,
                   budget=None, slots=slots, seed=0, record=str(path))
    rec = recording.Recorder(path, asdict(spec), dumps(SCN))
    rng = np.random.default_rng(0)
    for t in range(slots):
        for topic, data in _slot_messages(t, rng):
            rec.write(topic, data, t * 0.1, t * 0.1)
        rec.end_slot()
    rec.close()


def _peak(argv: list[str], capsys) -> int:
    tracemalloc.start()
    try:
        main(argv)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        capsys.readouterr()


def test_info_and_verify_memory_does_not_grow_with_the_file(capsys, tmp_path):
    short, long = tmp_path / "short.mcap", tmp_path / "long.mcap"
    _synthetic(short, 20)
    _synthetic(long, 200)
    for cmd in (["info"], ["replay", "--verify"]):
        main([*cmd, str(short), "--json"])  # imports and first-use caches, not counted
        capsys.readouterr()
        a = _peak([*cmd, str(short), "--json"], capsys)
        b = _peak([*cmd, str(long), "--json"], capsys)
        # Ten times the file: reading it whole costs about 10x (several MB more); streaming, about the same.
        assert b < 1.3 * a + 200_000, (cmd, a, b)


def test_launcher_holds_only_the_slots_in_flight():
    col = collector(SCN, 500)
    rng = np.random.default_rng(1)
    for t in range(500):
        for topic, data in _slot_messages(t, rng):
            _ingest(col, f"scc/r/{topic}", data)
        assert col.folded == t + 1 and not col.pending
    m = summarize(col, 0)
    assert m["slots"] == 500 and m["bits_per_slot"] == 0.0 and m["lqr_cost"] == 1.0
