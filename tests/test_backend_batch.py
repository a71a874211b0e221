"""The backend's batch paths give what the per-message, per-group definitions give: decoding
a run of object messages, the identity vote on grid parts, grouping, fusion and the tracker's
predictions. Each reference below is the definition written out directly with the same libraries (scipy's complete linkage and Rotation.mean)."""
import numpy as np
import pytest
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.transform import Rotation

from edgemap.geometry import make_T
from edgemap.messages import MessageError, ObjectMessage, decode_object_messages
from runtime.backend import fusion
from runtime.backend.tracking import Track, Tracker


def _messages(rng, n, sensor=3):
    q = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_quat()
    return [ObjectMessage(sensor, 7, 12.5, 1 + i % 2, int(rng.integers(1 << 32)), rng.normal(0, 2, 3), q[i],
                          float(rng.uniform(0.01, 0.1)), np.diag(rng.uniform(0.001, 0.01, 3)), 0.75, 40, i % 256)
            for i in range(n)]


def _corrupt(raw: bytes, kind: int, rng) -> bytes:
    b = bytearray(raw)
    if kind == 0:  # one flipped byte anywhere: the CRC catches it
        b[int(rng.integers(84))] ^= 1 + int(rng.integers(255))
        return bytes(b)
    msg = ObjectMessage.decode(raw)
    if kind == 1:
        msg.position = np.array([np.nan, 0, 0])
    elif kind == 2:
        msg.quaternion = np.array([0.0, 0.0, 0.0, 1.01])
    elif kind == 3:
        msg.sensor_id = 4  # valid on its own, but inside a frame of sensor 3
    elif kind == 4:
        msg.covariance = np.full((3, 3), np.inf)
    else:
        msg.assoc_distance = np.inf
    return msg.encode()


def test_a_run_of_messages_decodes_as_message_by_message():
    """Valid and corrupted messages mixed: the same valid ones in order with the same fields,
    the same count of bad ones, and the first bad one's own error."""
    rng = np.random.default_rng(0)
    for trial in range(30):
        raws = [m.encode() for m in _messages(rng, int(rng.integers(1, 40)))]
        for i in rng.choice(len(raws), min(len(raws), int(rng.integers(0, 4))), replace=False) if trial else []:
            raws[i] = _corrupt(raws[i], int(rng.integers(6)), rng)
        expect, errors = [], []
        for r in raws:
            try:
                m = ObjectMessage.decode(r)
                if m.sensor_id != 3:
                    raise MessageError(f"a message of sensor {m.sensor_id} inside a frame of sensor 3")
                expect.append(m)
            except MessageError as e:
                errors.append(str(e))
        rec, bad, first = decode_object_messages(b"".join(raws), 3)
        assert bad == len(errors) and len(rec) == len(expect)
        assert (str(first) if first else None) == (errors[0] if errors else None)
        for r, m in zip(rec, expect):
            assert (int(r["object_id"]), int(r["class_id"]), int(r["detection"])) == (m.object_id, m.class_id, m.detection)
            assert np.array_equal(r["position"].astype(float), m.position)
            assert np.array_equal(r["quaternion"].astype(float), m.quaternion)
    rec, bad, first = decode_object_messages(b"", 3)
    assert len(rec) == 0 and bad == 0 and first is None
    with pytest.raises(MessageError, match="multiple of 84"):
        decode_object_messages(b"\0" * 85)


def _vote_on_whole_class(obs, radius):
    """resolve_identities' definition: complete linkage over every view of a class."""
    keep = np.ones(len(obs), bool)
    for c in np.unique(obs.class_id):
        idx = np.flatnonzero(obs.class_id == c)
        if len(set(obs.object_id[idx].tolist())) < 2:
            continue
        labels = fcluster(linkage(obs.positions[idx], method="complete"), t=radius, criterion="distance")
        for lab in np.unique(labels):
            members = idx[labels == lab]
            score = {}
            for i in members:
                score[int(obs.object_id[i])] = score.get(int(obs.object_id[i]), 0.0) + float(obs.confidence[i])
            if len(score) > 1:
                winner = min(score, key=lambda k: (-score[k], k))
                keep[members] = obs.object_id[members] == winner
    return keep


def _views(rng, n_objects=12, views=6, spread=0.05, models=4):
    """Views of objects of two classes placed 0.2-1 m apart, naming one of a few models each."""
    centres = np.cumsum(rng.uniform(0.2, 1.0, (n_objects, 3)) * [1, 0.3, 0], axis=0)
    rows = []
    for k, c in enumerate(centres):
        for _ in range(views):
            rows.append((k % 2 + 1, int(rng.integers(models)) + 10 * (k % 2), c + rng.normal(0, spread, 3)))
    n = len(rows)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:, :3, 3] = [r[2] for r in rows]
    ids = lambda j: np.array([r[j] for r in rows], np.int64)  # noqa: E731
    return fusion.Observations(rng.integers(0, 8, n), ids(0), ids(1), T, rng.uniform(0, 0.1, n),
                               np.tile(np.eye(3) * 0.01, (n, 1, 1)), np.zeros(n, np.int64),
                               np.round(rng.uniform(0.2, 1.0, n), 1), None)


def test_the_identity_vote_on_grid_parts_equals_the_vote_over_each_whole_class():
    rng = np.random.default_rng(1)
    for trial in range(40):
        obs = _views(rng, spread=[0.02, 0.1, 0.3][trial % 3])
        for radius in (0.1, 0.3, 0.6):
            assert np.array_equal(fusion.identity_keep(obs, radius), _vote_on_whole_class(obs, radius))


def test_a_view_exactly_at_the_radius_is_in_the_neighbouring_part():
    pos = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.6, 0, 0], [5.0, 5, 5]])  # 0.3 m steps: one chain
    parts = fusion.neighbourhood_parts(pos, np.ones(4, np.int64), 0.3)
    assert parts[0] == parts[1] == parts[2] != parts[3]
    assert len(set(fusion.neighbourhood_parts(pos, np.array([1, 2, 1, 1]), 0.3)[:2])) == 2  # classes apart


def test_groups_are_complete_linkage_clusters_per_model_in_model_order():
    rng = np.random.default_rng(2)
    for trial in range(30):
        obs = _views(rng, n_objects=8, spread=[0.02, 0.2][trial % 2], models=2)
        expect = []
        for key in sorted(set(zip(obs.class_id.tolist(), obs.object_id.tolist()))):
            idx = np.flatnonzero((obs.class_id == key[0]) & (obs.object_id == key[1]))
            if len(idx) == 1:
                expect.append(idx)
                continue
            labels = fcluster(linkage(obs.positions[idx], method="complete"), t=0.5, criterion="distance")
            expect += [idx[labels == lab] for lab in np.unique(labels)]
        got = fusion.group_indices(obs, 0.5)
        assert len(got) == len(expect) and all(np.array_equal(a, b) for a, b in zip(got, expect))


def _fuse_one(obs, g, symmetries):
    """fuse_group's definition for one group: align, weights 1/d, weighted means."""
    d = np.maximum(obs.assoc_distance[g], fusion.MIN_DISTANCE_M)
    w = (1 / d) / (1 / d).sum()
    ref = obs.T_world_object[g[int(np.argmin(d))]]
    poses = [fusion.align_symmetric(obs.T_world_object[i], ref, symmetries) for i in g]
    rot = Rotation.from_matrix(np.array([T[:3, :3] for T in poses])).mean(weights=w)
    pos = np.einsum("i,ij->j", w, np.array([T[:3, 3] for T in poses]))
    return make_T(rot.as_matrix(), pos), np.einsum("i,ijk->jk", w, obs.covariance[g]), float(w @ d)


def test_batched_fusion_equals_fusing_each_group_on_its_own():
    rng = np.random.default_rng(3)
    yaw2 = [np.eye(4), make_T(Rotation.from_euler("z", 180, degrees=True).as_matrix(), [0.1, 0.0, 0.0])]
    for trial in range(10):
        obs = _views(rng, spread=0.05, models=3)
        obs.T_world_object[:, :3, :3] = (Rotation.from_euler("z", rng.uniform(0, 360, (len(obs), 1)), degrees=True)
                                         * Rotation.from_rotvec(rng.normal(0, 0.05, (len(obs), 3)))).as_matrix()
        obs.assoc_distance[::5] = 0.0005  # floored at 1 mm: ties for the reference view
        sym = {oid: yaw2 for oid in np.unique(obs.object_id).tolist() if oid % 2}
        groups = fusion.group_indices(obs, 0.5)
        if trial % 2:  # the quaternions world_observations passes along, or none
            obs.quaternion = Rotation.from_matrix(obs.T_world_object[:, :3, :3]).as_quat()
        for g, f in zip(groups, fusion.fuse_groups(obs, groups, sym)):
            assert f.sensors == obs.sensor_id[g].tolist() and f.object_id == obs.object_id[g[0]]
            if len(g) == 1:
                assert np.array_equal(f.T_world_object, obs.T_world_object[g[0]])
                continue
            T, cov, dist = _fuse_one(obs, g, sym.get(f.object_id, [np.eye(4)]))
            assert np.abs(f.T_world_object - T).max() < 1e-12 and np.abs(f.covariance - cov).max() < 1e-15
            assert abs(f.assoc_distance - dist) < 1e-15


def test_the_trackers_batch_predictions_are_each_tracks_own():
    rng = np.random.default_rng(4)
    tracker = Tracker(dict(velocity_window=3, max_speed=1.0))
    for k in range(30):
        h = [(float(t), *rng.normal(0, 2, 3)) for t in np.sort(rng.uniform(0, 5, int(rng.integers(1, 6))))]
        if k % 7 == 0:
            h = [h[0], h[0]]  # no time between the first and last position
        tracker.tracks.append(Track(k, 1, 1, make_T(np.eye(3), rng.normal(0, 1, 3)), np.eye(3), h[-1][0], 0.0, h))
    pred = tracker.predictions(6.0)
    assert np.allclose(pred, [t.predict(6.0, 3, 1.0) for t in tracker.tracks], rtol=0, atol=1e-12)


def test_views_move_to_the_world_as_each_message_does_on_its_own():
    """world_observations (one product per camera run, the covariance as a 6-vector) against
    to_world per message, with runs of different lengths and an unnormalised quaternion."""
    from edgemap.messages import object_records

    rng = np.random.default_rng(5)
    cams = [make_T(Rotation.random(random_state=i).as_matrix(), rng.normal(0, 3, 3)) for i in range(4)]
    msgs, camera = [], []
    for c in range(4):
        for m in _messages(rng, int(rng.integers(1, 9)), sensor=c):
            m.covariance = m.covariance + 0.002 * np.array([[0, 1, -1], [1, 0, 0.5], [-1, 0.5, 0]])
            m.quaternion = m.quaternion * 1.0004
            msgs.append(m)
            camera.append(c)
    rec = object_records(msgs)
    obs = fusion.world_observations(rec, np.array(cams), np.array(camera))
    for i, (m, c) in enumerate(zip(msgs, camera)):
        m.quaternion = m.quaternion.astype(np.float32).astype(float)  # what the 84 bytes carry
        m.position = m.position.astype(np.float32).astype(float)
        m.covariance = m.covariance.astype(np.float32).astype(float)
        o = fusion.to_world(m, cams[c])
        assert np.abs(obs.T_world_object[i] - o.T_world_object).max() < 1e-12
        assert np.abs(obs.covariance[i] - o.covariance).max() < 1e-15
        assert obs.sensor_id[i] == c and obs.assoc_distance[i] == np.float32(m.assoc_distance)
    groups = fusion.group_indices(obs, 100.0)  # one group per model; fused from the rows as from the matrices
    full = fusion.Observations(obs.sensor_id, obs.class_id, obs.object_id, obs.T_world_object.copy(),
                               obs.assoc_distance, obs.covariance.copy(), obs.detection, obs.confidence, None)
    for a, b in zip(fusion.fuse_groups(obs, groups, {}), fusion.fuse_groups(full, groups, {})):
        assert np.abs(a.T_world_object - b.T_world_object).max() < 1e-12
        assert np.abs(a.covariance - b.covariance).max() < 1e-15 and a.views == b.views


def test_symmetric_alignment_by_quaternions_picks_what_the_rotation_angles_pick():
    """align_symmetric_quat against align_symmetric (the angle of each candidate T S_k to
    the reference), with a symmetry axis off the mesh origin and a four-fold one."""
    from edgemap.geometry import rotation_about_axis

    rng = np.random.default_rng(6)
    sym = {7: [rotation_about_axis([0, 0, 1.0], np.pi * k, [0.1, -0.05, 0]) for k in range(2)],
           9: [rotation_about_axis([0, 0, 1.0], np.pi / 2 * k, [0, 0.2, 0]) for k in range(4)], 3: [np.eye(4)]}
    n = 200
    oid = rng.choice([7, 9, 3], n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("z", rng.uniform(0, 360, (n, 1)), degrees=True).as_matrix()
    T[:, :3, 3] = rng.normal(0, 1, (n, 3))
    T_ref = T.copy()
    T_ref[:, :3, :3] = (Rotation.from_matrix(T[:, :3, :3]) * Rotation.from_euler("z", rng.choice([0, 90, 180, 270], (n, 1))
                        + rng.normal(0, 10, (n, 1)), degrees=True)).as_matrix()
    q = lambda M: Rotation.from_matrix(M[:, :3, :3]).as_quat()  # noqa: E731
    pos, qa = fusion.align_symmetric_quat(T[:, :3, 3], q(T), q(T_ref), oid, sym)
    for i in range(n):
        expect = fusion.align_symmetric(T[i], T_ref[i], sym[int(oid[i])])
        assert np.abs(pos[i] - expect[:3, 3]).max() < 1e-12
        assert np.abs(Rotation.from_quat(qa[i]).as_matrix() - expect[:3, :3]).max() < 1e-12


def _consensus(sync, sensor, now):
    """The synchroniser's consensus written out: the median of the other running sensors'
    latest stamps (its own while alone) and the front (second-largest running, largest of all
    once none runs)."""
    running = {s: v for s, v in sync.latest_stamp.items() if not sync._stopped(s, now)}
    others = [v for s, v in running.items() if s != sensor]
    median = float(np.median(others)) if others else running.get(sensor)
    r = sorted(running.values())
    front = (r[-2] if len(r) > 1 else r[-1]) if r else max(sync.latest_stamp.values(), default=-np.inf)
    return median, front


def test_the_synchronisers_kept_consensus_is_the_median_and_front_of_its_definition():
    from runtime.backend.sync import SensorFrame, Synchronizer

    rng = np.random.default_rng(7)
    now = [0.0]
    sync = Synchronizer(range(9), max_lag_s=None, timeout_s=None, alive_s=2.0, clock=lambda: now[0])
    for k in range(400):
        s = int(rng.integers(9))
        now[0] += float(rng.choice([0.01, 0.5, 3.0], p=[0.8, 0.15, 0.05]))
        if rng.random() < 0.03:
            sync.end_stream(s)
        elif rng.random() < 0.03:
            sync.ended.discard(s)
        for probe in (s, int(rng.integers(9))):
            median, front = _consensus(sync, probe, now[0])
            assert sync._median_of_others(probe, sync._running(now[0])) == median
            assert sync.front(now[0]) == front
        sync.add(SensorFrame(s, k, k * 0.1 + float(rng.normal(0, 0.3)) + (100 if rng.random() < 0.02 else 0)))


def test_the_trackers_quaternion_update_is_the_slerp_of_its_definition():
    """Tracker.update (quaternions kept with the poses, symmetric alignment by quaternions)
    against each track's update written out with rotation matrices, over frame-sets where
    tables come labelled 180 degrees apart and chairs turn by small and large angles."""
    from runtime.backend.fusion import FusedObject
    from edgemap.geometry import rotation_about_axis

    rng = np.random.default_rng(8)
    yaw2 = [rotation_about_axis([0, 0, 1.0], np.pi * k, [0.05, 0, 0]) for k in range(2)]
    sym = {20 + i: yaw2 for i in range(0, 12, 2)}
    p = dict(rotation_gain=0.8, rotation_snap_deg=20.0, position_gain=0.7, n_min=1)
    tracker = Tracker(p, sym)
    yaw = rng.uniform(0, 360, 12)
    for k in range(6):
        yaw += rng.choice([2.0, 35.0], 12)
        objs = []
        for i in range(12):
            T = make_T(Rotation.from_euler("zx", [yaw[i] + 180 * (i % 2 == 0 and rng.random() < 0.5), rng.normal(0, 2)],
                                           degrees=True).as_matrix(), rng.normal(0, 0.05, 3) + [i, 0, 0])
            objs.append(FusedObject(1, 20 + i, T, np.eye(3) * 0.01, 0.05, [0, 1]))
        before = {t.object_id: (t.T_world_object.copy(), tracker.predictions(float(k))[n]) for n, t in enumerate(tracker.tracks)}
        tracker.update(float(k), objs)
        if k == 3:  # tracks restored from a state file carry no quaternions
            tracker.restore(tracker.state())
        for t in tracker.tracks:
            if t.object_id not in before:
                continue
            T_old, pred = before[t.object_id]
            T_obs = fusion.align_symmetric(objs[t.object_id - 20].T_world_object, T_old, sym.get(t.object_id, [np.eye(4)]))
            R_old = Rotation.from_matrix(T_old[:3, :3])
            delta = (R_old.inv() * Rotation.from_matrix(T_obs[:3, :3])).as_rotvec()
            gain = 0.8 if np.degrees(np.linalg.norm(delta)) <= 20.0 else 1.0
            assert np.abs(t.T_world_object[:3, :3] - (R_old * Rotation.from_rotvec(gain * delta)).as_matrix()).max() < 1e-12
            assert np.abs(t.T_world_object[:3, 3] - (pred + 0.7 * (T_obs[:3, 3] - pred))).max() < 1e-12


def test_the_principal_eigenvectors_are_eighs_up_to_sign():
    """Rotation means of views that agree (power iteration converges), of views 180 degrees
    apart (no gap: eigh decides) and a start orthogonal to the answer."""
    rng = np.random.default_rng(9)
    K, start = [], []
    for g in range(60):
        n = int(rng.integers(2, 40))
        base = Rotation.random(random_state=g)
        spread = [0.02, 0.3, 3.0][g % 3]
        q = (base * Rotation.from_rotvec(rng.normal(0, spread, (n, 3)))).as_quat()
        if g % 7 == 0:
            q[: n // 2] = (Rotation.from_quat(q[: n // 2]) * Rotation.from_euler("z", 180, degrees=True)).as_quat()
        w = rng.uniform(0.1, 1, n)
        K.append(np.einsum("n,ni,nj->ij", w / w.sum(), q, q) / n)
        start.append(q[0] if g % 5 else np.linalg.svd(K[-1])[0][:, -1])
    K, start = np.array(K), np.array(start)
    v = fusion.principal_eigenvectors(K, start)
    expect = np.linalg.eigh(K)[1][..., -1]
    assert np.abs(np.abs(np.einsum("gi,gi->g", v, expect)) - 1).max() < 1e-12
