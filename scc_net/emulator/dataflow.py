"""The emulator's dataflow, declared once: its services, the topics each publishes, their message types.

The launcher (which services to start and wait for), the access-control list (each service publishes only
under its own prefix), the fork server (what to preload), the recorder (each topic's schema), the live view
and replay all read this module. Topic keys are relative to the run's prefix `scc/<run-id>/`; `{s}` is a
sensor index.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

from scc_net.emulator import messages as m

LAUNCHER = "launcher"


@dataclass(frozen=True)
class Service:
    name: str  # as the launcher and the logs call it; a per-sensor service is `<name>-<s>`
    module: str  # started as `python -m <module>`
    prefix: str  # the topic tree it publishes under ({s}: its sensor)
    per_sensor: bool = False

    def node(self, s: int | None = None) -> str:
        return f"{self.name}-{s}" if self.per_sensor else self.name

    def tree(self, s: int | None = None) -> str:
        return self.prefix.format(s=s)


SERVICES = (
    Service("plant", "services.plant", "plant"),
    Service("sensor", "services.sensor", "sensor/{s}", per_sensor=True),
    Service("link", "services.link", "link"),
    Service("fusion", "services.fusion", "fusion"),
    Service("controller", "services.controller", "controller"),
    Service("rate_agent", "services.rate_agent", "rate"),
    Service("recorder", "services.recorder", "recorder"),
)
RECORDER = "recorder"


@dataclass(frozen=True)
class Topic:
    key: str  # e.g. "plant/obs/{s}"
    message: type[m.Message]
    publisher: str  # a Service name, or the launcher
    readers: tuple[str, ...]  # Service names (the recorder reads everything)
    doc: str


TOPICS = (
    Topic("plant/truth", m.Truth, "plant", ("launcher",), "x_t, x_des,t, u_t, J_t; whether the control missed the slot"),
    Topic("plant/noise", m.Noise, "plant", ("fusion", "rate_agent"), "every sensor's noise state W_t"),
    Topic("plant/obs/{s}", m.Observation, "plant", ("sensor", "launcher"), "sensor s's observation y_t^s"),
    Topic("plant/applied", m.Control, "plant", ("fusion",), "the control the plant applied (0: it coasted)"),
    Topic("rate/grant", m.Grant, "rate_agent", ("sensor", "link", "fusion", "launcher"), "r_t^s for every sensor"),
    Topic("rate/queue", m.Queue, "rate_agent", (), "the virtual queue V_t before slot t's grant"),
    Topic("sensor/{s}/tx", m.Sent, "sensor", ("link", "launcher"), "sensor s's codeword as sent"),
    Topic("link/rx/{s}", m.Rx, "link", ("fusion", "launcher"), "what the link delivers of sensor s this slot"),
    Topic("link/ack/{s}", m.Ack, "link", ("sensor",), "the rate sensor s's decoder decodes its codeword at"),
    Topic("link/inputs", m.Json, "link", (), "a slot the shim had no grant for in time (realtime)"),
    Topic("fusion/estimate", m.Estimate, "fusion", ("controller", "rate_agent", "launcher"), "x̂_t|t, Σ_t|t"),
    Topic("fusion/decoded", m.Decoded, "fusion", ("launcher",), "ŷ of one decoded codeword"),
    Topic("fusion/downlink", m.Downlink, "fusion", ("sensor",), "all the fusion took in a slot (downlink)"),
    Topic("fusion/inputs", m.Json, "fusion", (), "a slot the fusion had no grant for in time (realtime)"),
    Topic("controller/u", m.Control, "controller", ("plant", "launcher"), "u_ctl,t"),
    Topic("controller/inputs", m.Json, "controller", (), "a slot controlled on a predicted estimate"),
    Topic("{service}/stats", m.Json, "*", ("launcher",), "a service's counters at the end of the run"),
    Topic("{service}/health", m.Json, "*", ("launcher",), "a service's longest stop, and its counters"),
    Topic("{service}/resend", m.Json, "*", ("*",), "a reader asks a publisher to send a topic again"),
    Topic("ctl", m.Json, LAUNCHER, ("*",), "the launcher's start and stop"),
)


def service(name: str) -> Service:
    """The Service of a node name (`sensor-3` -> sensor)."""
    for svc in SERVICES:
        if name == svc.name or (svc.per_sensor and re.fullmatch(rf"{svc.name}-\d+", name)):
            return svc
    raise KeyError(f"no service {name!r}")


def sensor_index(name: str) -> int:
    """The sensor of a per-sensor node name (`sensor-3` -> 3)."""
    return int(name.rsplit("-", 1)[1])


def node_names(n_sensors: int, record: bool = False) -> list[str]:
    """Every node of a run, in start order: one per service, one per sensor for the per-sensor ones."""
    names = []
    for svc in SERVICES:
        if svc.name == RECORDER and not record:
            continue
        names += [svc.node(s) for s in range(n_sensors)] if svc.per_sensor else [svc.name]
    return names


def own_tree(name: str) -> str:
    """The topic tree node `name` publishes under (the launcher: `ctl`)."""
    if name == LAUNCHER:
        return "ctl"
    svc = service(name)
    return svc.tree(sensor_index(name) if svc.per_sensor else None)


def node_of(tree: str) -> str:
    """The node that publishes under a topic tree (`sensor/3` -> sensor-3, `rate` -> rate_agent)."""
    for svc in SERVICES:
        if svc.per_sensor and (mt := re.fullmatch(svc.prefix.replace("{s}", r"(\d+)"), tree)):
            return svc.node(int(mt.group(1)))
        if tree == svc.prefix:
            return svc.name
    return tree


@lru_cache(maxsize=None)
def _pattern(key: str) -> re.Pattern:
    return re.compile(re.escape(key).replace(r"\{s\}", r"\d+").replace(r"\{service\}", r"[\w/]+"))


@lru_cache(maxsize=4096)
def topic(key: str) -> Topic | None:
    """The declared topic a key (relative to the run's prefix) is an instance of; None for an undeclared one."""
    for tp in TOPICS:
        if _pattern(tp.key).fullmatch(key):
            return tp
    return None


def message_type(key: str) -> type[m.Message]:
    """The message type of a key; an undeclared key is taken as JSON (the recorder keeps its bytes)."""
    tp = topic(key)
    return tp.message if tp is not None else m.Json


def sensor_of(key: str) -> int | None:
    """The sensor index in a per-sensor key (`link/rx/3` -> 3)."""
    mt = re.search(r"(?:^|/)(\d+)(?:/|$)", key)
    return int(mt.group(1)) if mt else None
