"""The classical codecs: what a name of `registry.CLASSICAL` builds for one sensor."""
from __future__ import annotations

from typing import Any

from scc_net.codecs.linear import DPCM, PCA, DPCMAlloc, Silent, Uncompressed
from scc_net.codecs.registry import ALLOC_LEVEL, CLASSICAL, SDP_LEVEL
from scc_net.codecs.sdp_dpcm import SDPDPCM
from scc_net.core.codec import Codec
from scc_net.core.scenario import Scenario


def make_codec(scheme: str, scn: Scenario, s: int, **kw: Any) -> Codec:
    """The codec of sensor s for a classical scheme (`pca` needs fit_data=, each sensor's uc observations)."""
    sen = scn.sensors[s]
    if scheme in ("uc", "no-control"):
        return Uncompressed(sen.n_y)
    if scheme == "none":
        return Silent(sen.n_y)
    if scheme == "dpcm" or scheme in ALLOC_LEVEL:
        codec = DPCM(sen.C, sen.n_z, scn.plant(), scn.sigma0) if scheme == "dpcm" else \
            DPCMAlloc(sen.C, sen.n_z, scn.plant(), scn.sigma0, level=ALLOC_LEVEL[scheme])
        codec.flags_overload = scn.zoom > 1.0
        return codec
    if scheme == "pca":
        return PCA(kw["fit_data"][s], sen.n_z)
    if scheme in SDP_LEVEL:
        return SDPDPCM(sen.C, sen.n_z, scn.plant(), scn.sigma0, scn.noise.good, scn.noise.bad, SDP_LEVEL[scheme])
    raise ValueError(f"scheme: {scheme!r} is not a classical one (expected one of {', '.join(CLASSICAL)})")
