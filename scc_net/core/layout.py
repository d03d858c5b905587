"""Where each object's states sit in x, read from a scenario document without building the plant.

For readers that must not import torch or python-control (`scc-net view`): the viewer draws objects
with a planar position (the double integrator, the integrator) in the plane and every other state
(a cart's position, a pole's angle) as time series.
"""
from __future__ import annotations

from dataclasses import dataclass

SIZES = {"double-integrator": 4, "integrator": 2, "cartpole": 4}
STATE_NAMES = {
    "double-integrator": ("p_x", "p_y", "v_x", "v_y"),
    "integrator": ("p_x", "p_y"),
    "cartpole": ("p", "p_dot", "theta", "theta_dot"),
}
PLANAR = ("double-integrator", "integrator")  # the first two states are a position in the plane


@dataclass(frozen=True)
class Part:
    """One object's place in the joint state."""

    name: str
    role: str  # "controlled", "autonomous" (its own LQR) or "passive" (policy "none")
    start: int
    n: int
    dynamics: str
    state_names: tuple[str, ...]

    @property
    def planar(self) -> bool:
        return self.dynamics in PLANAR

    @property
    def stop(self) -> int:
        return self.start + self.n


def parts(doc: dict) -> list[Part]:
    """The objects of a (validated) scenario document, in file order; the paper's two vehicles for a
    document with the flat keys."""
    raw = doc.get("objects") or [{"name": "vehicle", "controlled": True, "dynamics": "double-integrator"},
                                 {"name": "autonomous", "controlled": False, "dynamics": "double-integrator"}]
    out, k = [], 0
    for d in raw:
        dyn = d.get("dynamics", "lti")
        n = SIZES[dyn] if dyn in SIZES else len(d["A"] if "A" in d else d["Ac"])
        role = "controlled" if d.get("controlled", True) else ("passive" if d.get("policy") == "none" else "autonomous")
        names = STATE_NAMES.get(dyn, tuple(f"x{j}" for j in range(n)))
        out.append(Part(str(d["name"]), role, k, n, dyn, names))
        k += n
    return out
