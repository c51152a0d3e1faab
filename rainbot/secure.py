"""`rainbot-svc secure init DIR`: what a bench needs to be reachable only by whom it should be (Zenoh TLS and
user/password authentication): a CA, the router's certificate, one user per role with a random password,
and a bench config per role (the given bench config with its [zenoh] section pointed at the TLS router).
`rainbot-svc router --secure DIR` then listens on TLS only and admits only those users.

Each process holds only its own secrets: a role's file (`as-<role>.toml`) carries everything that role
needs and nothing of another's (its password; the CA's certificate and, with `--mtls`, its own key and
certificate, inline as base64), so a unit is given exactly one file (systemd's `LoadCredential=`:
deploy/systemd/secured). The router's are `router.toml` and `users.txt`. Zenoh's user/password check
is an HMAC challenge over the password itself, so the router's file must hold the passwords as they are
(a hash there would be the password): it is 0600 and only the router's unit is given it. The CA's key is
written to a folder of its own beside DIR (`DIR-ca`), never into DIR: move it off the machine.
"""

from __future__ import annotations

import argparse
import base64
import ipaddress
import os
import secrets
import shutil
import subprocess
from pathlib import Path
from typing import Any

import tomli_w

from .shared.config import load_config
from .shared.errors import BadInput, DeviceError
from .shared.roles import commands, roles, services

EVERY_MESSAGE = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                 "liveliness_query", "declare_liveliness_subscriber"]


def _rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def access_control(cell: str, mtls: bool = False) -> dict[str, Any]:
    """The router's rules for one cell, deny by default. A device publishes, serves and declares only its own
    keys of this cell (`rainbot/<cell>/<service>/**`: a leaked gantry credential is this cell's gantry and
    nothing else); a viewer watches, may e-stop and pause (a stop never waits for a privilege); the
    console may also ask this cell's gate, which alone may send the verbs the console offers an operator
    (shared/roles.py); an operator may do anything. A query is allowed into the router from the caller and
    out of it to each responder, so a device is also reachable by the wildcard queries clients make."""
    root = f"rainbot/{cell}"
    # People watch, and stop, any cell the network carries (`estop --all-cells`); what acts is this cell's.
    see = [_rule("see-in", "ingress", ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"],
                 ["rainbot/**"]),
           _rule("see-out", "egress", ["put", "delete", "reply", "liveliness_token"], ["rainbot/**"]),
           _rule("read-and-stop", "ingress", ["query"], ["rainbot/*/*/state", "rainbot/*/estop/**",
                                                           "rainbot/*/run/deck"])]
    rules = [*see, {"id": "everything", "permission": "allow", "messages": EVERY_MESSAGE, "key_exprs": ["rainbot/**"]},
             # A device hears the leases of whoever drives a run (its dead-man, shared/deadman.py); only an
             # operator (a run's process) may put one.
             _rule("leases-in", "ingress", ["declare_subscriber"], [f"{root}/lease/*"]),
             _rule("leases-out", "egress", ["put"], [f"{root}/lease/*"])]
    for svc in services():  # what a device watches of others' keys, as its package declares
        if svc.device and svc.watches:
            keys = [f"{root}/{k}" for k in svc.watches]
            rules += [_rule(f"watch-{svc.name}-in", "ingress", ["declare_subscriber"], keys),
                      _rule(f"watch-{svc.name}-out", "egress", ["put"], keys)]
    for svc in services():  # who holds a run's lease besides an operator (the run service: its engine's)
        if svc.holds_lease:
            rules.append(_rule(f"lease-{svc.name}-in", "ingress", ["put"], [f"{root}/lease/{svc.name}"]))
    for role, verbs in commands().items():
        if verbs:
            rules.append(_rule(f"commands-{role}", "ingress", ["query"],
                               sorted({f"{root}/{service}/cmd/{verb}" for service, verb in verbs})))
    for name in (svc.name for svc in services()):  # each serves keys of its own (a service of that name)
        own = [f"{root}/{name}/**", f"{root}/estop/{name}", f"{root}/alive/{name}"]
        rules += [_rule(f"own-{name}-in", "ingress", ["put", "delete", "declare_queryable", "declare_subscriber",
                                                     "liveliness_token", "reply"], own),
                  _rule(f"own-{name}-out", "egress", ["query", "put"],
                        [f"{root}/{name}/**", f"{root}/*/state", f"{root}/estop/**"])]
    seeing = [r["id"] for r in see]
    policies = [{"rules": ["everything"], "subjects": ["operator"]},
                {"rules": [*seeing, "commands-viewer"], "subjects": ["viewer"]}]
    for svc in services():
        name = svc.name
        if not svc.device:
            policies.append({"rules": [*seeing, *([f"commands-{name}"] if svc.sends else []), f"own-{name}-in",
                                       f"own-{name}-out", *([f"lease-{name}-in"] if svc.holds_lease else [])],
                             "subjects": [name]})
            continue
        extra = [f"watch-{name}-in", f"watch-{name}-out"] if svc.watches else []
        policies.append({"rules": [f"own-{name}-in", f"own-{name}-out", "leases-in", "leases-out", *extra],
                         "subjects": [name]})
    # With mutual TLS a subject is its user name AND its certificate's common name: a password alone, or a
    # certificate alone, is not enough.
    subjects = [{"id": role, "usernames": [role], **({"cert_common_names": [role]} if mtls else {})}
                for role in roles()]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import add_config

    p = sub.add_parser("secure", help="make the certificates, users and per-role configs of a secured bench")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    init = verbs.add_parser("init", help="a CA, the router's certificate, one user per role, a config per role",
                            description="Writes into DIR: ca.crt and router.crt (public), router.toml and users.txt "
                            "(the router's), and as-<role>.toml for each role (each includes the --config bench "
                            "config and carries that role's secrets alone); the CA's key into DIR-ca.")
    add_config(init)
    init.add_argument("dir", help="the folder to write (must be empty or absent)")
    init.add_argument("--host", action="append", default=[],
                      help="a name or address clients dial for the router (repeatable; localhost is always in)")
    init.add_argument("--listen", default="tls/127.0.0.1:7447", help="the router's TLS endpoint")
    init.add_argument("--mtls", action="store_true",
                      help="mutual TLS: a client certificate per role (common name = the role), required by the "
                      "router on top of the role's password")
    init.add_argument("--ca-dir", help="where the CA's key goes (default: DIR-ca beside DIR; keep it offline)")
    init.set_defaults(func=cmd_init)


def _openssl(*args: str, cwd: Path) -> None:
    if shutil.which("openssl") is None:
        raise DeviceError("secure init needs the openssl tool (apt install openssl)")
    res = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=120)
    if res.returncode != 0:
        raise DeviceError(f"openssl {args[0]} failed: {res.stderr.strip()[:300]}")


def _san(hosts: list[str]) -> str:
    names = ["DNS:localhost", "IP:127.0.0.1"]
    for h in hosts:
        try:
            names.append(f"IP:{ipaddress.ip_address(h)}")
        except ValueError:
            names.append(f"DNS:{h}")
    return ",".join(dict.fromkeys(names))


def _signed(work: Path, name: str, common_name: str, extensions: str) -> None:
    """`name`.key and `name`.crt in `work`, signed by the CA there."""
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={common_name}", "-keyout", f"{name}.key",
             "-out", f"{name}.csr", cwd=work)
    (work / f"{name}.ext").write_text(extensions)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "825", "-extfile", f"{name}.ext", "-out", f"{name}.crt", cwd=work)
    for f in (f"{name}.csr", f"{name}.ext", "ca.srl"):
        (work / f).unlink(missing_ok=True)
    os.chmod(work / f"{name}.key", 0o600)


def make_certificates(work: Path, hosts: list[str], clients: tuple[str, ...] = ()) -> None:
    """In `work` (a private folder): the CA, the router's certificate (for the names clients dial) and, for
    mutual TLS, one client certificate per name in `clients` (its common name: the role the router's
    access control knows it by)."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "3650", "-subj", "/CN=rainbot bench CA",
             "-keyout", "ca.key", "-out", "ca.crt", cwd=work)
    os.chmod(work / "ca.key", 0o600)
    _signed(work, "router", "rainbot router", f"subjectAltName={_san(hosts)}\nextendedKeyUsage=serverAuth\n")
    for name in clients:
        _signed(work, name, name, "extendedKeyUsage=clientAuth\n")


def _private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def _b64(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode()


def role_config(bench: Path, zenoh: dict[str, Any], **tables: dict[str, Any]) -> str:
    """A role's config file: the bench config included, its Zenoh (and other) settings laid over it."""
    return tomli_w.dumps({"include": str(bench), "zenoh": zenoh, **tables})


def _empty_or_absent(path: Path, what: str) -> None:
    if path.exists() and any(path.iterdir()):
        raise BadInput(f"{what}: {path} is not empty (secure init never overwrites credentials)", field=what)


def cmd_init(args: argparse.Namespace) -> int:
    out = Path(args.dir).resolve()
    ca_dir = Path(args.ca_dir).resolve() if args.ca_dir else out.with_name(out.name + "-ca")
    _empty_or_absent(out, "dir")
    _empty_or_absent(ca_dir, "ca_dir")
    if ca_dir == out or out in ca_dir.parents:
        raise BadInput(f"--ca-dir: {ca_dir} is inside {out}: the CA's key must not travel with the bench's files",
                       field="ca_dir")
    if not args.listen.startswith("tls/"):
        raise BadInput(f"--listen: {args.listen!r} is not a tls/ endpoint", field="listen")
    if not args.config:
        raise BadInput("--config: the bench config to secure (each role's config includes it)", field="config")
    bench = Path(args.config).resolve()
    cell = load_config(bench).cell  # a bench config that does not load is refused before anything is written
    for d in (out, ca_dir):
        d.mkdir(parents=True, exist_ok=True)
        os.chmod(d, 0o700)
    work = ca_dir  # the keys are made beside the CA's, then each is carried inline by the one file that needs it
    make_certificates(work, args.host, roles() if args.mtls else ())
    for public in ("ca.crt", "router.crt"):
        shutil.copy(work / public, out / public)
        os.chmod(out / public, 0o644)
    passwords = {role: secrets.token_urlsafe(18) for role in roles()}
    _private(out / "users.txt", "".join(f"{role}:{pw}\n" for role, pw in passwords.items()))
    ca = {"root_ca_certificate_base64": _b64(work / "ca.crt")}
    mtls = {"enable_mtls": True, **ca} if args.mtls else {}
    _private(out / "router.toml", role_config(
        bench, {"mode": "router", "tls": {"listen_certificate_base64": _b64(work / "router.crt"),
                                          "listen_private_key_base64": _b64(work / "router.key"), **mtls},
                "extra": {"access_control": access_control(cell, args.mtls)}},
        router={"listen": [args.listen], "users_file": "users.txt"}))
    endpoint = f"tls/{(args.host or ['localhost'])[0]}:{args.listen.rsplit(':', 1)[1]}"
    for role, pw in passwords.items():
        own = {"connect_certificate_base64": _b64(work / f"{role}.crt"),
               "connect_private_key_base64": _b64(work / f"{role}.key")} if args.mtls else {}
        tables = {"gate": {"operators": {}}} if role == "gate" else {}  # the operators' hashes: gate-password
        _private(out / f"as-{role}.toml", role_config(bench, {
            "mode": "client", "connect": [endpoint], "user": role, "password": pw,
            "tls": {**ca, **mtls, **own}}, **tables))
    for f in work.iterdir():  # the CA's folder keeps its key and certificate only
        if f.name not in ("ca.key", "ca.crt"):
            f.unlink()
    print(f"secure: CA, router certificate{', a certificate per role' if args.mtls else ''} and {len(roles())} "
          f"users for cell {cell!r} in {out}")
    print(f"  router:   rainbot-svc router --secure {out}   (listens on {args.listen}; its files: router.toml, "
          "users.txt)")
    print(f"  services: rainbot-svc gantry --config {out / 'as-gantry.toml'}   (each role's one file: as-<role>.toml)")
    print(f"  people:   --config {out / 'as-operator.toml'} or {out / 'as-viewer.toml'}; operators of the console: "
          f"rainbot-svc gate-password, into [gate.operators] of {out / 'as-gate.toml'}")
    print(f"  the CA's key is in {ca_dir / 'ca.key'}: move it off this machine (it signs router certificates)")
    return 0
