"""Transport security on loopback with certificates the test makes (openssl): mutual TLS, user
and password, access control (each sensor publishes only on its own key), and the backend
refusing a packet whose header names another sensor than its key."""
import json
import subprocess
import sys
import textwrap
import time

import pytest

from backend_helpers import make_chair, ring_cameras
from edgemap.config import ConfigError
from runtime.backend.node import Backend
from runtime.launch import free_tcp_port, live_sensor_ids, load_deployment
from runtime.security import LinkSecurity
from runtime.transport import ALL_OBJECTS, FramePacket, ZenohTransport, objects_key, sensor_of_key
from security_helpers import make_deployment_certs

# A sensor process: opens its zenoh session with the given `transport:` section, waits (at most
# argv[3] s) until the backend's subscription matches, then publishes its packets in order on
# one link: (key sensor, header sensor, seq). Prints whether it ever matched.
SENSOR = textwrap.dedent("""
    import json, sys, time
    from runtime.security import LinkSecurity
    from runtime.transport import FramePacket, ZenohTransport, objects_key
    endpoint, section, wait_s, packets = sys.argv[1], json.loads(sys.argv[2]), float(sys.argv[3]), json.loads(sys.argv[4])
    sec = LinkSecurity.from_config(section)
    with ZenohTransport(connect=[endpoint], settings=sec.sensor_settings()) as t:
        matched = t.wait_for_subscribers(objects_key(packets[0][0]), wait_s)
        for key_sensor, header_sensor, seq in packets:
            t.publish(objects_key(key_sensor), FramePacket(header_sensor, seq, float(seq)).encode())
        time.sleep(0.5)  # let the last samples leave before the session closes
    print("matched" if matched else "never matched", flush=True)
""")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    return make_deployment_certs(tmp_path_factory.mktemp("certs"))


def sensor(endpoint, section, packets, wait_s=120.0):
    return subprocess.Popen([sys.executable, "-c", SENSOR, endpoint, json.dumps(section), str(wait_s),
                             json.dumps(packets)], stdout=subprocess.PIPE, text=True)


def tls_section(ca, cert=None, mutual=True, **auth):
    tls = dict(enabled=True, root_ca=ca, mutual=mutual)
    if cert:
        tls.update(certificate=cert[0], private_key=cert[1])
    return dict(tls=tls, auth=auth)


def collect(transport, until, deadline_s=180.0):
    """Samples as (key, header sensor, seq) until `until(samples)` holds (or the deadline)."""
    got, deadline = [], time.monotonic() + deadline_s
    while not until(got) and time.monotonic() < deadline:
        sample = transport.receive(0.2)
        if sample is not None:
            p = FramePacket.decode(sample[1])
            got.append((sample[0], p.sensor_id, p.seq, sample[1]))
    return got


def finish(procs):
    outs = {}
    for name, p in procs.items():
        outs[name] = p.communicate(timeout=600)[0].strip()
        assert p.returncode == 0, name
    return outs


def test_mutual_tls_and_access_control(certs, tmp_path):
    """The right certificate delivers on its own key; a rogue CA's certificate, no certificate
    and another sensor's key deliver nothing; a spoofed header on the right key is refused by
    the backend and counted."""
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    backend_sec = LinkSecurity.from_config({**tls_section(certs["ca"], certs["backend"]),
                                            "access_control": dict(enabled=True)})
    with ZenohTransport(listen=[endpoint], settings=backend_sec.backend_settings([0, 1])) as rx:
        rx.subscribe(ALL_OBJECTS)
        procs = {
            "rogue": sensor(endpoint, tls_section(certs["ca"], certs["rogue"]), [[1, 1, 900]], wait_s=10),
            "no certificate": sensor(endpoint, tls_section(certs["ca"], mutual=False), [[1, 1, 901]], wait_s=10),
            # sensor 0: first on sensor 1's key (access control drops it), then on its own
            "sensor 0": sensor(endpoint, tls_section(certs["ca"], certs[0]), [[1, 1, 902], [0, 0, 0], [0, 0, 1]]),
            # sensor 1: a packet claiming to be sensor 0 on its own key, then its real ones
            "sensor 1": sensor(endpoint, tls_section(certs["ca"], certs[1]), [[1, 0, 903], [1, 1, 0], [1, 1, 1]]),
        }
        got = collect(rx, lambda g: len(g) >= 5)
        outs = finish(procs)
        while (sample := rx.receive(0.5)) is not None:  # nothing else may trail
            got.append((sample[0], None, None, sample[1]))
    assert outs == {"rogue": "never matched", "no certificate": "never matched",
                    "sensor 0": "matched", "sensor 1": "matched"}
    assert sorted(g[:3] for g in got) == sorted([(objects_key(0), 0, 0), (objects_key(0), 0, 1),
                                                 (objects_key(1), 0, 903), (objects_key(1), 1, 0),
                                                 (objects_key(1), 1, 1)])
    b = Backend(dict(sync=dict(max_lag_s=None, timeout_s=None)), [make_chair(tmp_path / "chair")], ring_cameras(2))
    for key, _, _, payload in got:
        b.receive(key, payload)
    b.flush()
    assert b.counters.key_mismatch == 1 and b.counters.malformed_packets == 0
    assert b.sync.stats.emitted == 2 and b.sync.stats.incomplete == 0


def test_user_password_and_access_control(certs, tmp_path):
    """Over server-side TLS: a sensor with its user name and password delivers on its key; a
    wrong password delivers nothing; a known user on another sensor's key delivers nothing."""
    users = tmp_path / "users.txt"
    users.write_text("sensor-0:secret-0\nsensor-1:secret-1\n")
    for name, pw in (("pw0", "secret-0"), ("pw1", "secret-1"), ("wrong", "guessed")):
        (tmp_path / name).write_text(pw + "\n")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    backend_sec = LinkSecurity.from_config({**tls_section(certs["ca"], certs["backend"], mutual=False,
                                                          users_file=str(users)),
                                            "access_control": dict(enabled=True)})
    with ZenohTransport(listen=[endpoint], settings=backend_sec.backend_settings([0, 1])) as rx:
        rx.subscribe(ALL_OBJECTS)

        def as_user(user, pw):
            return tls_section(certs["ca"], mutual=False, user=user, password_file=str(tmp_path / pw))

        procs = {
            "wrong password": sensor(endpoint, as_user("sensor-0", "wrong"), [[0, 0, 900]], wait_s=10),
            "sensor 1": sensor(endpoint, as_user("sensor-1", "pw1"), [[0, 0, 901], [1, 1, 0]]),
            "sensor 0": sensor(endpoint, as_user("sensor-0", "pw0"), [[0, 0, 0], [0, 0, 1]]),
        }
        got = collect(rx, lambda g: len(g) >= 3)
        outs = finish(procs)
        while (sample := rx.receive(0.5)) is not None:
            got.append((sample[0], None, None, sample[1]))
    assert outs["wrong password"] == "never matched"
    assert sorted(g[:3] for g in got) == [(objects_key(0), 0, 0), (objects_key(0), 0, 1), (objects_key(1), 1, 0)]


def test_access_control_rules_name_each_sensor_and_its_key(certs):
    sec = LinkSecurity.from_config({**tls_section(certs["ca"], certs["backend"]),
                                    "access_control": dict(enabled=True, interfaces=["eth0"])})
    acl = sec.backend_settings([3, 1])["access_control"]
    assert acl["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["subjects"]] == [["edgemap-sensor-1"], ["edgemap-sensor-3"]]
    assert all(s["interfaces"] == ["eth0"] for s in acl["subjects"])
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["messages"] == ["put"]}
    assert puts == {"sensor 1 publishes": ["edgemap/sensors/1/**"], "sensor 3 publishes": ["edgemap/sensors/3/**"]}
    assert sec.authenticates_sensors()
    assert sensor_of_key("edgemap/sensors/12/objects") == 12
    assert [sensor_of_key(k) for k in ("edgemap/sensors/x/objects", "edgemap/sensors/01/objects", "a/b")] == [None] * 3


def test_security_config_errors_name_the_field(certs, tmp_path):
    with pytest.raises(ConfigError, match=r"transport\.tls\.root_ca"):
        LinkSecurity.from_config(dict(tls=dict(enabled=True)))
    with pytest.raises(ConfigError, match=r"transport\.tls\.certificate.*not a file"):
        LinkSecurity.from_config(dict(tls=dict(enabled=True, root_ca=certs["ca"], certificate=str(tmp_path / "no"))))
    with pytest.raises(ConfigError, match=r"transport\.tls\.mutual"):
        LinkSecurity.from_config(dict(tls=dict(mutual="yes")))
    with pytest.raises(ConfigError, match="access_control.enabled needs"):
        LinkSecurity.from_config(dict(access_control=dict(enabled=True))).backend_settings([0])
    sec = LinkSecurity.from_config(tls_section(certs["ca"], certs[0]))
    with pytest.raises(ConfigError, match="write it as tls/127.0.0.1:7447"):
        sec.check_endpoints(["tcp/127.0.0.1:7447"], "--connect")
    with pytest.raises(ConfigError, match="needs transport.tls"):
        LinkSecurity().check_endpoints(["tls/127.0.0.1:7447"], "--listen")


def test_backend_command_accepts_a_wildcard_listen_only_with_authenticated_sensors(certs, capsys):
    from runtime.cli import main

    base = ["backend", "--object", "x", "--cameras", "missing-calibration", "--out", "T.jsonl"]
    assert main(base + ["--listen", "tcp/0.0.0.0:7447"]) == 2
    assert "--allow-wildcard-listen" in capsys.readouterr().err
    tls = ["--tls-ca", certs["ca"], "--tls-cert", certs["backend"][0], "--tls-key", certs["backend"][1]]
    assert main(base + tls + ["--listen", "tcp/127.0.0.1:7447"]) == 2
    assert "write it as tls/127.0.0.1:7447" in capsys.readouterr().err
    acl = ["--set", "transport.access_control.enabled=true"]
    assert main(base + tls + acl + ["--listen", "tls/0.0.0.0:7447"]) == 2
    err = capsys.readouterr().err
    assert "missing-calibration" in err and "wildcard" not in err  # got past the listen check


def test_deployment_transport_paths_are_relative_to_the_file_and_live_sensors(tmp_path):
    (tmp_path / "site.yaml").write_text(textwrap.dedent("""
        calibration: calib.json
        objects: [chair]
        sensors:
          - {id: 0, source: realsense, calibration: cams/s0.yaml}
          - {id: 1, source: realsense, calibration: cams/s1.yaml, recording: s1.bag}
          - {id: 2, source: behave, path: rec, camera: 0}
        config:
          transport:
            tls: {enabled: true, root_ca: certs/ca.pem}
            auth: {users_file: certs/users.txt}
    """))
    dep = load_deployment(tmp_path / "site.yaml")
    assert live_sensor_ids(dep) == [0]  # a live camera: its stamps are checked against the backend's clock
    t = dep["config"]["transport"]
    assert t["tls"]["root_ca"] == str(tmp_path / "certs" / "ca.pem")
    assert t["auth"]["users_file"] == str(tmp_path / "certs" / "users.txt")


# A ROS 2 consumer process (what a zenoh-bridge-ros2dds or an rmw_zenoh router does on the
# backend's session): subscribes to /edgemap/tracks under both key conventions, prints
# "subscribed", tries to publish as sensor 0, then counts the samples until it has argv[3] of
# each (or, with 0, until a line on stdin), and prints what it got and the tokens it sees.
CONSUMER = textwrap.dedent("""
    import json, sys, threading, time
    from runtime.backend.ros2 import rmw_zenoh_key
    from edgemap import ros2_types as rt
    from runtime.security import LinkSecurity
    from runtime.transport import FramePacket, ZenohTransport, objects_key
    endpoint, section, want = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
    counts, lock, stop = {"ros2dds": 0, "rmw_zenoh": 0}, threading.Lock(), threading.Event()
    def on(sample):
        with lock:
            counts["rmw_zenoh" if str(sample.key_expr).startswith("0/") else "ros2dds"] += 1
    with ZenohTransport(connect=[endpoint], settings=LinkSecurity.from_config(section).sensor_settings()) as t:
        subs = [t.session.declare_subscriber(k, on)
                for k in ("edgemap/tracks", rmw_zenoh_key("/edgemap/tracks", rt.DETECTIONS))]
        print("subscribed", flush=True)
        put_matched = t.wait_for_subscribers(objects_key(0), 5.0)
        t.publish(objects_key(0), FramePacket(0, 77, 77.0).encode())
        if want == 0:
            threading.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not stop.is_set():
            with lock:
                if want and min(counts.values()) >= want:
                    break
            time.sleep(0.05)
        tokens = [str(r.ok.key_expr) for r in t.session.liveliness().get("@ros2_lv/0/**") if r.ok]
    print(json.dumps(dict(counts, put_matched=put_matched, tokens=len(tokens))), flush=True)
""")


def test_a_ros2_consumer_gets_the_tracks_and_a_sensor_does_not(certs, tmp_path):
    """Access control with `ros2_consumers: [ros2-consumer]`: the consumer's certificate
    receives /edgemap/tracks on both key conventions and the backend's liveliness tokens, and
    cannot publish as a sensor; sensor 0's certificate, subscribing the same way, gets nothing."""
    from pathlib import Path

    from backend_helpers import pose
    from runtime.backend import ros2
    from security_helpers import make_cert
    from test_backend import CFG, send

    consumer_cert = make_cert(Path(certs["ca"]).parent, "ros2-consumer", "ros2-consumer")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    backend_sec = LinkSecurity.from_config({**tls_section(certs["ca"], certs["backend"]),
                                            "access_control": dict(enabled=True, ros2_consumers=["ros2-consumer"])})
    chair, cams = make_chair(tmp_path / "chair"), ring_cameras(2)

    def consumer(cert, want):
        return subprocess.Popen([sys.executable, "-c", CONSUMER, endpoint, json.dumps(tls_section(certs["ca"], cert)),
                                 str(want)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    with ZenohTransport(listen=[endpoint], settings=backend_sec.backend_settings([0, 1])) as rx:
        rx.subscribe(ALL_OBJECTS)
        pub = ros2.ZenohRos2Publisher(rx.session)
        b = Backend(CFG, [chair], cams, outputs=[ros2.Ros2Outputs(pub)])
        procs = {"consumer": consumer(consumer_cert, 3), "sensor 0": consumer(certs[0], 0)}
        assert [p.stdout.readline().strip() for p in procs.values()] == ["subscribed"] * 2
        k, deadline = 0, time.monotonic() + 180
        while procs["consumer"].poll() is None and time.monotonic() < deadline:
            send(b, cams, k, [(chair, pose(0.5, 0, 0))])  # a frame-set: its tracks go out
            k += 1
            time.sleep(0.1)
        procs["sensor 0"].stdin.write("stop\n")
        procs["sensor 0"].stdin.flush()
        outs = {name: json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for name, p in procs.items()}
        b.close()
        received = []
        while (sample := rx.receive(0.5)) is not None:
            received.append(sample)
    assert outs["consumer"]["ros2dds"] >= 3 and outs["consumer"]["rmw_zenoh"] >= 3
    assert outs["consumer"]["tokens"] == 1 + len(ros2.TOPICS)  # the node and its publishers
    assert outs["sensor 0"] == dict(ros2dds=0, rmw_zenoh=0, put_matched=True, tokens=0)
    assert not outs["consumer"]["put_matched"]
    # Only sensor 0's own key took a sample: its test put; the consumer's was dropped.
    assert [(key, FramePacket.decode(p).seq) for key, p in received] == [(objects_key(0), 77)]


def test_ros2_consumer_rules_name_the_ros2_keys_only(certs):
    from runtime.backend import ros2
    from runtime.security import ROS2_TOPICS

    assert set(ROS2_TOPICS) == {ros2.ros2dds_key(t) for t in (*ros2.TOPICS, ros2.STATIC_TOPIC)}
    sec = LinkSecurity.from_config({**tls_section(certs["ca"], certs["backend"]),
                                    "access_control": dict(enabled=True, ros2_consumers=["ros2-consumer"])})
    acl = sec.backend_settings([0], ros2_domain_id=7)["access_control"]
    subject = next(s for s in acl["subjects"] if s["id"] == "ros2 consumers")
    assert subject == dict(id="ros2 consumers", cert_common_names=["ros2-consumer"])
    policy = next(p for p in acl["policies"] if p["id"] == "ros2 consumers")
    rules = {r["id"]: r for r in acl["rules"] if r["id"] in policy["rules"]}
    assert "put" not in {m for r in rules.values() if r["flows"] == ["ingress"] for m in r["messages"]}
    assert rules["ros2 output"]["key_exprs"] == [*ROS2_TOPICS, *(f"7/{t}/**" for t in ROS2_TOPICS)]
    assert rules["ros2 graph told"]["key_exprs"] == ["@ros2_lv/7/**"]
    with pytest.raises(ConfigError, match=r"transport\.access_control\.ros2_consumers"):
        LinkSecurity.from_config({"access_control": dict(ros2_consumers="ros2-consumer")})
    with pytest.raises(ConfigError, match="also name a sensor"):
        LinkSecurity.from_config({**tls_section(certs["ca"], certs["backend"]), "access_control": dict(
            enabled=True, ros2_consumers=["edgemap-sensor-0"])}).backend_settings([0])
    assert not any(s["id"] == "ros2 consumers" for s in LinkSecurity.from_config(
        {**tls_section(certs["ca"], certs["backend"]), "access_control": dict(enabled=True)})
        .backend_settings([0])["access_control"]["subjects"])
