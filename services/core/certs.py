"""``poker-certs``: the cell's identities and who may do what.

    poker-certs init --out DIR [--hosts H ...]      a certificate authority and one key and
                                                    certificate per identity of the cell
    poker-certs add NAME --role ROLE --out DIR      one more identity
    poker-certs acl --out DIR [--table T]           the router's access-control file from the roles

An identity is a certificate's common name; its role (``roles.json`` in DIR) says what it may do
(:data:`ROLES`). Keys are written mode 0600. The router's certificate names the ``--hosts`` it is
reached at, so the other side can check it is talking to the cell's router.
"""
from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import sys
from pathlib import Path

from .errors import ConfigError

SERVICES = ("arm", "camera", "detector", "strategy", "sim")
IDENTITIES = {"router": "router", "conductor": "conductor", **{s: "service" for s in SERVICES}, "view": "view",
              "operator": "operator", "reader": "reader"}
ROLES = {
    "router": "routes; the access-control file is enforced on it",
    "service": "declares its own queryables, liveliness token and publications under its own key space; reads state",
    "conductor": "its own key space, and every service's @cmd verbs; reads everything",
    "operator": "a person's CLI that may steer: every @cmd verb; reads everything",
    "view": "the operator's page: its own key space and the conductor's @cmd verbs; reads everything",
    "reader": "gets and subscribes to state, events and frames, nothing else",
}
# what a service must ask of another to do its own job (the design's only service-to-service calls)
SERVICE_CALLS = {"detector": ("camera/@cmd/capture",), "camera": ("sim/@cmd/render",)}
# the arm hosts the twin's Zenoh face when it runs the twin in its own process
HOSTED = {"arm": ("sim",)}
VALID_DAYS = 3650


def _crypto():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    return x509, hashes, serialization, ec, NameOID


def _write_key(path: Path, key) -> None:
    _, _, serialization, _, _ = _crypto()
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _certificate(name: str, key, issuer_name, issuer_key, ca: bool, hosts=()):
    x509, hashes, _, _, NameOID = _crypto()
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
               .issuer_name(issuer_name or x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    sans = [x509.DNSName(name)]
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    if not ca:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def _pem(cert) -> bytes:
    _, _, serialization, _, _ = _crypto()
    return cert.public_bytes(serialization.Encoding.PEM)


def _load_ca(out: Path):
    x509, _, serialization, _, _ = _crypto()
    if not (out / "ca.pem").exists() or not (out / "ca.key").exists():
        raise ConfigError(f"{out}: no certificate authority here (run 'poker-certs init --out {out}' first)")
    cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), None)
    return cert, key


def _roles(out: Path) -> dict[str, str]:
    path = out / "roles.json"
    return json.loads(path.read_text()) if path.exists() else {}


def add_identity(out: Path, name: str, role: str, hosts=()) -> Path:
    """A key (mode 0600) and a certificate signed by the cell's authority, and its role."""
    _, _, _, ec, _ = _crypto()
    if role not in ROLES:
        raise ConfigError(f"role {role!r} is not one of {', '.join(ROLES)}")
    if not name or any(c in name for c in "/\\ *$#?@"):
        raise ConfigError(f"identity {name!r}: a plain name without / \\ * $ # ? @ or spaces")
    ca_cert, ca_key = _load_ca(out)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = _certificate(name, key, ca_cert.subject, ca_key, ca=False, hosts=hosts)
    _write_key(out / f"{name}.key", key)
    (out / f"{name}.pem").write_bytes(_pem(cert))
    roles = _roles(out)
    roles[name] = role
    (out / "roles.json").write_text(json.dumps(roles, indent=1, sort_keys=True))
    return out / f"{name}.pem"


def init(out: Path, hosts=("127.0.0.1", "localhost")) -> list[Path]:
    """The authority and every identity of the cell."""
    _, _, _, ec, _ = _crypto()
    out.mkdir(parents=True, exist_ok=True)
    if (out / "ca.key").exists():
        raise ConfigError(f"{out}: a certificate authority is already here; use 'poker-certs add' for more identities")
    key = ec.generate_private_key(ec.SECP256R1())
    _write_key(out / "ca.key", key)
    (out / "ca.pem").write_bytes(_pem(_certificate("poker-cell-ca", key, None, key, ca=True)))
    return [add_identity(out, name, role, hosts if name == "router" else ()) for name, role in IDENTITIES.items()]


# --- access control -------------------------------------------------------------------------------
READ_KEYS = ("{p}/*/state", "{p}/*/event/**", "{p}/camera/frame", "{p}/detector/annotated", "{p}/@alive/**")


def _rule(rule_id: str, flows: list[str], messages: list[str], keys) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": sorted(keys)}


def _reads(p: str) -> list[dict]:
    keys = [k.format(p=p) for k in READ_KEYS]
    return [_rule("read-ask", ["ingress"], ["query", "declare_subscriber", "liveliness_query",
                                            "declare_liveliness_subscriber"], keys),
            _rule("read-get", ["egress"], ["reply", "put", "delete", "liveliness_token"], keys)]


def _own(p: str, name: str, spaces=()) -> list[dict]:
    # ``**`` never matches the verbatim chunk ``@cmd``: the verbs are named on their own
    space = [f"{p}/{s}/{tail}" for s in (name, *spaces) for tail in ("**", "@cmd/*")]
    mine = space + [f"{p}/@alive/{s}" for s in (name, *spaces)]
    # a query reaches a service only where its key lies inside one of these, and ``*/state`` (every
    # service's state at once, as a reader asks it) lies inside no service's own space
    return [_rule(f"own-{name}", ["ingress"], ["declare_queryable", "put", "delete", "liveliness_token", "reply"], mine),
            _rule(f"own-asked-{name}", ["egress"], ["query"], space + [f"{p}/*/state"])]


def _calls(p: str, who: str, keys) -> list[dict]:
    keys = [f"{p}/{k}" for k in keys]
    return [_rule(f"call-{who}", ["ingress"], ["query"], keys), _rule(f"call-answer-{who}", ["egress"], ["reply"], keys)]


def _rules_of(name: str, role: str, p: str) -> list[dict]:
    if role == "router":
        return []
    rules = _reads(p)
    if role in ("service", "conductor", "view"):
        rules += _own(p, name, HOSTED.get(name, ()))
    if role in ("conductor", "operator"):
        rules += _calls(p, name, ("*/@cmd/*",))
    elif role == "view":
        rules += _calls(p, name, ("conductor/@cmd/*",))
    elif role == "service" and name in SERVICE_CALLS:
        rules += _calls(p, name, SERVICE_CALLS[name])
    return rules


def access_control(roles: dict[str, str], prefix: str) -> dict:
    """The router's ``access_control`` section: default deny, an allow-list per identity."""
    rules, subjects, policies = [], [], []
    for name, role in sorted(roles.items()):
        own = _rules_of(name, role, prefix)
        for rule in own:
            rule["id"] = f"{name}:{rule['id']}"
        rules += own
        subjects.append({"id": name, "cert_common_names": [name]})
        if own:
            policies.append({"id": name, "rules": [r["id"] for r in own], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def write_acl(out: Path, table: str = "t1") -> Path:
    roles = _roles(out)
    if not roles:
        raise ConfigError(f"{out}: no roles.json (run 'poker-certs init --out {out}' first)")
    path = out / "acl.json5"
    path.write_text(json.dumps(access_control(roles, f"poker/{table}"), indent=1))
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="poker-certs", description="identities and access control of the cell")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("init", help="a certificate authority and every identity of the cell")
    p.add_argument("--out", required=True)
    p.add_argument("--hosts", nargs="+", default=["127.0.0.1", "localhost"],
                   help="addresses and names the router is reached at (in its certificate)")
    p = sub.add_parser("add", help="one more identity")
    p.add_argument("name")
    p.add_argument("--role", required=True, choices=sorted(ROLES))
    p.add_argument("--out", required=True)
    p.add_argument("--hosts", nargs="*", default=[])
    p = sub.add_parser("acl", help="the router's access-control file from the roles")
    p.add_argument("--out", required=True)
    p.add_argument("--table", default="t1")
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        if args.cmd == "init":
            made = init(out, tuple(args.hosts))
            print(f"{out}: ca.pem and {len(made)} identities ({', '.join(p.stem for p in made)}); keys mode 0600")
        elif args.cmd == "add":
            print(f"wrote {add_identity(out, args.name, args.role, tuple(args.hosts))} ({args.role})")
        else:
            print(f"wrote {write_acl(out, args.table)}")
    except ConfigError as exc:
        print(f"poker-certs {args.cmd}: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
