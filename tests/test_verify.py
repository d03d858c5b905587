"""`replay --verify` anywhere: discrete and copied things exactly, recomputed floats within replay.RTOL of their
scale (another machine's BLAS kernels round differently), bit for bit under --exact; damage still fails and
names its slot; recordings say which machine made them."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scc_net.core import provenance
from scc_net.record import recording
from scc_net.record import replay
from scc_net.emulator import wire
from scc_net.cli.main import main

from .conftest import copy_recording

SAMPLE = recording.SAMPLES / "paper-multi-dpcm-b6.mcap"
SIZES = recording.read(SAMPLE).sizes
FLOATS = {"fusion/estimate": wire.T.ESTIMATE, "fusion/decoded": wire.T.DECODED, "controller/u": wire.T.CONTROL}


def _nudged(topic: str, data: bytes, rel: float) -> bytes:
    """The message with every float recomputed through linear algebra scaled by 1 + rel (not the sensor index
    and sent flag of a decoded ŷ, nor the estimate's which-sensors-counted flags)."""
    slot, v = wire.decode_floats(data, FLOATS[topic])
    v = v.copy()
    part = {"fusion/decoded": slice(2, None), "fusion/estimate": slice(0, v.size - SIZES.S)}.get(topic, slice(None))
    v[part] *= 1 + rel
    return wire.encode_floats(FLOATS[topic], slot, v)


def _copy(tmp_path: Path, change, name: str = "copy.mcap", metadata: dict | None = None) -> Path:
    """A copy of the sample with change(topic, body) -> new wire bytes or None (unchanged) on each message."""
    dst = tmp_path / name
    with copy_recording(SAMPLE, dst, metadata) as (messages, write):
        for ch, msg in messages:
            body = json.loads(msg.data)
            raw = change(ch.topic, body)
            if raw is None:
                write(ch.id, msg)
            else:
                write(ch.id, msg, json.dumps(recording.to_json(ch.topic, raw, SIZES)).encode())
    return dst


def _raw(body: dict) -> bytes:
    return recording.Record("", 0, 0, body).raw


def test_the_shipped_sample_verifies_within_the_tolerance():
    res = replay.verify(recording.Stream(SAMPLE))
    assert res["ok"] and res["slots_checked"] == 100, res["first_mismatches"]
    assert res["max_rel_diff"] <= replay.RTOL and res["tolerance"] == f"|Δ| <= {replay.RTOL:g} (1 + |x|)"


def test_the_shipped_sample_verifies_bit_for_bit_on_the_kernels_that_made_it():
    made = recording.read(SAMPLE).metadata["machine"]
    if not provenance.same_machine(made, provenance.machine()):
        pytest.skip(f"recorded on {provenance.describe(made)}; this machine runs other kernels")
    res = replay.verify(recording.Stream(SAMPLE), exact=True)
    assert res["ok"] and res["max_abs_diff"] == 0.0, res["first_mismatches"]


def test_another_cpus_last_bit_drift_passes_verify_and_fails_exact(tmp_path):
    """Every recomputed float nudged by 1e-13 relative, as another machine's kernels would: within the
    tolerance, but not bit for bit."""
    drift = _copy(tmp_path, lambda topic, body: _nudged(topic, _raw(body), 1e-13) if topic in FLOATS else None)
    res = replay.verify(recording.Stream(drift))
    assert res["ok"], res["first_mismatches"]
    assert 5e-14 < res["max_rel_diff"] < 1e-11
    exact = replay.verify(recording.Stream(drift), exact=True)
    assert not exact["ok"] and exact["mismatches"] > 100 and exact["tolerance"] == "exact"


@pytest.mark.parametrize("topic,what", [("fusion/estimate", "x̂"), ("controller/u", "u"),
                                        ("fusion/decoded", "ŷ of sensor 0")])
def test_a_float_off_by_1e_6_fails_naming_the_slot(tmp_path, topic, what):
    def change(t, body):
        if t == topic and body["slot"] == 37 and body.get("sensor", 0) == 0:
            return _nudged(t, _raw(body), 1e-6)
    res = replay.verify(recording.Stream(_copy(tmp_path, change)))
    assert not res["ok"] and res["first_mismatches"][0].startswith(f"slot 37: {what}"), res["first_mismatches"]


def _flip_payload(body: dict) -> bytes:
    cw, status, delivered = wire.decode_rx(_raw(body))
    payload = bytes([cw.payload[0] ^ 0x80]) + cw.payload[1:]
    return wire.encode_rx(wire.Codeword(cw.slot, cw.sensor, cw.bits, payload), status, delivered)


def test_a_changed_codeword_fails_naming_the_slot(tmp_path):
    """One bit of the codeword the link delivered to fusion: the shim's rule on what the sensor sent says
    otherwise, and the decoded ŷ moves by a quantizer step."""
    res = replay.verify(recording.Stream(_copy(
        tmp_path, lambda t, b: _flip_payload(b) if t == "link/rx/2" and b["slot"] == 50 else None)))
    assert not res["ok"] and res["first_mismatches"][0].startswith("slot 50: link/rx/2"), res["first_mismatches"]
    assert any(m.startswith("slot 50: ŷ of sensor 2") for m in res["first_mismatches"])


def test_a_changed_sent_codeword_fails_naming_the_slot(tmp_path):
    """The sensor's own message changed, the delivered one not: the admission re-run sees it."""
    def change(t, body):
        if t == "sensor/1/tx" and body["slot"] == 12:
            cw = wire.decode_codeword(_raw(body))
            return wire.encode_codeword(wire.Codeword(cw.slot, cw.sensor, cw.bits, bytes([cw.payload[0] ^ 0x80])))
    res = replay.verify(recording.Stream(_copy(tmp_path, change)))
    assert not res["ok"] and res["first_mismatches"][0].startswith("slot 12: link/rx/1"), res["first_mismatches"]


def test_a_changed_grant_fails_naming_the_slot(tmp_path):
    def change(t, body):
        if t == "rate/grant" and body["slot"] == 20:
            return wire.encode_grant(20, np.array(body["r"]) + 1)
    res = replay.verify(recording.Stream(_copy(tmp_path, change)))
    assert not res["ok"] and res["first_mismatches"][0].startswith("slot 20: bits sensor"), res["first_mismatches"]


def test_a_changed_counter_fails(tmp_path):
    def change(t, body):
        if t == "link/stats":
            stats = body["body"]["sensors"]
            stats[3]["admitted_bits"] += 1
            return wire.encode_json(body["slot"], {"sensors": stats})
    res = replay.verify(recording.Stream(_copy(tmp_path, change)))
    assert not res["ok"] and res["first_mismatches"] == ["link/stats: sensor 3 admitted_bits: 150 in the "
                                                         "recomputation, 151 in the record"]


def test_a_recording_names_the_machine_that_made_it():
    m = replay.info(recording.Stream(SAMPLE))["machine"]
    assert set(provenance.MACHINE_KEYS) | {"blas_kernels", "blas_threads", "torch_threads"} <= set(m)
    assert m["cpu"] and "openblas" in m["numpy_blas"] and m["torch_threads"] == "1"  # the services' one thread


def test_verify_across_machines_says_so_in_one_line(capsys, tmp_path):
    made = {**recording.read(SAMPLE).metadata["machine"], "cpu": "Another CPU", "cpu_flags": "avx2"}
    other = _copy(tmp_path, lambda t, b: None, metadata={"machine": made})
    assert main(["replay", str(other), "--verify", "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["ok"]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("scc-net: note: recorded on Another CPU [avx2]")
    assert "within |Δ| <= 1e-09 (1 + |x|)" in lines[0]


def test_exact_needs_verify(capsys):
    assert main(["replay", str(SAMPLE), "--exact"]) == 2
    assert "--exact" in capsys.readouterr().err
