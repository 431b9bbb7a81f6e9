"""Who a process is on the wire in the `secure` profile: its certificate, checked before zenoh sees it.

Every process holds `NAME.pem` and `NAME.key` from one certificate directory (`formation certs`), NAME
being a robot id, `world`, `recorder`, `router` or `launcher`, plus the directory's `ca.pem`. The router's
access rules (`access_control`) are keyed by the certificate's common name, so a certificate whose common
name is not the process's own name is refused here, with the file and the reason, as are expired or not
yet valid certificates, unreadable or truncated keys and a key that does not belong to the certificate:
zenoh itself reports all of these as "Unable to connect".
"""

from __future__ import annotations

import datetime
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.protocol.errors import ScenarioError
from formation.protocol.keys import FleetKeys

PROFILES = ("local", "hosts", "secure")
"""local: a router on loopback started by `formation run`; hosts: routers on reachable addresses, or
given with --connect; secure: hosts plus mutual TLS and the router's access rules."""
SERVICE_NAMES = ("world", "recorder", "router", "launcher")
"""The certificate names that are not robots."""
CA = "ca.pem"


@dataclass(frozen=True, slots=True)
class Identity:
    name: str
    ca: Path
    cert: Path
    key: Path

    def tls_entries(self) -> list[tuple[str, str]]:
        """The zenoh config entries of mutual TLS with this identity, listening and connecting."""
        import json

        entries = {
            "transport/link/protocols": ["tls"],
            "transport/link/tls/root_ca_certificate": str(self.ca),
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/verify_name_on_connect": True,
            "transport/link/tls/connect_certificate": str(self.cert),
            "transport/link/tls/connect_private_key": str(self.key),
            "transport/link/tls/listen_certificate": str(self.cert),
            "transport/link/tls/listen_private_key": str(self.key),
        }
        return [(k, json.dumps(v)) for k, v in entries.items()]


def load_identity(directory: str | Path, name: str, now: datetime.datetime | None = None) -> Identity:
    """The identity NAME of a certificate directory, after checking the files; ScenarioError if not usable."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    folder = Path(directory)
    identity = Identity(name, folder / CA, folder / f"{name}.pem", folder / f"{name}.key")
    for path in (identity.ca, identity.cert, identity.key):
        if not path.is_file():
            raise ScenarioError(str(path), "--certs", "no such file (write the directory with `formation certs`)")
    certs: dict[Path, Any] = {}
    for path in (identity.ca, identity.cert):
        try:
            certs[path] = x509.load_pem_x509_certificate(path.read_bytes())
        except ValueError as exc:
            raise ScenarioError(str(path), "certificate", f"not a PEM certificate: {exc}") from None
    cert = certs[identity.cert]
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if names != [name]:
        raise ScenarioError(str(identity.cert), "common name", f"is {names or 'missing'}, this process is {name!r}")
    moment = now or datetime.datetime.now(datetime.UTC)
    for path, c in certs.items():
        if moment > c.not_valid_after_utc:
            raise ScenarioError(str(path), "validity", f"expired on {c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC")
        if moment < c.not_valid_before_utc:
            raise ScenarioError(str(path), "validity", f"not valid before {c.not_valid_before_utc:%Y-%m-%d} UTC")
    try:
        key = serialization.load_pem_private_key(identity.key.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(str(identity.key), "private key", f"unreadable ({exc})") from None
    public = serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(serialization.Encoding.DER, public) != cert.public_key().public_bytes(
        serialization.Encoding.DER, public
    ):
        raise ScenarioError(str(identity.key), "private key", f"does not belong to {identity.cert.name}")
    try:
        cert.verify_directly_issued_by(certs[identity.ca])
    except Exception:  # cryptography raises ValueError, TypeError or InvalidSignature here
        raise ScenarioError(str(identity.cert), "issuer", f"not signed by {identity.ca}") from None
    return identity


def robots_of(directory: str | Path) -> list[str]:
    """The robot ids a certificate directory holds certificates for (every NAME.pem but the services')."""
    return sorted(p.stem for p in Path(directory).glob("*.pem") if p.name != CA and p.stem not in SERVICE_NAMES)


def _rule(rid: str, flow: str, messages: Iterable[str], keys: Iterable[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(keys)}


def access_control(fleet: str, robots: Iterable[str], routers: Iterable[str] = ("router",)) -> dict[str, Any]:
    """The router's rules: deny by default; each robot speaks only for itself, the world only for the world.

    Matching is by inclusion (a rule's key expression must include the message's), per direction as the
    router sees it: ingress is what a client sends, egress what it is sent.
    - robot ID: put on robot/ID/**, event/*/ID and left/ID; subscribe to world/ID/** only; its liveliness token
      alive/ID; answers queries on info/ID. It may learn which keys others subscribe to (no data), which a
      declared publisher needs in order to send at all.
    - world: put on world/** and event/**; subscribe to robot/**, to the recorder's progress and to the
      launcher's fault events (a lockstep world holds for them); presence of everyone.
    - recorder: subscribe to everything, put nothing but its presence and its progress.
    - launcher: reads the ground truth, puts its fault events (event/**), and its presence.
    """
    keys = FleetKeys(fleet)
    p = keys.prefix
    data, declare = ("put", "delete"), ("declare_subscriber",)
    presence = ("declare_liveliness_subscriber", "liveliness_query")
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []

    def grant(subject: str, names: list[str], granted: list[dict[str, Any]]) -> None:
        rules.extend(granted)
        subjects.append({"id": f"as_{subject}", "cert_common_names": names})
        policies.append({"id": f"for_{subject}", "rules": [r["id"] for r in granted], "subjects": [f"as_{subject}"]})

    def common(who: str) -> list[dict[str, Any]]:
        """What every process needs: to be told who subscribes, to be asked who it is, to see presence."""
        return [
            _rule(f"{who}_see_subscribers", "egress", declare, ["formation/**"]),
            _rule(f"{who}_queried", "egress", ["query"], [f"{p}/info/**"]),
            _rule(f"{who}_presence", "ingress", presence, [f"{p}/**"]),
            _rule(f"{who}_presence_seen", "egress", ["liveliness_token"], [f"{p}/**"]),
        ]

    for rid in robots:
        grant(
            f"robot_{rid}",
            [rid],
            [
                _rule(
                    f"{rid}_put",
                    "ingress",
                    data,
                    [keys.pose(rid).rsplit("/", 1)[0] + "/**", f"{p}/event/*/{rid}", keys.left(rid)],
                ),
                _rule(f"{rid}_subscribe", "ingress", declare, [f"{p}/world/{rid}/**"]),
                _rule(f"{rid}_receive", "egress", data, [f"{p}/world/{rid}/**"]),
                _rule(f"{rid}_token", "ingress", ["liveliness_token"], [keys.alive(rid)]),
                _rule(f"{rid}_info", "ingress", ["declare_queryable", "reply"], [keys.info(rid)]),
                *common(rid),
            ],
        )
    grant(
        "world",
        ["world"],
        [
            _rule("world_put", "ingress", data, [f"{p}/world/**", f"{p}/event/**"]),
            _rule("world_subscribe", "ingress", declare, [f"{p}/robot/**", keys.recorded, f"{p}/event/fault/**"]),
            _rule("world_receive", "egress", data, [f"{p}/robot/**", keys.recorded, f"{p}/event/fault/**"]),
            _rule("world_token", "ingress", ["liveliness_token"], [keys.service("world")]),
            _rule("world_info", "ingress", ["declare_queryable", "reply"], [keys.info("world")]),
            _rule("world_ask", "ingress", ["query"], [f"{p}/info/**"]),
            _rule("world_answers", "egress", ["reply"], [f"{p}/info/**"]),
            *common("world"),
        ],
    )
    grant(
        "recorder",
        ["recorder"],
        [
            _rule("recorder_subscribe", "ingress", declare, [f"{p}/**"]),
            _rule("recorder_receive", "egress", data, [f"{p}/**"]),
            _rule("recorder_put", "ingress", data, [keys.recorded]),
            _rule("recorder_token", "ingress", ["liveliness_token"], [keys.service("recorder")]),
            _rule("recorder_info", "ingress", ["declare_queryable", "reply"], [keys.info("recorder")]),
            *common("recorder"),
        ],
    )
    grant(
        "launcher",
        ["launcher"],
        [
            _rule("launcher_subscribe", "ingress", declare, [keys.truth]),
            _rule("launcher_receive", "egress", data, [keys.truth]),
            _rule("launcher_put", "ingress", data, [f"{p}/event/**"]),
            _rule("launcher_token", "ingress", ["liveliness_token"], [keys.service("launcher")]),
            *common("launcher"),
        ],
    )
    everything = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable"]
    everything += ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
    grant(
        "routers",
        list(routers),
        [_rule(f"routers_{flow}", flow, everything, ["**"]) for flow in ("ingress", "egress")],
    )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
