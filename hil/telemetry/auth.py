"""Who may publish into a run: per-run credentials and the Zenoh authentication and access control
(ACL) of the run's hub.

A Zenoh router that has ``transport/auth/usrpwd`` configured refuses every session that does not
authenticate (so eclipse-zenoh 1.10.2 does: an anonymous client, a wrong password and an
unknown user are all refused when the session opens), and a router cannot have authentication on
one endpoint and not on another. So a hub with credentials is two routers, both in the logger
process (in docker-compose.yml two zenohd):

  hub    the run's roles connect here (``hub.sock`` in a private directory, mode 0700) with their
         user and password (usrpwd, a dictionary file). ACL, default deny: a role's user may put on
         its own keys only (``hil/<run>/<role>/cycles``, ``hil/<run>/events``), declare its own
         liveliness token (``hil/<run>/alive/<role>``), and the controller the ``info``
         queryable and its replies; everyone may subscribe and query under ``hil/**``. The
         logger's session is this router, so it records only what the ACL let in.
  relay  the public side, on the run's tcp/127.0.0.1 endpoint: no authentication, so ``hil
         monitor``, the views and a user's own client connect without credentials. The hub dials
         the relay on a second private unix socket; the relay's ACL (default deny) tells the two
         apart by link protocol: the unix link (the hub) may do everything, tcp clients may only
         subscribe, query, and receive. Even so, whatever a tcp client sends into the relay would
         meet the hub's ACL as an unauthenticated session: subscribe and query only.

The credentials are a JSON file, mode 0600 in a 0700 directory (`make_credentials`):
``{"run_id": ..., "users": {"controller": {"user": ..., "password": ...}, "plant": ..., "logger": ...}}``.
`hil run` makes one per run in a private temporary directory and removes it at the end; the roles
and the logger get its path in their configuration (``RunConfig.telemetry_credentials``, or the
environment variable ``HIL_TELEMETRY_CREDENTIALS`` for a role started from the command line).

``python -m hil.telemetry.auth --run ID --out DIR`` writes credentials.json and the hub's
dictionary (users.txt) for a hub you run yourself (docker-compose.yml does), and
``--zenohd-configs DIR`` the zenohd configuration files of both routers (compose/).
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import stat
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from hil.errors import TelemetryError
from hil.telemetry.codec import KEY_PREFIX, ROLES, alive_key, cycles_key, events_key, info_key

CREDENTIALS_ENV = "HIL_TELEMETRY_CREDENTIALS"
CREDENTIALS_FILE = "credentials.json"
DICTIONARY_FILE = "users.txt"
USERS = {"controller": "hil-controller", "plant": "hil-plant", "logger": "hil-logger"}

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
READ_MESSAGES = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
EVERYTHING = [f"{KEY_PREFIX}/**"]

# docker-compose.yml
COMPOSE_RUN = "compose"
COMPOSE_HUB = "tcp/127.0.0.1:7447"
COMPOSE_RELAY = "tcp/127.0.0.1:7448"
COMPOSE_UPSTREAM = "unixsock-stream//run/hil-relay/relay.sock"
COMPOSE_DICTIONARY = "/run/hil/users.txt"


# -- private directories ---------------------------------------------------------------------

def private_dir(prefix: str = "hil-", parent: Path | None = None) -> Path:
    """A new directory only this user can enter (0700), under `parent` (by default the system's
    temp directory)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir=parent))


def check_private_dir(path: Path) -> None:
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise TelemetryError(f"{path}: {exc.strerror}") from None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise TelemetryError(f"{path}: must be a directory of this user that nobody else may enter "
                             f"(mode 0700; it is {stat.filemode(st.st_mode)}, uid {st.st_uid})")


def remove_private_dir(path: Path | None) -> None:
    if path:
        shutil.rmtree(path, ignore_errors=True)


def hub_endpoint(directory: Path) -> str:
    """The unix socket the roles reach the authenticated hub on."""
    return f"unixsock-stream/{Path(directory).resolve()}/hub.sock"


def relay_upstream(directory: Path) -> str:
    """The unix socket the hub dials the public relay on."""
    return f"unixsock-stream/{Path(directory).resolve()}/relay.sock"


# -- credentials -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Credentials:
    run_id: str
    users: dict[str, tuple[str, str]]      # role or "logger" -> (user, password)
    path: Path | None = None

    def of(self, who: str) -> tuple[str, str]:
        try:
            return self.users[who]
        except KeyError:
            raise TelemetryError(f"{self.path}: no credentials for {who!r}") from None

    def dictionary(self) -> str:
        """The hub's ``dictionary_file``: one ``user:password`` a line."""
        return "".join(f"{u}:{p}\n" for u, p in self.users.values())


def _check_run_id(run_id: str) -> str:
    run_id = str(run_id)
    if not run_id or any(ch in run_id for ch in "/*$?#"):
        raise TelemetryError(f"run id {run_id!r}: must be one key chunk (no / * $ ? #)")
    return run_id


def _write_private(path: Path, text: str) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def make_credentials(run_id: str, directory: Path) -> Path:
    """Write fresh random credentials for the roles and the logger of `run_id` into
    `directory` (which must be private, see `private_dir`); returns the file (mode 0600)."""
    run_id = _check_run_id(run_id)
    check_private_dir(directory)
    users = {who: {"user": user, "password": secrets.token_hex(16)} for who, user in USERS.items()}
    text = json.dumps({"run_id": run_id, "users": users}, indent=2) + "\n"
    return _write_private(Path(directory) / CREDENTIALS_FILE, text)


def load_credentials(path, run_id: str | None = None) -> Credentials:
    """Read a credentials file; refuses one that others may read or that is for another run."""
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_text()
    except OSError as exc:
        raise TelemetryError(f"telemetry credentials {path}: {exc.strerror}") from None
    if st.st_mode & 0o077 or st.st_uid != os.getuid():
        raise TelemetryError(f"telemetry credentials {path}: must be this user's and readable by "
                             f"nobody else (chmod 600; it is {stat.filemode(st.st_mode)})")
    try:
        data = json.loads(text)
        users = {who: (str(u["user"]), str(u["password"])) for who, u in data["users"].items()}
        file_run = _check_run_id(data["run_id"])
    except (ValueError, KeyError, TypeError, AttributeError):
        raise TelemetryError(f"telemetry credentials {path}: not a credentials file "
                             f'({{"run_id": ..., "users": {{ROLE: {{"user": ..., "password": ...}}}}}})') from None
    if run_id is not None and file_run != str(run_id):
        raise TelemetryError(f"telemetry credentials {path}: for run {file_run!r}, not {run_id!r}")
    for who, (user, password) in users.items():
        if not user or not password or ":" in user or "\n" in user + password:
            raise TelemetryError(f"telemetry credentials {path}: bad user or password for {who!r}")
    return Credentials(file_run, users, path)


def write_dictionary(creds: Credentials, directory: Path) -> Path:
    """The hub's user/password dictionary (mode 0600) in a private `directory`."""
    check_private_dir(directory)
    path = Path(directory) / DICTIONARY_FILE
    path.unlink(missing_ok=True)
    return _write_private(path, creds.dictionary())


# -- zenoh configuration ---------------------------------------------------------------------

def hub_access_control(run_id: str) -> dict:
    """The hub's ACL: each role's user writes its own keys of `run_id`; everyone may read."""
    run_id = _check_run_id(run_id)
    rules = [
        {"id": "read", "messages": READ_MESSAGES, "flows": ["ingress"], "permission": "allow",
         "key_exprs": EVERYTHING},
        {"id": "deliver", "messages": ALL_MESSAGES, "flows": ["egress"], "permission": "allow",
         "key_exprs": EVERYTHING},
    ]
    subjects = [{"id": "anyone"}]
    policies = [{"id": "readers", "rules": ["read", "deliver"], "subjects": ["anyone"]}]
    for role in ROLES:
        own = [f"{role}-data", f"{role}-token"]
        rules += [
            {"id": f"{role}-data", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": [cycles_key(run_id, role), events_key(run_id)]},
            {"id": f"{role}-token", "messages": ["liveliness_token"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": [alive_key(run_id, role)]},
        ]
        if role == "controller":
            rules.append({"id": "controller-info", "messages": ["declare_queryable", "reply"],
                          "flows": ["ingress"], "permission": "allow", "key_exprs": [info_key(run_id)]})
            own.append("controller-info")
        subjects.append({"id": role, "usernames": [USERS[role]]})
        policies.append({"id": role, "rules": own, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def relay_access_control() -> dict:
    """The public relay's ACL: the hub's unix link does everything, tcp clients only read."""
    return {
        "enabled": True, "default_permission": "deny",
        "rules": [
            {"id": "upstream", "messages": ALL_MESSAGES, "flows": ["ingress", "egress"],
             "permission": "allow", "key_exprs": EVERYTHING},
            {"id": "read", "messages": READ_MESSAGES, "flows": ["ingress"], "permission": "allow",
             "key_exprs": EVERYTHING},
            {"id": "deliver", "messages": ALL_MESSAGES, "flows": ["egress"], "permission": "allow",
             "key_exprs": EVERYTHING},
        ],
        "subjects": [{"id": "hub", "link_protocols": ["unixsock-stream"]},
                     {"id": "public", "link_protocols": ["tcp"]}],
        "policies": [{"id": "hub", "rules": ["upstream"], "subjects": ["hub"]},
                     {"id": "public", "rules": ["read", "deliver"], "subjects": ["public"]}],
    }


def hub_settings(run_id: str, dictionary_file: Path | str) -> dict:
    """hil.telemetry.session settings of the authenticated hub router."""
    return {"transport/auth/usrpwd/dictionary_file": str(dictionary_file),
            "access_control": hub_access_control(run_id)}


def relay_settings() -> dict:
    return {"access_control": relay_access_control()}


def client_settings(creds: Credentials, who: str) -> dict:
    """hil.telemetry.session settings of a client that logs in as `who` (a role or "logger")."""
    user, password = creds.of(who)
    return {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}


def _nest(settings: dict) -> dict:
    out: dict = {}
    for key, value in settings.items():
        *parents, leaf = key.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def _router_file(listen: list[str], connect: list[str], settings: dict) -> dict:
    """A whole zenohd configuration, as hil.telemetry.session builds a router's."""
    cfg = {"mode": "router", "listen": {"endpoints": listen}, "connect": {"endpoints": connect},
           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
           "transport": {"shared_memory": {"enabled": False}}}
    extra = _nest(settings)
    cfg["transport"].update(extra.pop("transport", {}))
    cfg.update(extra)
    return cfg


def _json5(obj, indent: str = "") -> str:
    """JSON (valid JSON5), one key a line, lists of plain values on one line."""
    inner = indent + "  "
    if isinstance(obj, dict):
        items = [f"{inner}{json.dumps(k)}: {_json5(v, inner)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}" if items else "{}"
    if isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        return "[\n" + ",\n".join(inner + _json5(v, inner) for v in obj) + f"\n{indent}]"
    return json.dumps(obj)


def zenohd_configs(run_id: str = COMPOSE_RUN, hub_listen: str = COMPOSE_HUB,
                   relay_listen: str = COMPOSE_RELAY, upstream: str = COMPOSE_UPSTREAM,
                   dictionary_file: str = COMPOSE_DICTIONARY) -> dict[str, str]:
    """{"hub.json5": text, "relay.json5": text}: both routers of a hub as zenohd files (the same
    settings the logger gives its two routers)."""
    head = ("// Generated by `python -m hil.telemetry.auth --zenohd-configs DIR` (hil.telemetry.auth);\n"
            "// regenerate instead of editing. See docs/integrity.md.\n")
    files = {
        "hub.json5": _router_file([hub_listen], [upstream], hub_settings(run_id, dictionary_file)),
        "relay.json5": _router_file([relay_listen, upstream], [], relay_settings()),
    }
    return {name: head + _json5(cfg) + "\n" for name, cfg in files.items()}


# -- command line ----------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.telemetry.auth",
                                description="credentials and zenohd configuration of a run's hub")
    p.add_argument("--run", dest="run_id", default=COMPOSE_RUN, help="run id (default: compose)")
    p.add_argument("--out", help="write credentials.json and users.txt here (made mode 0700)")
    p.add_argument("--zenohd-configs", metavar="DIR", help="write hub.json5 and relay.json5 here")
    args = p.parse_args(argv)
    try:
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            os.chmod(out, 0o700)
            for name in (CREDENTIALS_FILE, DICTIONARY_FILE):
                (out / name).unlink(missing_ok=True)
            path = make_credentials(args.run_id, out)
            write_dictionary(load_credentials(path, args.run_id), out)
            print(f"wrote {path} and {out / DICTIONARY_FILE}")
        if args.zenohd_configs:
            out = Path(args.zenohd_configs)
            out.mkdir(parents=True, exist_ok=True)
            for name, text in zenohd_configs(args.run_id).items():
                (out / name).write_text(text)
                print(f"wrote {out / name}")
    except TelemetryError as exc:
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
