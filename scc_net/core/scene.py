"""The scene of a scenario file: its `[[objects]]`, or the paper's two vehicles from the flat keys.

An object is `lti` (A, B in discrete time, or Ac, Bc held for dt) or a built-in: "double-integrator"
(the paper's planar vehicle), "integrator" (a planar random walk) or "cartpole" (linearised upright).
Every check that needs the whole scene (names, stabilisability, which modes the sensors see) is here,
and each refuses by the key and the object's name.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from scc_net.core import plant as P
from scc_net.core.plant import Object
from scc_net.core.schema import ScenarioError, matrix, no_extra, pair, positive, take, vector, weight

BUILTINS: dict[str, Callable[[float], tuple[np.ndarray, np.ndarray]]] = {
    "double-integrator": P.double_integrator,
    "integrator": P.integrator,
    "cartpole": P.cartpole,
}
OBJECT_KEYS = {"name", "controlled", "dynamics", "A", "B", "Ac", "Bc", "Q", "R", "policy", "process_noise", "x0",
               "x0_cov", "reference", "speed"}
LEGACY_KEYS = ("process_noise", "q_goal", "r_goal", "initial")  # the paper's plant, without [[objects]]
MAX_N_X = 1024  # the filter inverts (B, n_x, n_x) every slot


def parse_objects(raw: Any, dt: float) -> tuple[Object, ...]:
    if not isinstance(raw, list) or not raw:
        raise ScenarioError("objects: expected at least one [[objects]] table")
    objs, seen = [], set()
    for i, d in enumerate(raw):
        o = _parse_object(d, i, dt)
        if o.name in seen:
            raise ScenarioError(f"objects[{i}].name: duplicate object name {o.name!r}")
        seen.add(o.name)
        objs.append(o)
    if not any(o.controlled for o in objs):
        raise ScenarioError("objects: expected at least one object with controlled = true (the controller's)")
    n_x = sum(o.n for o in objs)
    if n_x > MAX_N_X:
        raise ScenarioError(f"objects: expected at most {MAX_N_X} states in all (a limit from memory), got {n_x}")
    return tuple(objs)


def _parse_object(d: Any, i: int, dt: float) -> Object:
    where = f"objects[{i}]."
    if not isinstance(d, dict):
        raise ScenarioError(f"objects[{i}]: expected a table, got {d!r}")
    no_extra(d, OBJECT_KEYS, where)
    name = take(d, "name", where, str)
    if not name or name in ("both", "ctl", "unctl") or "/" in name:
        raise ScenarioError(f"{where}name: expected a non-empty name without '/' other than both, ctl, unctl, "
                            f"got {name!r}")
    controlled = take(d, "controlled", where, bool, True)
    dynamics = take(d, "dynamics", where, str, "lti")
    A, B = _dynamics(d, where, dynamics, dt)
    n = A.shape[0]
    policy = take(d, "policy", where, str, "lqr")
    if policy not in ("lqr", "none"):
        raise ScenarioError(f'{where}policy: expected "lqr" or "none", got {policy!r}')
    if controlled and policy != "lqr":
        raise ScenarioError(f'{where}policy: a controlled object follows the controller\'s LQR; "none" is for '
                            "autonomous objects")
    if policy == "none":
        for k in ("Q", "R"):
            if k in d:
                raise ScenarioError(f'{where}{k}: only used with policy = "lqr" (object {name!r} has no input)')
        B = np.zeros((n, 0))
    m = B.shape[1]
    if policy == "lqr" and m == 0:
        raise ScenarioError(f"{where}B: object {name!r} needs an input (B with at least one column) for its LQR")
    Q = weight(d.get("Q", 1.0), n, "Q", where)
    R = weight(d.get("R", 1.0), m, "R", where, definite=True)
    W = weight(d.get("process_noise", 1.0), n, "process_noise", where)
    x0 = vector(d["x0"], n, "x0", where) if "x0" in d else np.zeros(n)
    x0_cov = weight(d.get("x0_cov", 0.0), n, "x0_cov", where)
    reference = take(d, "reference", where, str, "zero")
    if reference not in ("zero", "free"):
        raise ScenarioError(f'{where}reference: expected "zero" or "free", got {reference!r}')
    speed = None
    if "speed" in d:
        if dynamics != "double-integrator":
            raise ScenarioError(f'{where}speed: only for dynamics = "double-integrator" (a random heading)')
        speed = positive(take(d, "speed", where, float), "speed", where, strict=False)
    o = Object(name=name, controlled=controlled, A=A, B=B, Q=Q, R=R, W=W, x0=x0, x0_cov=x0_cov, policy=policy,
               reference=reference, dynamics=dynamics, speed=speed)
    if policy == "lqr":
        _check_stabilisable(o, where)
    return o


def _dynamics(d: dict, where: str, dynamics: str, dt: float) -> tuple[np.ndarray, np.ndarray]:
    given = [k for k in ("A", "B", "Ac", "Bc") if k in d]
    if dynamics != "lti":
        if dynamics not in BUILTINS:
            raise ScenarioError(f"{where}dynamics: expected lti or one of {', '.join(BUILTINS)}, got {dynamics!r}")
        if given:
            raise ScenarioError(f'{where}{given[0]}: only used with dynamics = "lti" ({dynamics} has its own)')
        return BUILTINS[dynamics](dt)
    if "A" in d and "Ac" in d:
        raise ScenarioError(f"{where}Ac: give either A, B (discrete) or Ac, Bc (continuous), not both")
    disc = "Ac" not in d
    a, b = ("A", "B") if disc else ("Ac", "Bc")
    if a not in d:
        raise ScenarioError(f"{where}A: missing (expected an n x n matrix, or Ac for continuous time)")
    A = matrix(d[a], None, None, a, where)
    n = A.shape[0]
    if A.shape[1] != n:
        raise ScenarioError(f"{where}{a}: expected a square matrix, got {A.shape[0]} x {A.shape[1]}")
    if ("Bc" if disc else "B") in d:
        raise ScenarioError(f"{where}{'Bc' if disc else 'B'}: pairs with {'Ac' if disc else 'A'}, not with {a}")
    B = matrix(d[b], n, None, b, where) if b in d else np.zeros((n, 0))
    if disc:
        return A, B
    if B.shape[1]:
        return P.zoh(A, B, dt)
    return P.zoh(A, np.zeros((n, 1)), dt)[0], B


def _unstable(A: np.ndarray) -> list[complex]:
    """A's distinct eigenvalues with |λ| >= 1 (within rounding), the modes that need control or sensing."""
    lam = np.linalg.eigvals(A) if A.size else np.zeros(0)
    out: list[complex] = []
    for v in lam[np.abs(lam) >= 1.0 - 1e-9]:
        if all(abs(v - w) > 1e-6 for w in out):
            out.append(complex(v))
    return out


def _null(M: np.ndarray) -> np.ndarray:
    """Columns spanning M's right null space (numerical rank, relative to M's size). The full U of a tall M (every
    sensor's rows stacked: 3 840 of them at S = 192) would be rows x rows, 118 MB in each service that parses the
    scene; the thin SVD of a tall M has the whole V all the same."""
    _, s, Vh = np.linalg.svd(M, full_matrices=M.shape[0] < M.shape[1])
    tol = 1e-9 * max(1.0, s[0] if s.size else 1.0)
    rank = int((s > tol).sum())
    return Vh[rank:].conj().T


def _check_stabilisable(o: Object, where: str) -> None:
    for lam in _unstable(o.A):
        if _null(np.hstack([o.A - lam * np.eye(o.n), o.B]).conj().T).shape[1]:
            raise ScenarioError(f"{where}B: object {o.name!r} cannot be stabilised: its mode at {_fmt(lam)} "
                                f"(|λ| = {abs(lam):.4g}) is out of B's reach")
    try:
        P.control.dlqr(o.A, o.B, o.Q, o.R)
    except Exception as e:  # noqa: BLE001 - python-control raises several kinds for a DARE without a solution
        raise ScenarioError(f"{where}Q: object {o.name!r}: the LQR design has no stabilising solution "
                            f"({str(e).splitlines()[0]}); a mode on the unit circle that Q does not weigh?") from None


def check_seen(plant: P.Plant, Cs: list[np.ndarray]) -> None:
    """Refuse a scene with a mode at |λ| >= 1 that no sensor sees: its estimate would drift without bound."""
    C = np.vstack(Cs)
    F = plant.F
    for lam in _unstable(F):
        V = _null(np.vstack([F - lam * np.eye(plant.n_x), C]))
        if V.shape[1]:
            v = np.abs(V[:, 0])
            names = sorted({plant.object_of(k) for k in np.flatnonzero(v > 1e-6 * v.max())})
            raise ScenarioError(f"sensors: no sensor sees the mode at {_fmt(lam)} (|λ| = {abs(lam):.4g}) of "
                                f"object{'s' if len(names) > 1 else ''} {', '.join(repr(n) for n in names)}")


def _fmt(lam: complex) -> str:
    return f"{lam.real:.4g}" if abs(lam.imag) < 1e-12 else f"{lam.real:.4g}{lam.imag:+.4g}j"


def columns(plant: P.Plant, sees: Any, where: str) -> np.ndarray:
    """(n_x,) bool: the states a sensor with `sees` observes. "both", "ctl" and "unctl" are the paper's words
    (all, the controlled objects, the autonomous ones); otherwise a list of object names."""
    names = [o.name for o in plant.objects]
    if isinstance(sees, str):
        if sees not in ("both", "ctl", "unctl"):
            raise ScenarioError(f"{where}sees: expected both, ctl, unctl or a list of object names, got {sees!r}")
        keep = [True if sees == "both" else o.controlled == (sees == "ctl") for o in plant.objects]
    else:
        if not isinstance(sees, list) or not sees or not all(isinstance(s, str) for s in sees):
            raise ScenarioError(f"{where}sees: expected a non-empty list of object names, got {sees!r}")
        unknown = [s for s in sees if s not in names]
        if unknown:
            raise ScenarioError(f"{where}sees: unknown object {unknown[0]!r} (objects: {', '.join(names)})")
        keep = [n in sees for n in names]
    if not any(keep):
        raise ScenarioError(f"{where}sees: {sees!r} names no object of this scene")
    return np.concatenate([np.full(o.n, k) for o, k in zip(plant.objects, keep)])


def paper_objects(doc: dict, dt: float) -> tuple[Object, ...]:
    """The paper's two vehicles from the flat keys: `process_noise`, `q_goal`, `r_goal`, `[initial]`."""
    q = positive(take(doc, "process_noise", "", float, 1.0), "process_noise", "")
    q_goal = positive(take(doc, "q_goal", "", float, 1.0), "q_goal", "")
    r_goal = positive(take(doc, "r_goal", "", float, 1.0), "r_goal", "")
    init = take(doc, "initial", "", dict, {})
    no_extra(init, {"velocity", "v_ctl", "v_unctl"}, "initial.")
    velocity = take(init, "velocity", "initial.", str, "random-unit")
    if velocity == "fixed":
        v = {k: pair(init, k, "initial.") for k in ("v_ctl", "v_unctl")}
    elif velocity == "random-unit":
        for k in ("v_ctl", "v_unctl"):
            if k in init:
                raise ScenarioError(f'initial.{k}: only used with velocity = "fixed"')
        v = None
    else:
        raise ScenarioError(f'initial.velocity: expected "random-unit" or "fixed", got {velocity!r}')
    x0 = tuple(np.array([0.0, 0.0, *v[k]]) for k in ("v_ctl", "v_unctl")) if v else None
    return P.paper_objects(dt, q, q_goal, r_goal, x0=x0, speed=None if v else 1.0)
