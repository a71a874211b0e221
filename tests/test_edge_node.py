"""The edge node end to end: messages, empty frames, a rendered scene and the BEHAVE fixture."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge_helpers import draw_keypoint_blobs, make_chair_folder, scene_frame, write_keypoint_onnx, write_turn_onnx
from edgemap import geometry
from edgemap.config import ConfigError, load_config
from runtime.edge.node import SEGMENT_MODE_MAX_CONFIDENCE, EdgeConfig, EdgeNode
from edgemap.messages import MessageError, ObjectMessage, SegmentMessage, object_id
from edgemap.objects import load_object
from runtime.edge.segmentation import GroundTruthDetector
from runtime.sources import BehaveSource, gt_keypoints_2d
from sample_paths import BEHAVE_SAMPLE as FIXTURE, BEHAVE_SEQ as SEQ

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cfg():
    return load_config(REPO / "configs" / "runtime.yaml")


@pytest.fixture(scope="module")
def chair(tmp_path_factory):
    return make_chair_folder(tmp_path_factory.mktemp("obj") / "boxchair")


def test_message_round_trip_and_malformed():
    m = ObjectMessage(3, 70000, 12.5, 1, object_id("chairwood"), np.array([0.5, -0.2, 3.1]),
                      Rotation.from_euler("z", 30, degrees=True).as_quat(), 0.04,
                      np.diag([0.01, 0.02, 0.03]), 0.875, 1234, 2)
    data = m.encode()
    assert len(data) == 84
    back = ObjectMessage.decode(data)
    assert back.seq == 70000 & 0xFFFF and back.object_id == object_id("chairwood") and back.num_points == 1234
    assert np.allclose(back.position, m.position, atol=1e-6) and np.allclose(back.covariance, m.covariance)
    assert back.confidence == pytest.approx(0.875, abs=1e-3)
    with pytest.raises(MessageError, match="length 83"):
        ObjectMessage.decode(data[:-1])
    with pytest.raises(MessageError, match="'magic'"):
        ObjectMessage.decode(b"\x00" + data[1:])
    flipped = bytearray(data)
    flipped[25] ^= 0xFF
    with pytest.raises(MessageError, match="'crc'"):
        ObjectMessage.decode(bytes(flipped))
    pts = np.random.default_rng(0).normal([0, 0, 3], 0.2, (50, 3))
    seg = SegmentMessage.decode(SegmentMessage(3, 1, 12.5, 2, pts).encode())
    assert np.abs(seg.points - pts).max() <= 0.0006


def test_config_section_and_errors(cfg):
    c = EdgeConfig.from_dict(cfg)
    assert c.tau_dist == cfg["edge"]["tau_dist"]
    with pytest.raises(ConfigError, match="unknown keys"):
        EdgeConfig.from_dict({"edge": {"tau": 1}})
    with pytest.raises(ConfigError, match="edge.icp_iterations"):
        EdgeConfig.from_dict({"edge": {"icp_iterations": "many"}})
    with pytest.raises(ConfigError, match=r"edge\.segment_screen_points' must be >= 10"):
        EdgeConfig.from_dict({"edge": {"segment_screen_points": 0}})
    with pytest.raises(ConfigError, match=r"edge\.model_candidates' must be >= 1"):
        EdgeConfig.from_dict({"edge": {"model_candidates": 0}})


def test_missing_depth_and_no_objects(cfg, chair):
    frame, _ = scene_frame([(chair, np.eye(4))], w=120, h=90)
    node = EdgeNode(cfg, [chair], None, GroundTruthDetector({chair.name: chair.cls}))
    node_gt = dataclasses.replace(frame, gt_objects=[])
    assert node.process(dataclasses.replace(node_gt, depth_m=np.zeros_like(frame.depth_m))) == []
    assert node.process(dataclasses.replace(node_gt, instance_mask=None)) == []  # no masks: no objects
    empty = dataclasses.replace(node_gt, instance_mask=np.zeros_like(frame.instance_mask))
    assert node.process(empty) == []
    assert node.encode([]) == []


def _scene(chair):
    poses = [geometry.make_T(Rotation.from_euler("z", 25, degrees=True).as_matrix(), [0.0, -0.45, 0]),
             geometry.make_T(Rotation.from_euler("z", -70, degrees=True).as_matrix(), [0.2, 0.45, 0])]
    frame, ids = scene_frame([(chair, T) for T in poses], w=240, h=180, eye=(2.0, 0.2, 1.4), target=(0, 0, 0.4))
    from runtime.sources import GtObject
    frame.gt_objects = [GtObject(chair.name, "chair", T, i + 1,
                                 gt_keypoints_2d(chair, frame.T_cam_world @ T, frame.K, frame.dist, frame.size))
                        for i, T in enumerate(poses)]
    return frame, poses


@pytest.mark.parametrize("mode", ["gt_keypoints", "segment"])
def test_rendered_two_chairs(cfg, chair, mode):
    frame, poses = _scene(chair)
    if mode == "segment":
        for g in frame.gt_objects:
            g.keypoints_2d = None
    node = EdgeNode(cfg, [chair], None, GroundTruthDetector({chair.name: chair.cls}))
    dets = node.process(frame)
    assert len(dets) == 2
    for d, T_gt in zip(dets, poses):
        assert d.debug["mode"] == mode
        T_world = frame.T_world_cam @ d.T_cam_object
        dt, dr = geometry.symmetric_pose_error(T_world, T_gt, chair.symmetry_transforms(), chair.mesh.centroid)
        print(f"{mode}: detection {d.debug['detection']}: {dt * 100:.1f} cm {dr:.1f} deg")
        assert dt < 0.03 and dr < 3.0
        assert d.message.class_id == 1 and d.message.object_id == object_id(chair.name)
        assert d.message.assoc_distance < cfg["edge"]["tau_dist"]
        if mode == "segment":
            assert d.message.confidence <= SEGMENT_MODE_MAX_CONFIDENCE
    encoded = node.encode(dets)
    for (obj, seg), d in zip(encoded, dets):
        m = ObjectMessage.decode(obj)
        assert np.allclose(m.position, d.T_cam_object[:3, 3], atol=1e-5)
        R = Rotation.from_quat(m.quaternion).as_matrix()
        assert geometry.rotation_angle_deg(R, d.T_cam_object[:3, :3]) < 0.01
        assert len(SegmentMessage.decode(seg).points) > 10


def _blob_scene(chair, onnx_path: Path):
    """The two-chair scene on black with the chairs' keypoints painted as coloured blobs, and
    the tiny ONNX network that finds them written to `onnx_path`."""
    colours = write_keypoint_onnx(onnx_path, w=128, h=128)
    frame, poses = _scene(chair)
    frame.color = np.full_like(frame.color, 0)
    for g in frame.gt_objects:
        frame.color = draw_keypoint_blobs(frame.color, g.keypoints_2d[:, :2], colours)
        g.keypoints_2d = None
    return frame, poses


def test_keypoints_of_one_batch_equal_one_call_per_crop(chair, tmp_path):
    """The node crops every box of a class (and, with the flip test, their mirrored copies)
    into one ONNX Runtime call: the keypoints and confidences are those of one call per crop."""
    from runtime.edge.keypoints import KeypointModel

    frame, _ = _blob_scene(chair, tmp_path / "chair.onnx")
    card = json.loads((tmp_path / "chair.json").read_text())
    card["output"]["flip_pairs"] = [[0, 1], [3, 4]]
    (tmp_path / "chair.json").write_text(json.dumps(card))
    model = KeypointModel(tmp_path / "chair.onnx", threads=1)
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(0, 400, (5, 2)), rng.uniform(40, 200, (5, 2))])
    calls = []
    run = model.session.run
    model.session.run = lambda out, feed: calls.append(len(next(iter(feed.values())))) or run(out, feed)
    for flip in (False, True):
        calls.clear()
        uv, conf = model.predict(frame.color, boxes, flip_test=flip, turns=np.array([0, 1, 0, 3, 2]))
        assert calls == [len(boxes) * (2 if flip else 1)]
        for i, (box, turn) in enumerate(zip(boxes, [0, 1, 0, 3, 2])):
            one_uv, one_conf = model.predict(frame.color, box[None], flip_test=flip, turns=np.array([turn]))
            np.testing.assert_allclose(one_uv[0], uv[i], atol=1e-9)
            np.testing.assert_allclose(one_conf[0], conf[i], atol=1e-9)


def test_rendered_chair_with_onnx_keypoint_model(cfg, chair, tmp_path):
    """Keypoint mode through real ONNX Runtime inference: a tiny network that finds coloured
    blobs, painted at the chair's projected keypoints."""
    frame, poses = _blob_scene(chair, tmp_path / "chair.onnx")
    node = EdgeNode(cfg, [chair], {"chair": tmp_path / "chair.onnx"}, GroundTruthDetector({chair.name: chair.cls}))
    dets = node.process(frame)
    assert len(dets) == 2
    for d, T_gt in zip(dets, poses):
        assert d.debug["mode"] == "keypoints" and 0 < d.message.confidence <= 1
        dt, dr = geometry.symmetric_pose_error(frame.T_world_cam @ d.T_cam_object, T_gt, [np.eye(4)],
                                               chair.mesh.centroid)
        print(f"keypoints: pnp {d.debug['pnp_reprojection_px']:.2f} px, final {dt * 100:.1f} cm {dr:.1f} deg")
        assert dt < 0.03 and dr < 3.0


def test_turn_model_turns_the_crop_and_frees_the_pose_from_the_floor(cfg, chair, tmp_path):
    """A box the turn model finds lying is cropped turned (keypoints still land on the chair),
    and its pose is neither made upright nor held to the floor in ICP. The zoo's turn model
    beside a keypoint model file is found by itself, unless edge.turn_models is off."""
    frame, poses = _blob_scene(chair, tmp_path / "chair.onnx")
    detector = GroundTruthDetector({chair.name: chair.cls})
    write_turn_onnx(tmp_path / "turn_chair_fp32.onnx", turn=1)
    node = EdgeNode({**cfg["edge"], "turn_models": True}, [chair], {"chair": tmp_path / "chair.onnx"}, detector)
    assert set(node.turn_models) == {"chair"}
    off = EdgeNode({**cfg["edge"], "turn_models": False}, [chair], {"chair": tmp_path / "chair.onnx"}, detector)
    assert off.turn_models == {}
    default = EdgeNode(cfg, [chair], {"chair": tmp_path / "chair.onnx"}, detector)  # runtime.yaml: on
    assert set(default.turn_models) == {"chair"}
    dets = node.process(frame)
    assert len(dets) == 2
    for d, T_gt in zip(dets, poses):
        assert d.debug["mode"] == "keypoints" and d.debug["turn"] == 1
        np.testing.assert_allclose(d.debug["upright_pose"], d.debug["pnp_pose"])  # not made upright
        dt, dr = geometry.symmetric_pose_error(frame.T_world_cam @ d.T_cam_object, T_gt, [np.eye(4)],
                                               chair.mesh.centroid)
        print(f"turned crop: pnp {d.debug['pnp_reprojection_px']:.2f} px, final {dt * 100:.1f} cm {dr:.1f} deg")
        assert dt < 0.05 and dr < 5.0
    write_turn_onnx(tmp_path / "standing.onnx", turn=0)
    standing = EdgeNode(cfg["edge"], [chair], {"chair": tmp_path / "chair.onnx"}, detector,
                        turn_models={"chair": tmp_path / "standing.onnx"})
    assert [d.debug["turn"] for d in standing.process(frame)] == [0, 0]


def _fixture_errors(mode: str, cameras=(0, 1, 2, 3), frames=None):
    model = load_object(FIXTURE / "object" / "samplechair")
    gt = {f["frame"]: np.array(f["T_world_object"]).reshape(4, 4)
          for f in json.loads((FIXTURE / "ground_truth.json").read_text())["frames"]}
    cfg = load_config(REPO / "configs" / "runtime.yaml")
    rows = []
    for cam in cameras:
        node = EdgeNode(cfg, [model], None, GroundTruthDetector({model.name: model.cls}))
        for i, frame in enumerate(BehaveSource(SEQ, cam, [model])):
            if frames is not None and i not in frames:
                continue
            if mode == "segment":
                for g in frame.gt_objects:
                    g.keypoints_2d = None
            dets = node.process(frame)
            if not dets:
                rows.append((cam, frame.name, None, None))
                continue
            assert len(dets) == 1 and dets[0].debug["mode"] == mode
            T_world = frame.T_world_cam @ dets[0].T_cam_object
            dt, dr = geometry.symmetric_pose_error(T_world, gt[frame.name], model.symmetry_transforms(),
                                                   model.mesh.centroid)
            rows.append((cam, frame.name, dt, dr))
    for cam, name, dt, dr in rows:
        print(f"fixture {mode} k{cam} {name}: " + ("no detection" if dt is None else f"{dt * 100:.1f} cm {dr:.1f} deg"))
    return rows


def test_fixture_gt_keypoints_mode():
    rows = _fixture_errors("gt_keypoints")
    found = [(dt, dr) for _, _, dt, dr in rows if dt is not None]
    assert len(found) >= 9  # heavily occluded views fail eq. 2 and are dropped
    assert max(dt for dt, _ in found) < 0.03 and max(dr for _, dr in found) < 2.0


def test_fixture_segment_mode():
    rows = _fixture_errors("segment", frames={1})  # t0002.000 on every camera (about 1 s a frame)
    found = [(dt, dr) for _, _, dt, dr in rows if dt is not None]
    assert len(found) == 4
    assert np.median([dt for dt, _ in found]) < 0.03 and np.median([dr for _, dr in found]) < 3.0


@pytest.mark.parametrize("mode", ["gt_keypoints", "segment"])
def test_icp_fitness_gate_drops_poses_that_explain_too_little(cfg, chair, mode):
    """edge.icp_min_fitness: a pose whose ICP fitness is below it is dropped; the gate's fitness
    is the one the detection's debug reports."""
    frame, _ = _scene(chair)
    if mode == "segment":
        for g in frame.gt_objects:
            g.keypoints_2d = None

    def run(gate):
        c = {**cfg, "edge": {**cfg["edge"], "icp_min_fitness": gate}}
        return EdgeNode(c, [chair], None, GroundTruthDetector({chair.name: chair.cls})).process(frame)

    fitness = sorted(d.debug["icp_fitness"] for d in run(0.0))
    assert len(fitness) == 2 and 0 < fitness[0] <= 1
    kept = run(fitness[0] - 1e-6)
    assert len(kept) == 2 and sorted(d.debug["icp_fitness"] for d in kept) == pytest.approx(fitness)
    assert len(run((fitness[0] + fitness[1]) / 2)) == (1 if fitness[1] > fitness[0] else 0)
    assert run(fitness[1] + 1e-6) == []


def _block_chair(folder: Path):
    """A decoy with the box chair's keypoints and a solid block under the seat: PnP fits its
    keypoints exactly as well as the box chair's, the depth does not."""
    import trimesh

    from edge_helpers import BACK_TOP, SEAT_H, chair_keypoints

    folder.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.util.concatenate([
        trimesh.creation.box([0.45, 0.45, SEAT_H], geometry.make_T(np.eye(3), [0, 0, SEAT_H / 2])),
        trimesh.creation.box([0.04, 0.45, BACK_TOP - SEAT_H], geometry.make_T(np.eye(3), [-0.205, 0, (BACK_TOP + SEAT_H) / 2]))])
    mesh.export(folder / "mesh.ply")
    (folder / "object.json").write_text(json.dumps({
        "name": "blockchair", "class": "chair", "mesh": "mesh.ply", "up": [0, 0, 1.0],
        "keypoints": chair_keypoints().tolist(), "symmetry": "none", "source": "tests/test_edge_node.py"}))
    return load_object(folder)


def test_model_candidates_pick_the_model_the_depth_fits(cfg, chair, tmp_path):
    """edge.model_candidates: with two models whose keypoints PnP fits equally (the decoy
    first, so PnP's tie-break names it), ICP of both and the view cost choose the model that
    was rendered; with 1, PnP's choice stands."""
    decoy = _block_chair(tmp_path / "blockchair")
    frame, poses = _scene(chair)

    class Unnamed(GroundTruthDetector):
        """Online-like: detections carry a class, not an object name."""

        def detect(self, f):
            return [dataclasses.replace(d, object_name=None) for d in super().detect(f)]

    def run(n):
        c = {**cfg, "edge": {**cfg["edge"], "model_candidates": n}}
        return EdgeNode(c, [decoy, chair], None, Unnamed({chair.name: chair.cls})).process(frame)

    assert [d.model.name for d in run(1)] == ["blockchair", "blockchair"]
    dets = run(2)
    assert [d.model.name for d in dets] == [chair.name, chair.name]
    for d, T_gt in zip(dets, poses):
        dt, dr = geometry.symmetric_pose_error(frame.T_world_cam @ d.T_cam_object, T_gt, chair.symmetry_transforms(),
                                               chair.mesh.centroid)
        assert dt < 0.03 and dr < 3.0
        assert d.message.object_id == object_id(chair.name)


def test_unassociated_segments_fall_back_to_segment_mode(cfg, chair):
    """edge.segment_fallback_unassociated: keypoints shifted 50 px put both PnP skeletons too far
    from their segments for eq. 2; the paper drops them, the fallback poses each segment alone
    with the model PnP named, as accurately as segment mode does."""
    frame, poses = _scene(chair)
    for g in frame.gt_objects:
        g.keypoints_2d = np.asarray(g.keypoints_2d, float) + [50.0, 0.0, 0.0]

    def run(on):
        c = {**cfg, "edge": {**cfg["edge"], "segment_fallback_unassociated": on}}
        return EdgeNode(c, [chair], None, GroundTruthDetector({chair.name: chair.cls})).process(frame)

    assert run(False) == []
    dets = run(True)
    assert len(dets) == 2
    for d, T_gt in zip(dets, poses):
        assert d.debug["mode"] == "segment" and d.message.object_id == object_id(chair.name)
        assert d.message.confidence <= SEGMENT_MODE_MAX_CONFIDENCE
        dt, dr = geometry.symmetric_pose_error(frame.T_world_cam @ d.T_cam_object, T_gt, chair.symmetry_transforms(),
                                               chair.mesh.centroid)
        assert dt < 0.03 and dr < 3.0


def test_segment_mode_screening_finds_the_exhaustive_pose(cfg, chair):
    """edge.segment_screen_iterations: short ICPs on a subset rank segment mode's starts and
    only the best is refined; on the test scene it ends where full ICP of every start does."""
    frame, poses = _scene(chair)
    for g in frame.gt_objects:
        g.keypoints_2d = None

    def run(n):
        c = {**cfg, "edge": {**cfg["edge"], "segment_screen_iterations": n}}
        return EdgeNode(c, [chair], None, GroundTruthDetector({chair.name: chair.cls})).process(frame)

    full, screened = run(0), run(6)
    assert len(full) == len(screened) == 2
    for a, b, T_gt in zip(full, screened, poses):
        assert np.linalg.norm(a.T_cam_object[:3, 3] - b.T_cam_object[:3, 3]) < 0.01
        assert geometry.rotation_angle_deg(a.T_cam_object[:3, :3], b.T_cam_object[:3, :3]) < 1.0
        dt, dr = geometry.symmetric_pose_error(frame.T_world_cam @ b.T_cam_object, T_gt, chair.symmetry_transforms(),
                                               chair.mesh.centroid)
        assert dt < 0.03 and dr < 3.0


def test_segment_fallback_only_where_the_class_has_few_models(cfg, chair, tmp_path):
    """edge.segment_fallback_max_models: unnamed detections of a class with two models get no
    fallback pose at 1 (a segment cannot tell the models apart), and get them at 0 (any)."""
    decoy = _block_chair(tmp_path / "blockchair")
    frame, _ = _scene(chair)
    for g in frame.gt_objects:
        g.keypoints_2d = np.asarray(g.keypoints_2d, float) + [50.0, 0.0, 0.0]

    class Unnamed(GroundTruthDetector):
        def detect(self, f):
            return [dataclasses.replace(d, object_name=None) for d in super().detect(f)]

    def run(limit):
        c = {**cfg, "edge": {**cfg["edge"], "segment_fallback_unassociated": True,
                             "segment_fallback_max_models": limit}}
        return EdgeNode(c, [decoy, chair], None, Unnamed({chair.name: chair.cls})).process(frame)

    assert run(1) == []
    dets = run(0)
    assert len(dets) == 2 and all(d.debug["mode"] == "segment" for d in dets)


def _seated_scene(chair, onnx_path: Path):
    """The box chair with a seated person's thighs and torso (boxes) over its seat, seen from
    above the front: the seat's four keypoints are hidden, only the backrest's two are painted
    (as blobs for the tiny keypoint network), so PnP has too few keypoints; the person's
    pixels are the frame's person mask, as a recording's person mask gives them."""
    import trimesh

    from edge_helpers import SEAT_H, intrinsics, look_at, posed, render

    colours = write_keypoint_onnx(onnx_path, w=128, h=128)
    T = geometry.make_T(Rotation.from_euler("z", 25, degrees=True).as_matrix(), [0.0, -0.2, 0])
    person = trimesh.util.concatenate([
        trimesh.creation.box([0.50, 0.50, 0.16], geometry.make_T(np.eye(3), [0.05, 0, SEAT_H + 0.08])),  # thighs
        trimesh.creation.box([0.22, 0.40, 0.55], geometry.make_T(np.eye(3), [-0.10, 0, SEAT_H + 0.43]))])  # torso
    person.apply_transform(T)
    w, h = 240, 180
    K, T_wc = intrinsics(w, h), look_at((2.0, 0.2, 1.4), (0, 0, 0.4))
    depth, ids = render([posed(chair, T), person], K, T_wc, w, h)
    uv = gt_keypoints_2d(chair, geometry.invert_T(T_wc) @ T, K, np.zeros(5), (w, h))[:, :2]
    px = np.clip(np.round(uv).astype(int), 0, [w - 1, h - 1])
    seen = ids[px[:, 1], px[:, 0]] == 0  # the keypoint's pixel shows the chair, not the person
    color = draw_keypoint_blobs(np.zeros((h, w, 3), np.uint8), uv[seen], colours[seen])
    from runtime.sources import Frame, GtObject

    frame = Frame(0, 1.0, color, depth, K, np.zeros(5), T_wc, 0, "t0001.000",
                  instance_mask=(ids == 0).astype(np.uint16), person_mask=ids == 1,
                  floor_world=np.array([0, 0, 1.0, 0.0]), gt_objects=[GtObject(chair.name, "chair", T, 1, None)])
    return frame, T, int(seen.sum())


def test_a_chair_under_a_seated_person_is_posed_from_its_segment(cfg, chair, tmp_path):
    """A seated person hides the seat's keypoints: fewer than four reach pnp_min_confidence, so
    the keypoint path has no PnP pose and (the paper, or segment_fallback_unassociated off)
    drops the chair. With the fallback on, the segment (legs and backrest around the person)
    is posed alone, as accurately as segment mode does; the node's stage counts show where.
    The fallback needs the person beside the mask and a detector sure of the class: without a
    person mask, or with a score under segment_fallback_unposed_min_score, nothing is posed."""
    frame, T_gt, seen = _seated_scene(chair, tmp_path / "chair.onnx")
    assert seen < 4

    def node(on):
        c = {**cfg, "edge": {**cfg["edge"], "segment_fallback_unassociated": on}}
        return EdgeNode(c, [chair], {"chair": tmp_path / "chair.onnx"}, GroundTruthDetector({chair.name: chair.cls}))

    off = node(False)
    assert off.process(frame) == []
    # Without a pose or the fallback the detection is decided at its keypoints: no segment.
    assert off.stats.keypoints == 1 and off.stats.pnp == 0 and off.stats.segmented == 0 and off.stats.sent == 0
    on = node(True)
    dets = on.process(frame)
    assert on.stats.segmented == 1
    assert len(dets) == 1 and dets[0].debug["mode"] == "segment"
    assert dets[0].message.confidence <= SEGMENT_MODE_MAX_CONFIDENCE
    dt, dr = geometry.symmetric_pose_error(frame.T_world_cam @ dets[0].T_cam_object, T_gt, [np.eye(4)],
                                           chair.mesh.centroid)
    print(f"seated: {dt * 100:.1f} cm {dr:.1f} deg, {len(dets[0].points)} segment points")
    assert dt < 0.03 and dr < 3.0
    s = on.stats.as_dict()
    assert (s["keypoints_confident"], s["pnp"], s["segment_mode"], s["sent"]) == (0, 0, 1, 1)
    # Without the person beside it (no person mask), the same keypoint-less segment is what
    # clutter the segmenter calls a chair looks like: no fallback (segment_fallback_person_ratio).
    assert node(True).process(dataclasses.replace(frame, person_mask=None)) == []

    class Unsure(GroundTruthDetector):
        """A detector unsure of the class (online, parts of people called chair score 0.6-0.7)."""

        def detect(self, f):
            return [dataclasses.replace(d, score=0.6) for d in super().detect(f)]

    unsure = EdgeNode(cfg, [chair], {"chair": tmp_path / "chair.onnx"}, Unsure({chair.name: chair.cls}))
    assert unsure.process(frame) == []  # segment_fallback_unposed_min_score


def test_bench_profile_lists_the_functions_of_most_own_time(cfg, chair):
    """evaluation.bench_edge --profile: cProfile's table over the node's frames, ms per frame,
    the functions of most own time first (the real node on a small rendered frame)."""
    from evaluation.bench_edge import profile_node

    frame, _ = _scene(chair)
    node = EdgeNode(cfg, [chair], None, GroundTruthDetector({chair.name: chair.cls}))
    assert node.process(frame)  # the frame has its chairs: the profile covers every stage
    head, *rows = profile_node(node, frame, 2, 6).splitlines()
    assert "2 frames" in head and len(rows) == 6
    own = [float(r.split()[0]) for r in rows]
    assert own == sorted(own, reverse=True) and all(float(r.split()[1]) >= float(r.split()[0]) - 1e-9 for r in rows)
