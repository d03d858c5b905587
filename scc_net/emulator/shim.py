"""The link shim's admission rule, shared by the shim service and `replay --verify` (which re-runs it exactly).

For each sensor and slot the shim checks the bytes themselves (parsable, version,
length consistent with the declared bits, zero padding, the right slot, the
right sensor) and the budget (declared payload bits <= the bits granted).
"""
from __future__ import annotations

from scc_net.emulator import wire

ON_LINK = (wire.RxStatus.ADMITTED, wire.RxStatus.TRUNCATED)  # admitted onto the link
COUNTERS = ("offered_bits", "admitted_bits", "dropped", "truncated", "malformed", "lost", "deadline_misses",
            "header_bytes")
COUNTED = {wire.RxStatus.MALFORMED: "malformed", wire.RxStatus.OVER_BUDGET: "dropped",
           wire.RxStatus.TRUNCATED: "truncated", wire.RxStatus.LOST: "lost", wire.RxStatus.DEADLINE: "deadline_misses"}


def admit(data: bytes, s: int, t: int, granted: int, truncate: bool) -> tuple[wire.Codeword, wire.RxStatus, int]:
    """(codeword to forward, status, offered bits) for one message from sensor s's topic."""
    empty = wire.Codeword(t, s, 0, b"")
    try:
        cw = wire.decode_codeword(data)
    except wire.WireError:
        return empty, wire.RxStatus.MALFORMED, 0
    if cw.slot != t or cw.sensor != s:
        return empty, wire.RxStatus.MALFORMED, 0
    if cw.bits > granted:
        if not truncate:
            return empty, wire.RxStatus.OVER_BUDGET, cw.bits
        keep = bytearray(cw.payload[: (granted + 7) // 8])
        if granted % 8:
            keep[-1] &= 0xFF << (8 - granted % 8) & 0xFF
        return wire.Codeword(t, s, granted, bytes(keep)), wire.RxStatus.TRUNCATED, cw.bits
    if cw.bits == 0:
        return cw, wire.RxStatus.EMPTY, 0
    return cw, wire.RxStatus.ADMITTED, cw.bits


def lose(cw: wire.Codeword, status: wire.RxStatus, lost: bool) -> tuple[wire.Codeword, wire.RxStatus]:
    """A seeded link loss: the admitted bits were spent, nothing arrives."""
    if status in ON_LINK and lost:
        return wire.Codeword(cw.slot, cw.sensor, cw.bits, b""), wire.RxStatus.LOST
    return cw, status


class Once:
    """Which (sensor, origin slot) link messages have been counted, whatever order their copies come in (a
    copy the link sends again to a reader that missed one may come before or after its neighbours): per
    sensor a watermark below which all are in, and the slots above it."""

    def __init__(self, n_sensors: int):
        self.below = [0] * n_sensors
        self.above: list[set[int]] = [set() for _ in range(n_sensors)]

    def first(self, s: int, slot: int) -> bool:
        """True the first time (s, slot) is seen."""
        if slot < self.below[s] or slot in self.above[s]:
            return False
        self.above[s].add(slot)
        while self.below[s] in self.above[s]:
            self.above[s].remove(self.below[s])
            self.below[s] += 1
        return True
