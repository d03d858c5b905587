"""Who may join a run, and what each of its services may publish: per-run credentials and Zenoh access control.

The launcher is the run's Zenoh router, and the only endpoint there is: the services are
its clients and listen on nothing. It draws a password per service for this run, hands each
service its own in a file only the user can read, and authenticates every session with
Zenoh's user/password scheme (challenge-response: only an HMAC of the password keyed by the
router's nonce crosses the link), so a session without the run's credentials connects to
nothing. Every message a client sends enters the router, where Zenoh's access-control list
lets each service put only under its own topics (`topics`) and declare only its own liveliness
tokens; anything else is dropped.

Why a star around the launcher rather than a mesh of peers: Zenoh learns a username only on
the side that accepts a link, so only a node that accepts every link can filter by sender.
`hand_over` moves that router out of the launcher into a `zenohd` of the user's, with the
same passwords and rules (`transport.write_router_config`); the launcher is then one more client.
"""
from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from scc_net.emulator import dataflow
from scc_net.emulator.dataflow import LAUNCHER

DICTIONARY = "users"  # the router's user:password file, next to the services' files


class CredentialsError(ValueError):
    """A credentials file that cannot be used, said in one line naming it."""


def topics(name: str) -> list[str]:
    """The key expressions (under the run's prefix) service `name` publishes on: its own topic tree
    (`dataflow`)."""
    tree = dataflow.own_tree(name)
    return [tree if name == LAUNCHER else f"{tree}/**"]


@dataclass(frozen=True)
class Credentials:
    """One session's name and password for one run; the launcher's also name the run's users (it is the router)."""

    run_id: str
    user: str
    password: str
    users: tuple[str, ...] = ()  # the launcher's only: every service, for the access-control list
    dictionary: str | None = None  # the launcher's only: the user:password file it checks sessions against

    @property
    def router(self) -> bool:
        return self.dictionary is not None

    def zenoh(self, prefix: str) -> dict[str, str]:
        """Zenoh config entries (key -> JSON) that authenticate this session and, for the router, filter its clients."""
        auth = {"user": self.user, "password": self.password}
        if not self.router:
            return {"transport/auth/usrpwd": json.dumps(auth)}
        return {"transport/auth/usrpwd": json.dumps({**auth, "dictionary_file": self.dictionary}),
                "access_control": json.dumps(access_control(prefix, self.users))}


def access_control(prefix: str, users: Iterable[str]) -> dict:
    """Zenoh's ACL for the router: each user puts only on its `topics`, declares only its own liveliness
    tokens, and may subscribe to anything in the run; the router sends its clients anything in the run."""
    run = [f"{prefix}/**"]
    rules = [{"id": "listen", "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              "flows": ["ingress"], "permission": "allow", "key_exprs": run},
             {"id": "deliver", "messages": ["put", "declare_subscriber", "liveliness_token",
                                            "declare_liveliness_subscriber", "liveliness_query"],
              "flows": ["egress"], "permission": "allow", "key_exprs": run}]
    subjects, policies = [], []
    for u in users:
        own = [f"live-{u}"]
        rules.append({"id": own[0], "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow",
                      "key_exprs": [f"{prefix}/alive/{u}", f"{prefix}/ready/{u}"]})
        if keys := topics(u):
            own.append(f"put-{u}")
            rules.append({"id": own[1], "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                          "key_exprs": [f"{prefix}/{k}" for k in keys]})
        subjects.append({"id": u, "usernames": [u]})
        policies.append({"rules": ["listen", "deliver", *own], "subjects": [u]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def write_private(path: Path, text: str) -> None:
    """Create `path` readable and writable by the user only (never briefly wider), whole or not at all: it is
    written beside and renamed into place, so a reader that sees the file (a `zenohd -c` started the moment the
    launcher names it, a service reading its credentials) never reads it half-written."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def issue(run_id: str, services: Iterable[str], folder: Path) -> Credentials:
    """Draw this run's passwords; write `<service>.json` for each service and the launcher into `folder`
    (made mode 0700 if absent), with the router's dictionary. Returns the launcher's credentials."""
    services = list(services)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    passwords = {name: secrets.token_urlsafe(24) for name in [LAUNCHER, *services]}
    for name, password in passwords.items():
        write_private(folder / f"{name}.json", json.dumps({"run_id": run_id, "user": name, "password": password}))
    write_private(folder / DICTIONARY, "".join(f"{n}:{p}\n" for n, p in passwords.items()))
    return Credentials(run_id, LAUNCHER, passwords[LAUNCHER], tuple(services), str(folder / DICTIONARY))


def hand_over(launcher: Credentials, dictionary: Path) -> tuple[Credentials, Credentials]:
    """The run's router moved out of the launcher into a `zenohd` of the user's: (that router's credentials,
    checking the run's passwords, copied to `dictionary` (0600), with the launcher among the users its
    access-control list names; the launcher's credentials as one more of its clients)."""
    write_private(dictionary, Path(launcher.dictionary).read_text())
    router = Credentials(launcher.run_id, launcher.user, launcher.password, (LAUNCHER, *launcher.users),
                         str(dictionary.resolve()))
    return router, Credentials(launcher.run_id, launcher.user, launcher.password)


def load(path: Path, run_id: str, user: str | None = None) -> Credentials:
    """A service's credentials from `path`; refused, naming the file, if others can read it, or it is another
    run's or (given `user`) another service's."""
    try:
        mode = path.stat().st_mode & 0o777
        text = path.read_text()
    except OSError as e:
        raise CredentialsError(f"{path}: cannot read credentials: {e.strerror}") from None
    if mode & 0o077:
        raise CredentialsError(f"{path}: credentials readable by others (mode {mode:o}); chmod 600 it")
    try:
        doc = json.loads(text)
        creds = Credentials(str(doc["run_id"]), str(doc["user"]), str(doc["password"]))
    except (ValueError, KeyError, TypeError) as e:
        raise CredentialsError(f"{path}: not a credentials file ({type(e).__name__}: {e})") from None
    if creds.run_id != run_id:
        raise CredentialsError(f"{path}: credentials for run {creds.run_id}, not {run_id}")
    if user is not None and creds.user != user:
        raise CredentialsError(f"{path}: credentials of {creds.user}, not {user}")
    return creds


def load_launcher(folder: Path, run_id: str, services: Iterable[str]) -> Credentials:
    """The launcher's credentials from a folder `issue` filled (`replay --credentials` reuses one)."""
    c = load(folder / f"{LAUNCHER}.json", run_id)
    return Credentials(c.run_id, c.user, c.password, tuple(services), str(folder / DICTIONARY))
