"""Security of the sensor links: the `transport:` section of configs/runtime.yaml as zenoh settings.

Zenoh does the cryptography and the enforcement (TLS and mutual TLS on `tls/` links, user and
password authentication, access control); this module checks the section and writes zenoh's
configuration for the two roles (docs/security.md):

- backend: listens with its server certificate, asks every sensor for a certificate signed by
  the deployment's CA (mutual TLS) and/or a user name and password from its users file, and,
  with access control on, lets sensor <id> (its certificate's common name or its user name)
  publish on `edgemap/sensors/<id>/...` only; nobody else may publish anything. The ROS 2
  consumers it names (`ros2_consumers`) may subscribe to the backend's ROS 2 output and
  receive it, and nothing else.
- sensor: connects with its client certificate and/or its user name and password.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from edgemap.config import ConfigError
from runtime.transport import KEY_ROOT

SECTION = "transport"
# The backend's ROS 2 topics (runtime.backend.ros2: TOPICS and STATIC_TOPIC), without the
# leading slash: the zenoh-bridge-ros2dds keys; rmw_zenoh's are `<domain id>/<topic>/...`.
ROS2_TOPICS = ("edgemap/tracks", "tf", "edgemap/markers", "edgemap/static_map")


@dataclass(frozen=True)
class LinkSecurity:
    tls: bool = False
    root_ca: str | None = None
    certificate: str | None = None
    private_key: str | None = None
    mutual: bool = True
    verify_name: bool = True
    user: str | None = None
    password_file: str | None = None
    users_file: str | None = None
    access_control: bool = False
    common_name: str = "edgemap-sensor-{id}"
    username: str = "sensor-{id}"
    interfaces: tuple = field(default_factory=tuple)
    ros2_consumers: tuple = field(default_factory=tuple)

    @classmethod
    def from_config(cls, section: dict | None, source: str = "runtime config") -> "LinkSecurity":
        """Check a `transport:` section; ConfigError naming `transport.<group>.<key>`."""
        section = section or {}
        tls, auth, acl = (_group(section, g, source) for g in ("tls", "auth", "access_control"))
        sec = cls(tls=_flag(tls, "tls", "enabled", False, source),
                  root_ca=_file(tls, "tls", "root_ca", source), certificate=_file(tls, "tls", "certificate", source),
                  private_key=_file(tls, "tls", "private_key", source), mutual=_flag(tls, "tls", "mutual", True, source),
                  verify_name=_flag(tls, "tls", "verify_name", True, source),
                  user=_text(auth, "auth", "user", source), password_file=_file(auth, "auth", "password_file", source),
                  users_file=_file(auth, "auth", "users_file", source),
                  access_control=_flag(acl, "access_control", "enabled", False, source),
                  common_name=_template(acl, "common_name", cls.common_name, source),
                  username=_template(acl, "username", cls.username, source),
                  interfaces=tuple(_names(acl, "interfaces", source)),
                  ros2_consumers=tuple(_names(acl, "ros2_consumers", source, "certificate common names or user names")))
        if sec.tls and not sec.root_ca:
            raise ConfigError(f"{source}: field '{SECTION}.tls.root_ca' is needed with tls.enabled: the CA "
                              "certificate (PEM) that signed the backend's and the sensors' certificates")
        if bool(sec.certificate) != bool(sec.private_key):
            raise ConfigError(f"{source}: fields '{SECTION}.tls.certificate' and '{SECTION}.tls.private_key' "
                              "go together: a certificate and its private key")
        if bool(sec.user) != bool(sec.password_file):
            raise ConfigError(f"{source}: fields '{SECTION}.auth.user' and '{SECTION}.auth.password_file' go together")
        return sec

    # ----- endpoints -----
    def check_endpoints(self, endpoints, what: str) -> None:
        """With TLS on every endpoint must be a `tls/` locator and without it none may be:
        a plain `tcp/` link next to the TLS one would let anyone in around it."""
        for e in endpoints:
            is_tls = str(e).startswith("tls/")
            if self.tls and not is_tls:
                raise ConfigError(f"{what} {e}: {SECTION}.tls.enabled is on, so the sensor links are TLS: "
                                  f"write it as tls/{str(e).split('/', 1)[-1]}")
            if is_tls and not self.tls:
                raise ConfigError(f"{what} {e}: a tls/ endpoint needs {SECTION}.tls (enabled, root_ca, "
                                  "certificate, private_key; docs/security.md)")

    def authenticates_sensors(self) -> bool:
        """Whether the backend knows who each sensor is and lets each publish only on its key:
        then a listen endpoint on every interface is safe to accept."""
        return self.access_control and ((self.tls and self.mutual) or bool(self.users_file))

    # ----- zenoh settings -----
    def backend_settings(self, sensors, ros2_domain_id: int = 0) -> dict:
        """zenoh configuration (path -> value) of the backend that listens for these sensors
        (and whose ROS 2 output, if any, uses this ROS_DOMAIN_ID)."""
        out = {}
        if self.tls:
            if not self.certificate:
                raise ConfigError(f"the backend needs {SECTION}.tls.certificate and private_key (its server "
                                  "certificate) with tls.enabled")
            out.update(self._tls_common())
            out["transport/link/tls/listen_certificate"] = self.certificate
            out["transport/link/tls/listen_private_key"] = self.private_key
            out["transport/link/tls/enable_mtls"] = self.mutual
        if self.users_file:
            out["transport/auth/usrpwd/dictionary_file"] = self.users_file
        if self.access_control:
            out["access_control"] = self.access_control_config(sensors, ros2_domain_id)
        return out

    def sensor_settings(self) -> dict:
        """zenoh configuration (path -> value) of a sensor that connects to the backend."""
        out = {}
        if self.tls:
            out.update(self._tls_common())
            if self.mutual and not self.certificate:
                raise ConfigError(f"mutual TLS: a sensor needs {SECTION}.tls.certificate and private_key (its "
                                  "client certificate, common name edgemap-sensor-<id> by default)")
            if self.certificate:
                out["transport/link/tls/connect_certificate"] = self.certificate
                out["transport/link/tls/connect_private_key"] = self.private_key
            # zenoh presents the client certificate only with enable_mtls on the connecting side too
            out["transport/link/tls/enable_mtls"] = self.mutual
            out["transport/link/tls/verify_name_on_connect"] = self.verify_name
        if self.user:
            out["transport/auth/usrpwd/user"] = self.user
            out["transport/auth/usrpwd/password"] = _read_password(self.password_file)
        return out

    def _tls_common(self) -> dict:
        # Only TLS links: a plain tcp link would bypass the certificates.
        return {"transport/link/protocols": ["tls"], "transport/link/tls/root_ca_certificate": self.root_ca}

    def access_control_config(self, sensors, ros2_domain_id: int = 0) -> dict:
        """zenoh's `access_control`: deny by default; sensor <id> may put on its own keys and
        is told of the backend's subscriptions; the ROS 2 consumers may subscribe to the ROS 2
        keys and get their samples and the backend's liveliness tokens; nothing else passes."""
        if not ((self.tls and self.mutual) or self.users_file):
            raise ConfigError(f"{SECTION}.access_control.enabled needs a way to tell the sensors apart: mutual TLS "
                              f"({SECTION}.tls.enabled with mutual) or user names ({SECTION}.auth.users_file)")
        rules = [dict(id="backend subscriptions", permission="allow", flows=["egress"],
                      messages=["declare_subscriber"], key_exprs=[f"{KEY_ROOT}/**"])]
        subjects, policies = [], []
        for sid in sorted(int(s) for s in sensors):
            rules.append(dict(id=f"sensor {sid} publishes", permission="allow", flows=["ingress"],
                              messages=["put"], key_exprs=[f"{KEY_ROOT}/{sid}/**"]))
            subject = dict(id=f"sensor {sid}")
            if self.tls and self.mutual:
                subject["cert_common_names"] = [self.common_name.format(id=sid)]
            if self.users_file:
                subject["usernames"] = [self.username.format(id=sid)]
            if self.interfaces:
                subject["interfaces"] = list(self.interfaces)
            subjects.append(subject)
            policies.append(dict(id=f"sensor {sid}", rules=[f"sensor {sid} publishes", "backend subscriptions"],
                                 subjects=[f"sensor {sid}"]))
        sensor_names = {n for s in subjects for n in s.get("cert_common_names", []) + s.get("usernames", [])}
        if sensor_names & set(self.ros2_consumers):
            raise ConfigError(f"{SECTION}.access_control.ros2_consumers: {sorted(sensor_names & set(self.ros2_consumers))} "
                              "also name a sensor; a consumer needs a certificate or user name of its own")
        if self.ros2_consumers:
            r, subject = self._ros2_consumer_rules(int(ros2_domain_id))
            rules += r
            subjects.append(subject)
            policies.append(dict(id="ros2 consumers", rules=[x["id"] for x in r], subjects=[subject["id"]]))
        return dict(enabled=True, default_permission="deny", rules=rules, subjects=subjects, policies=policies)

    def _ros2_consumer_rules(self, domain: int) -> tuple[list, dict]:
        """What a zenoh-bridge-ros2dds or an rmw_zenoh router needs to get the ROS 2 output: to
        declare its subscriptions (ingress) and be sent the samples (egress) on both key
        conventions, and (rmw_zenoh's graph) to ask for and be told of the backend's liveliness
        tokens. No put, no query, no token of its own: it cannot publish to the backend."""
        keys = [*ROS2_TOPICS, *(f"{domain}/{t}/**" for t in ROS2_TOPICS)]
        graph = [f"@ros2_lv/{domain}/**"]
        rules = [dict(id="ros2 consumers subscribe", permission="allow", flows=["ingress"],
                      messages=["declare_subscriber"], key_exprs=keys),
                 dict(id="ros2 output", permission="allow", flows=["egress"], messages=["put"], key_exprs=keys),
                 dict(id="ros2 graph asked", permission="allow", flows=["ingress"],
                      messages=["declare_liveliness_subscriber", "liveliness_query"], key_exprs=graph),
                 dict(id="ros2 graph told", permission="allow", flows=["egress"],
                      messages=["liveliness_token"], key_exprs=graph)]
        subject = dict(id="ros2 consumers")
        if self.tls and self.mutual:
            subject["cert_common_names"] = list(self.ros2_consumers)
        if self.users_file:
            subject["usernames"] = list(self.ros2_consumers)
        return rules, subject


def _group(section: dict, name: str, source: str) -> dict:
    g = section.get(name) or {}
    if not isinstance(g, dict):
        raise ConfigError(f"{source}: field '{SECTION}.{name}' must be a mapping")
    return g


def _flag(g: dict, group: str, key: str, default: bool, source: str) -> bool:
    v = g.get(key, default)
    if not isinstance(v, bool):
        raise ConfigError(f"{source}: field '{SECTION}.{group}.{key}' must be true or false, got {v!r}")
    return v


def _text(g: dict, group: str, key: str, source: str) -> str | None:
    v = g.get(key)
    if v is not None and (not isinstance(v, str) or not v):
        raise ConfigError(f"{source}: field '{SECTION}.{group}.{key}' must be a non-empty string or null, got {v!r}")
    return v


def _file(g: dict, group: str, key: str, source: str) -> str | None:
    v = _text(g, group, key, source)
    if v is not None and not Path(v).is_file():
        raise ConfigError(f"{source}: field '{SECTION}.{group}.{key}': {v} is not a file")
    return None if v is None else str(Path(v).resolve())


def _template(g: dict, key: str, default: str, source: str) -> str:
    v = g.get(key, default)
    if not isinstance(v, str) or "{id}" not in v:
        raise ConfigError(f"{source}: field '{SECTION}.access_control.{key}' must be a string with {{id}} "
                          f"(the sensor id), got {v!r}")
    return v


def _names(g: dict, key: str, source: str, what: str = "interface names") -> list:
    v = g.get(key) or []
    if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
        raise ConfigError(f"{source}: field '{SECTION}.access_control.{key}' must be a list of {what}")
    return v


def _read_password(path: str) -> str:
    text = Path(path).read_text().strip()
    if not text:
        raise ConfigError(f"{path}: the password file is empty ({SECTION}.auth.password_file)")
    return text
