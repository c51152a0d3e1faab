"""`rainbot-svc secure init DIR`: what a bench needs to be reachable only by whom it should be (Zenoh TLS and
user/password authentication): a CA, the router's certificate, one user per role with a random password,
and a bench config per role (the given bench config with its [zenoh] section pointed at the TLS router).
`rainbot-svc router --secure DIR` then listens on TLS only and admits only those users.

Keys and passwords are written 0600 and never printed; the CA's key stays in DIR (keep it offline).
"""

from __future__ import annotations

import argparse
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
from .shared.roles import DEVICES, ROLES

EVERY_MESSAGE = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                 "liveliness_query", "declare_liveliness_subscriber"]


def _rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def access_control(mtls: bool = False) -> dict[str, Any]:
    """The router's rules, deny by default. A device publishes, serves and declares only its own keys;
    a viewer subscribes, reads state and may e-stop (a stop never waits for a privilege); the console is a
    viewer that may also send commands (for the operators logged in to it) and serves its own keys, as the
    twin does; an operator may do anything. A query is allowed into the router from the caller and out of
    it to each responder, so a device is also reachable by the wildcard queries clients make."""
    see = [_rule("see-in", "ingress", ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"],
                 ["rainbot/**"]),
           _rule("see-out", "egress", ["put", "delete", "reply", "liveliness_token"], ["rainbot/**"]),
           _rule("read-and-stop", "ingress", ["query"], ["rainbot/*/*/state", "rainbot/*/estop/**"])]
    rules = [*see, {"id": "everything", "permission": "allow", "messages": EVERY_MESSAGE, "key_exprs": ["rainbot/**"]},
             _rule("command", "ingress", ["query"], ["rainbot/*/*/cmd/**"])]
    policies = [{"rules": ["everything"], "subjects": ["operator"]},
                {"rules": [r["id"] for r in see], "subjects": ["viewer"]},
                {"rules": [*(r["id"] for r in see), "command", "own-console-in", "own-console-out"],
                 "subjects": ["console"]},
                {"rules": [*(r["id"] for r in see), "own-twin-in", "own-twin-out"], "subjects": ["twin"]}]
    # A device hears the leases of whoever drives a run (its dead-man, shared/deadman.py); only an operator
    # (a run's process) may put one.
    rules += [_rule("leases-in", "ingress", ["declare_subscriber"], ["rainbot/*/lease/*"]),
              _rule("leases-out", "egress", ["put"], ["rainbot/*/lease/*"])]
    for name in (*DEVICES, "console", "twin"):
        own = [f"rainbot/*/{name}/**", f"rainbot/*/estop/{name}", f"rainbot/*/alive/{name}"]
        rules += [_rule(f"own-{name}-in", "ingress", ["put", "delete", "declare_queryable", "declare_subscriber",
                                                     "liveliness_token", "reply"], own),
                  _rule(f"own-{name}-out", "egress", ["query", "put"],
                        [f"rainbot/*/{name}/**", "rainbot/*/*/state", "rainbot/*/estop/**"])]
        if name in DEVICES:
            policies.append({"rules": [f"own-{name}-in", f"own-{name}-out", "leases-in", "leases-out"],
                             "subjects": [name]})
    # With mutual TLS a subject is its user name AND its certificate's common name: a password alone, or a
    # certificate alone, is not enough.
    subjects = [{"id": role, "usernames": [role], **({"cert_common_names": [role]} if mtls else {})} for role in ROLES]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import add_config

    p = sub.add_parser("secure", help="make the certificates, users and per-role configs of a secured bench")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    init = verbs.add_parser("init", help="a CA, the router's certificate, one user per role, a config per role",
                            description="Writes into DIR: ca.crt, ca.key, router.crt, router.key, users.txt, "
                            "router.toml and as-<role>.toml for each role (each includes the --config bench config).")
    add_config(init)
    init.add_argument("dir", help="the folder to write (must be empty or absent)")
    init.add_argument("--host", action="append", default=[],
                      help="a name or address clients dial for the router (repeatable; localhost is always in)")
    init.add_argument("--listen", default="tls/127.0.0.1:7447", help="the router's TLS endpoint")
    init.add_argument("--mtls", action="store_true",
                      help="mutual TLS: a client certificate per role (common name = the role), required by the "
                      "router on top of the role's password")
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


def _signed(out: Path, name: str, common_name: str, extensions: str) -> None:
    """`name`.key and `name`.crt, signed by the CA in `out`."""
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={common_name}", "-keyout", f"{name}.key",
             "-out", f"{name}.csr", cwd=out)
    (out / f"{name}.ext").write_text(extensions)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "825", "-extfile", f"{name}.ext", "-out", f"{name}.crt", cwd=out)
    for f in (f"{name}.csr", f"{name}.ext", "ca.srl"):
        (out / f).unlink(missing_ok=True)
    os.chmod(out / f"{name}.key", 0o600)


def make_certificates(out: Path, hosts: list[str], clients: tuple[str, ...] = ()) -> None:
    """The CA, the router's certificate (for the names clients dial) and, for mutual TLS, one client
    certificate per name in `clients` (its common name: the role the router's access control knows it by)."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "3650", "-subj", "/CN=rainbot bench CA",
             "-keyout", "ca.key", "-out", "ca.crt", cwd=out)
    os.chmod(out / "ca.key", 0o600)
    _signed(out, "router", "rainbot router", f"subjectAltName={_san(hosts)}\nextendedKeyUsage=serverAuth\n")
    for name in clients:
        _signed(out, name, name, "extendedKeyUsage=clientAuth\n")


def _private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def role_config(bench: Path, zenoh: dict[str, Any], router: dict[str, Any] | None = None) -> str:
    """A role's config file: the bench config included, its Zenoh (and router) settings laid over it."""
    data: dict[str, Any] = {"include": str(bench), "zenoh": zenoh}
    if router is not None:
        data["router"] = router
    return tomli_w.dumps(data)


def cmd_init(args: argparse.Namespace) -> int:
    out = Path(args.dir).resolve()
    if out.exists() and any(out.iterdir()):
        raise BadInput(f"dir: {out} is not empty (secure init never overwrites credentials)", field="dir")
    if not args.listen.startswith("tls/"):
        raise BadInput(f"--listen: {args.listen!r} is not a tls/ endpoint", field="listen")
    if not args.config:
        raise BadInput("--config: the bench config to secure (each role's config includes it)", field="config")
    bench = Path(args.config).resolve()
    load_config(bench)  # a bench config that does not load is refused before anything is written
    out.mkdir(parents=True, exist_ok=True)
    make_certificates(out, args.host, ROLES if args.mtls else ())
    passwords = {role: secrets.token_urlsafe(18) for role in ROLES}
    _private(out / "users.txt", "".join(f"{role}:{pw}\n" for role, pw in passwords.items()))
    mtls = {"enable_mtls": True, "root_ca_certificate": str(out / "ca.crt")} if args.mtls else {}
    _private(out / "router.toml", role_config(
        bench, {"mode": "router", "tls": {"listen_certificate": str(out / "router.crt"),
                                          "listen_private_key": str(out / "router.key"), **mtls},
                "extra": {"access_control": access_control(args.mtls)}},
        {"listen": [args.listen], "users_file": str(out / "users.txt")}))
    endpoint = f"tls/{(args.host or ['localhost'])[0]}:{args.listen.rsplit(':', 1)[1]}"
    for role, pw in passwords.items():
        own = {"connect_certificate": str(out / f"{role}.crt"), "connect_private_key": str(out / f"{role}.key")}
        _private(out / f"as-{role}.toml", role_config(bench, {
            "mode": "client", "connect": [endpoint], "user": role, "password": pw,
            "tls": {"root_ca_certificate": str(out / "ca.crt"), **(mtls and {**mtls, **own})}}))
    print(f"secure: CA, router certificate{', a certificate per role' if args.mtls else ''} and {len(ROLES)} "
          f"users in {out}")
    print(f"  router:   rainbot-svc router --secure {out}   (listens on {args.listen})")
    print(f"  services: rainbot-svc gantry --config {out / 'as-gantry.toml'}   (as-pipette, as-sensor, as-bench, ...)")
    print(f"  people:   --config {out / 'as-operator.toml'} or {out / 'as-viewer.toml'}; keep ca.key offline")
    return 0
