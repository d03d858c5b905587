"""The batched torch simulator against the independent numpy loop of tests/reference.py.

uc: the same closed loop in information form (torch) and gain form (numpy);
per-episode cost and estimation MSE agree to 1e-9 relative.

dpcm: the same codec math in float64, so the same codeword indices. An
eigenvector's sign is arbitrary and LAPACK builds pick differently (torch's MKL
and numpy's OpenBLAS flip some DPCM directions relative to each other; a flipped
direction maps index q to 2^r − 1 − q and leaves ŷ unchanged), so both
scc_net.codecs.linear.DPCM and the reference fix it: each direction's largest-|·|
entry is positive. `test_dpcm_bitstream_backend_independent` checks that rule:
identical wire bytes with no help. `test_dpcm_matches_reference` also records
torch's directions D (wrapping each codec's `_basis`; the library untouched) and
lets the reference adopt their signs, nothing else, so a change of the sign
rule alone cannot hide a change of the math: the directions must agree to
|cos| ≈ 1, the wire bytes must be identical and the costs agree to 1e-8
relative. The recorder also checks that encoder and decoder computed the same
basis.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from scc_net.rate.policies import Equal
from scc_net.core.quantize import n_bytes, unpack
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import load
from scc_net.rate.assemble import build
from scc_net.core.sim import rollout

try:  # `python -m pytest` from the repo root, or tests/ as a package
    from tests.reference import equal_schedule, run_episode
except ImportError:  # pytest's default rootdir-less import of tests/ (no __init__.py)
    from reference import equal_schedule, run_episode

SEED = 7


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Tiny matrices: one torch thread is as fast and does not spin against a loaded machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def split_codewords(data: bytes, rates: np.ndarray, n_z: list[int]) -> list[np.ndarray]:
    """A rollout's per-episode wire bytes -> per sensor (slots, n_z) indices (0 where r = 0)."""
    out = [np.zeros((rates.shape[0], nz), dtype=np.int64) for nz in n_z]
    pos = 0
    for t, row in enumerate(rates):
        for s, (r, nz) in enumerate(zip(row, n_z)):
            k = n_bytes(nz * int(r))
            out[s][t] = unpack(data[pos : pos + k], nz, int(r))
            pos += k
    assert pos == len(data)
    return out


@pytest.mark.parametrize("preset", ["paper-single", "paper-multi"])
def test_uc_matches_reference(preset):
    scn = load(preset)
    E, T = 2, 100
    tapes = draw_tapes(scn, SEED, E, T)
    sys_, pol = build(scn, "uc")
    ro = rollout(sys_, pol, tapes, T, hash_codewords=False)
    for e in range(E):
        ref = run_episode(scn, tapes, e, T, "uc")
        assert rel(ro.cost[e].item(), ref["cost"]) < 1e-9, (e, ro.cost[e].item(), ref["cost"])
        assert rel(ro.est[e].item(), ref["est_mse"]) < 1e-9, (e, ro.est[e].item(), ref["est_mse"])
        np.testing.assert_allclose(ro.rec[e].numpy(), ref["rec_mse"], atol=1e-12)


DPCM_CASES = [
    ("paper-single", {"rate": 2}),
    ("paper-multi", {"budget": 4}),  # 1 bit per element, every sensor, every slot
    ("paper-multi", {"budget": 2}),  # 1/2 bit per element: sensors alternate 0 and 1 (skip path)
]


def _record_bases(codec) -> list:
    """Wrap one codec instance's `prepare` to keep every D it computes (encode, then decode, per slot)."""
    seen, inner = [], codec.prepare

    def wrapped(w, r, state):
        out = inner(w, r, state)
        seen.append(out.model.D.detach().numpy().copy())
        return out

    codec.prepare = wrapped
    encode = codec.encode

    def encode_alone(*a):  # no in-process replica: the decoder computes its own basis, as over the wire
        out = encode(*a)
        codec.replica = None
        return out

    codec.encode = encode_alone
    return seen


def _dpcm_runs(preset, kw, E=2, T=60, align=True):
    scn = load(preset)
    n_z = [s.n_z for s in scn.sensors]
    tapes = draw_tapes(scn, SEED, E, T)
    sys_, pol = build(scn, "dpcm", **kw)
    seen = [_record_bases(c) for c in sys_.codecs]
    ro = rollout(sys_, pol, tapes, T, hash_codewords=True)
    Ds = []
    for s, calls in enumerate(seen):
        assert len(calls) == 2 * T
        enc, dec = np.stack(calls[0::2]), np.stack(calls[1::2])  # (T, E, n_y, n_z)
        assert np.array_equal(enc, dec), f"sensor {s}: encoder and decoder bases differ"
        Ds.append(enc)
    rates = np.full((T, scn.S), kw["rate"]) if "rate" in kw else equal_schedule(n_z, kw["budget"], T)
    refs = [run_episode(scn, tapes, e, T, "dpcm", rates, align=[D[:, e] for D in Ds] if align else None)
            for e in range(E)]
    return scn, n_z, rates, ro, refs


@pytest.fixture(scope="module", params=DPCM_CASES, ids=lambda c: f"{c[0]}-{next(iter(c[1].items()))}")
def dpcm_runs(request):
    return _dpcm_runs(*request.param)


def test_dpcm_matches_reference(dpcm_runs):
    scn, n_z, rates, ro, refs = dpcm_runs
    for e, ref in enumerate(refs):
        assert ref["align_cos"] > 1 - 1e-9, f"episode {e}: a DPCM direction differs (|cos| {ref['align_cos']})"
        got = split_codewords(bytes(ro.codewords[e]), rates, n_z)
        for s in range(scn.S):
            bad = np.nonzero((got[s] != ref["q"][s]).any(1))[0]
            assert bad.size == 0, f"episode {e} sensor {s}: indices differ at slots {bad[:5].tolist()}"
        assert bytes(ro.codewords[e]) == ref["codewords"]
        assert rel(ro.cost[e].item(), ref["cost"]) < 1e-8, (e, ro.cost[e].item(), ref["cost"])
        assert rel(ro.est[e].item(), ref["est_mse"]) < 1e-8
        np.testing.assert_allclose(ro.rec[e].numpy(), ref["rec_mse"], rtol=1e-8)


def test_dpcm_sign_is_the_only_difference():
    """Without borrowing torch's signs, indices agree up to a flip q <-> 2^r - 1 - q and costs still match."""
    scn, n_z, rates, ro, refs = _dpcm_runs("paper-single", {"rate": 2}, E=1, T=40, align=False)
    got = split_codewords(bytes(ro.codewords[0]), rates, n_z)[0]
    q = refs[0]["q"][0]
    assert ((got == q) | (got == 3 - q)).all()
    assert rel(ro.cost[0].item(), refs[0]["cost"]) < 1e-8


def test_dpcm_bitstream_backend_independent():
    """torch (MKL) and numpy (OpenBLAS) pick eigenvector signs differently; DPCM's canonical sign hides that."""
    _, _, _, ro, refs = _dpcm_runs("paper-single", {"rate": 2}, E=1, T=20, align=False)
    assert bytes(ro.codewords[0]) == refs[0]["codewords"]


@pytest.mark.parametrize("budget,n_z", [(4, [1, 1, 1, 1]), (2, [1, 1, 1, 1]), (5, [3]), (7, [1, 2, 1])])
def test_equal_schedule_matches_policy(budget, n_z):
    T = 50
    pol = Equal(budget, n_z)
    st = pol.init_state(1)
    rs = []
    for _ in range(T):
        r, st = pol.act(None, st)
        rs.append(r[0].numpy())
    assert (np.array(rs) == equal_schedule(n_z, budget, T)).all()


def test_reference_is_deterministic_per_episode():
    """Episode e alone (first_episode=e) gives the numbers of row e of a batch."""
    scn = load("paper-single")
    a = draw_tapes(scn, SEED, 2, 30)
    b = draw_tapes(scn, SEED, 1, 30, first_episode=1)
    assert run_episode(scn, a, 1, 30, "uc")["cost"] == run_episode(scn, b, 0, 30, "uc")["cost"]
