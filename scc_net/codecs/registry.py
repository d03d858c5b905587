"""Every codec scheme by name: what `--scheme` accepts, what `--help` lists, what each name means.

A scheme is one of
  classical  built from the scenario alone (`classical.make_codec`): the references uc (uncompressed),
             none (silent) and no-control (uncompressed, controller off), and the codes pca, dpcm,
             dpcm-alloc[-l1|-l2], sdp-dpcm[-l2]
  learned    <arch>-<level>, loaded from a checkpoint (`models`): gru and ae are the paper's GRU-AE and AE,
             kgru and kae the Kalman-aided ones, a learned correction on a classical code
  a user's   codec class `package.module:ClassName` implementing `scc_net.Codec`, built as
             ClassName(scenario, s) for each sensor s
"""
from __future__ import annotations

from scc_net.core.levels import LEVELS
from scc_net.core.plugins import is_user_class

REFERENCES = ("uc", "none", "no-control")
ALLOC_LEVEL = {"dpcm-alloc": "L3", "dpcm-alloc-l1": "L1", "dpcm-alloc-l2": "L2"}  # the error each one's bits serve
ALLOC_SCHEME = {lv: scheme for scheme, lv in ALLOC_LEVEL.items()}  # level -> its own dpcm-alloc
SDP_LEVEL = {"sdp-dpcm": "L3", "sdp-dpcm-l2": "L2"}  # the error each one's SDP weighs
CODES = ("pca", "dpcm", *ALLOC_LEVEL, *SDP_LEVEL)  # the classical codes that compress
CLASSICAL = REFERENCES + CODES
SKIP_SCHEMES = tuple(s for s in CODES if s != "pca")  # what a Kalman-aided codec corrects: a code with a Kalman model

ARCHS = {"gru": True, "ae": False, "kgru": True, "kae": False}  # arch -> recurrent
KALMAN_AIDED = ("kgru", "kae")


def scheme_name(arch: str, level: str) -> str:
    return f"{arch}-{level.lower()}"


LEARNED = tuple(scheme_name(a, lv) for a in ARCHS for lv in LEVELS)
SCHEMES = CLASSICAL + LEARNED
USER = "package.module:ClassName"
HELP = f"codec scheme: {', '.join(SCHEMES)}, or your own codec class as {USER}"


def kind(scheme: str) -> str:
    """"classical", "learned" or "user"; an unknown name is refused in one line with every known one."""
    if is_user_class(scheme):
        return "user"
    if scheme in CLASSICAL:
        return "classical"
    if scheme in LEARNED:
        return "learned"
    raise ValueError(f"scheme: unknown {scheme!r} (expected one of {', '.join(SCHEMES)}, or {USER})")
