"""Edge node geometry: PnP, floor, ICP, clustering, association, keypoint and segmentation ONNX."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from edge_helpers import make_chair_folder, scene_frame, write_keypoint_onnx
from edgemap import geometry
from runtime import icp
from runtime.edge import association, pointcloud, pose
from edgemap.config import REPO_ROOT
from runtime.edge.keypoints import KeypointModel, dark_decode, pick_providers
from edgemap.objects import load_object
from runtime.edge.segmentation import OnnxSegmenter
from runtime.sources import project_points


@pytest.fixture(scope="module")
def chair(tmp_path_factory):
    return make_chair_folder(tmp_path_factory.mktemp("obj") / "boxchair")


@pytest.fixture(scope="module")
def ychair(tmp_path_factory):
    """The same chair in a centred +y-up template frame, as dataset templates come."""
    T = geometry.make_T(Rotation.from_euler("x", -90, degrees=True).as_matrix(), [0.0, -0.4, 0.0])
    return make_chair_folder(tmp_path_factory.mktemp("obj") / "ychair", "ychair", T)


K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _pose_errors(T_est, T_gt):
    return (np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]), geometry.rotation_angle_deg(T_est[:3, :3], T_gt[:3, :3]))


def test_pnp_exact_and_with_outliers(chair):
    rng = np.random.default_rng(1)
    for trial in range(5):
        R = Rotation.from_euler("xyz", rng.uniform(-40, 40, 3), degrees=True).as_matrix()
        T = geometry.make_T(R, [rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(2.0, 4.0)])
        uv = project_points(K, np.zeros(5), T, chair.keypoints)
        r = pose.solve_pnp(uv, np.ones(6), chair.keypoints, K, np.zeros(5))
        dt, dr = _pose_errors(r.T_cam_object, T)
        assert dt < 1e-3 and dr < 0.1
        bad = uv.copy()
        bad[rng.choice(6, 2, replace=False)] += rng.uniform(40, 80, (2, 2)) * rng.choice([-1, 1], (2, 2))
        r = pose.solve_pnp(bad, np.ones(6), chair.keypoints, K, np.zeros(5))
        dt, dr = _pose_errors(r.T_cam_object, T)
        assert r.inliers.sum() == 4 and dt < 1e-3 and dr < 0.1, (trial, dt, dr)


def test_pnp_refuses_keypoints_collapsed_into_a_few_pixels():
    """Seen online: four keypoints of a tiny spurious instance within 2 px of each other pass
    RANSAC as a far pose and made OpenCV's SQPnP assert; now they give no pose."""
    obj = np.array([[0.220481, 0.201148, 0.435], [0.220481, -0.201148, 0.435],
                    [-0.21277, 0.197131, 0.774744], [-0.21277, -0.197131, 0.774744]])
    uv = np.array([[336.4957, 299.3321], [337.2094, 299.5387], [335.8220, 299.6008], [337.5303, 299.1969]])
    K_small = np.array([[240.0, 0, 239.5], [0, 240.0, 179.5], [0, 0, 1]])
    assert pose.solve_pnp(uv, np.ones(4), obj, K_small, np.zeros(8)) is None


def test_pnp_too_few_confident_keypoints(chair):
    uv = project_points(K, np.zeros(5), geometry.make_T(np.eye(3), [0, 0, 3.0]), chair.keypoints)
    assert pose.solve_pnp(uv, np.array([1, 1, 1, 0, 0, 0.1]), chair.keypoints, K, np.zeros(5)) is None


def test_make_upright_keeps_yaw_and_puts_lowest_point_on_floor(ychair):
    plane_cam = np.array([0.0, -0.8, -0.6, 1.2])  # a tilted camera 1.2 m above the floor
    T_cam_floor = pose.floor_frame(plane_cam)
    T_true = pose.pose_on_floor(ychair, T_cam_floor, 0.7, np.array([2.5, 0.3]))
    tilt = geometry.rotation_about_axis([1, 0, 0], np.radians(8), T_true[:3, 3])
    T_up = pose.make_upright(ychair, geometry.make_T(np.eye(3), [0, 0.05, 0]) @ tilt @ T_true, plane_cam)
    low = pointcloud.plane_distance(plane_cam, geometry.transform_points(T_up, ychair.mesh.vertices)).min()
    assert abs(low) < 1e-9
    up_cam = T_up[:3, :3] @ ychair.up
    assert np.degrees(np.arccos(np.clip(up_cam @ plane_cam[:3], -1, 1))) < 1e-6
    assert abs(pose.floor_coordinates(ychair, T_cam_floor, T_up)[0] - 0.7) < np.radians(1.5)


def test_floor_ransac_on_rendered_depth(chair):
    frame, _ = scene_frame([(chair, np.eye(4))])
    plane = pointcloud.floor_from_depth(frame.depth_m, frame.K, np.random.default_rng(0), stride=2)
    truth = pointcloud.transform_plane(frame.T_cam_world, np.array([0, 0, 1.0, 0]))
    assert np.degrees(np.arccos(plane[:3] @ truth[:3])) < 0.5 and abs(plane[3] - truth[3]) < 0.01


def _one_sided_segment(model, T_world_object):
    frame, ids = scene_frame([(model, T_world_object)], w=200, h=150, eye=(1.6, 0.4, 1.3))
    pts = pointcloud.depth_points(frame.depth_m, ids == 0, frame.K)
    T_cam_obj = frame.T_cam_world @ T_world_object
    plane = pointcloud.transform_plane(frame.T_cam_world, np.array([0, 0, 1.0, 0]))
    return pointcloud.voxel_downsample(pts, 0.01), T_cam_obj, plane


# Correspondences segment -> model (the default) and visible model -> segment.
@pytest.mark.parametrize("way", [{}, {"from_model": 300}])
@pytest.mark.parametrize("constrained", [False, True])
def test_icp_converges_from_10cm_10deg(chair, ychair, constrained, way):
    model = ychair
    T_world = geometry.make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [0.1, -0.1, 0]) @ model.T_canonical_mesh
    seg, T_true, plane = _one_sided_segment(model, T_world)
    cloud = icp.sample_model(model, 3000, np.random.default_rng(0))
    T_cam_floor = pose.floor_frame(plane)
    if constrained:  # 10 degrees of yaw about the object's own vertical and 10 cm along the floor
        yaw, xy = pose.floor_coordinates(model, T_cam_floor, T_true)
        T0 = pose.pose_on_floor(model, T_cam_floor, yaw + np.radians(10), xy + [0.071, 0.071])
    else:
        axis = np.array([0.3, -1.0, 0.5]) / np.linalg.norm([0.3, -1.0, 0.5])
        centre = geometry.transform_points(T_true, model.mesh.centroid[None])[0]
        T0 = geometry.make_T(np.eye(3), [0.06, -0.055, 0.06]) @ geometry.rotation_about_axis(axis, np.radians(10), centre) @ T_true
    dt0, dr0 = geometry.symmetric_pose_error(T0, T_true, [np.eye(4)], model.mesh.centroid)
    assert dt0 >= 0.099 and dr0 >= 9.9
    r = icp.icp(cloud, seg, T0, iterations=40, T_cam_floor=T_cam_floor if constrained else None, **way)
    centre = model.mesh.centroid
    dt, dr = geometry.symmetric_pose_error(r.T_cam_object, T_true, [np.eye(4)], centre)
    assert dt < 0.01 and dr < 1.0, (dt, dr)
    assert r.fitness > 0.9


def test_slide_to_segment_recovers_the_depth_pnp_got_wrong(ychair):
    model = ychair
    T_world = geometry.make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [0.1, -0.1, 0]) @ model.T_canonical_mesh
    seg, T_true, plane = _one_sided_segment(model, T_world)
    T_cam_floor = pose.floor_frame(plane)
    yaw, xy = pose.floor_coordinates(model, T_cam_floor, T_true)
    away = xy / np.linalg.norm(xy)
    T_far = pose.pose_on_floor(model, T_cam_floor, yaw, xy + 0.45 * away)  # 45 cm too far along the line of sight
    T, shift = pose.slide_to_segment(model, T_far, plane, pointcloud.kdtree(seg), search_m=1.0)
    dt, dr = geometry.symmetric_pose_error(T, T_true, [np.eye(4)], model.mesh.centroid)
    assert shift == pytest.approx(-0.45, abs=0.03) and dt < 0.03 and dr < 1e-6


def test_clustering_separates_two_chairs_20cm_apart(chair):
    # Seats 0.45 m wide, centres 0.65 m apart along y: a 20 cm gap between the chairs.
    poses = [(chair, np.eye(4)), (chair, geometry.make_T(np.eye(3), [0, 0.65, 0]))]
    frame, ids = scene_frame(poses, w=200, h=150, eye=(2.0, 0.3, 1.4), target=(0, 0.3, 0.4))
    plane = pointcloud.transform_plane(frame.T_cam_world, np.array([0, 0, 1.0, 0]))
    pts = pointcloud.depth_points(frame.depth_m, frame.depth_m > 0, frame.K)
    pts = pts[pointcloud.plane_distance(plane, pts) > 0.02]
    owner = ids[frame.depth_m > 0][pointcloud.plane_distance(plane, pointcloud.depth_points(
        frame.depth_m, frame.depth_m > 0, frame.K)) > 0.02]
    clusters = pointcloud.euclidean_clusters(pts, 0.1, 10)
    # One-sided depth may split a chair (a back leg seen below the seat), never join two.
    for c in clusters:
        assert len(np.unique(owner[c])) == 1
    assert {int(owner[clusters[0]][0]), int(owner[clusters[1]][0])} == {0, 1}
    assert sum(len(c) for c in clusters[:2]) > 0.8 * len(pts)


def test_outlier_filter_and_voxel_grid():
    rng = np.random.default_rng(0)
    cloud = rng.normal(0, 0.05, (2000, 3))
    noisy = np.vstack([cloud, rng.uniform(1, 2, (10, 3))])
    kept = pointcloud.statistical_outlier_filter(noisy, 12, 2.0)
    assert len(kept) >= 1900 and kept.max() < 0.5
    vox = pointcloud.voxel_downsample(cloud, 0.05)
    assert len(vox) < len(cloud) and len(np.unique(np.floor(vox / 0.05), axis=0)) == len(vox)


def test_association_greedy_from_largest_segment_with_threshold(chair):
    T_a = geometry.make_T(np.eye(3), [0, 0, 3.0])
    T_b = geometry.make_T(np.eye(3), [1.0, 0, 3.0])
    surf = chair.sample_surface(3000, np.random.default_rng(0))
    seg_a = geometry.transform_points(T_a, surf)
    seg_b = geometry.transform_points(T_b, surf[:1000])
    skel_a = geometry.transform_points(T_a, chair.keypoints)
    skel_b = geometry.transform_points(T_b, chair.keypoints)
    far = skel_a + [5.0, 0, 0]
    out = association.associate([far, skel_b, skel_a], [seg_b, seg_a], tau_dist=0.1)
    pairs = {(a.segment, a.skeleton) for a in out}
    assert pairs == {(1, 2), (0, 1)}
    assert [a.segment for a in out] == [1, 0]  # the larger segment goes first
    assert all(a.distance < 0.02 for a in out)
    assert association.associate([far], [seg_a], tau_dist=0.1) == []


def test_trimmed_association_keeps_a_pose_whose_legs_the_depth_lost():
    """keep 0.5: eq. 1 over the nearer half of the keypoints. A table segment without its legs
    (thin parts a stereo sensor loses), whose four floor-end keypoints lie far from every
    segment point, still takes the right skeleton; the paper's mean over all refuses it, and a
    skeleton beside the table is refused either way."""
    table = load_object(REPO_ROOT / "assets/objects/table_apron_9000")
    T = geometry.make_T(np.eye(3), [0, 0, 3.0])
    surf = table.sample_surface(4000, np.random.default_rng(0))
    height = geometry.transform_points(table.T_canonical_mesh, surf)[:, 2]  # canonical frame: z up from the floor
    top = geometry.transform_points(T, surf[height > 0.6 * height.max()])  # the top and apron only
    skel = geometry.transform_points(T, table.keypoints)
    assert association.associate([skel], [top], tau_dist=0.15) == []  # the paper's mean: the legs veto it
    kept = association.associate([skel], [top], tau_dist=0.15, keep=0.5)
    assert len(kept) == 1 and kept[0].distance < 0.03
    tree = cKDTree(top)
    d = np.sort(tree.query(skel)[0])
    assert np.isclose(association.skeleton_distance(skel, tree, 0.5), d[:4].mean())
    assert association.associate([skel + [0.8, 0, 0]], [top], tau_dist=0.15, keep=0.5) == []


def test_keypoint_model_onnx_crop_decode(tmp_path):
    colours = write_keypoint_onnx(tmp_path / "kp.onnx")
    img = np.zeros((240, 320, 3), np.uint8)
    truth = np.array([[110, 60], [150, 70], [180, 100], [120, 140], [160, 150], [200, 170.0]])
    yy, xx = np.mgrid[0:240, 0:320]
    for (x, y), c in zip(truth, colours):
        blob = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 5.0 ** 2))
        img = np.maximum(img, (blob[..., None] * c * 255).astype(np.uint8))
    model = KeypointModel(tmp_path / "kp.onnx")
    boxes = np.array([[90, 40, 130, 150], [80, 30, 150, 160]])  # COCO x, y, w, h
    uv, conf = model.predict(img, boxes)
    assert uv.shape == (2, 6, 2) and conf.shape == (2, 6)
    err = np.linalg.norm(uv - truth[None], axis=2)
    assert err.max() < 3.0, err
    assert pick_providers(["CUDAExecutionProvider", "CPUExecutionProvider"]) == ["CUDAExecutionProvider", "CPUExecutionProvider"]


def test_keypoint_card_flip_pairs_decide_the_flip_test(tmp_path):
    from runtime.edge.keypoints import ModelCardError, load_card

    write_keypoint_onnx(tmp_path / "kp.onnx")
    card = json.loads((tmp_path / "kp.json").read_text())
    img = np.full((96, 96, 3), 40, np.uint8)
    boxes = np.array([[10.0, 10, 60, 60]])
    plain = KeypointModel(tmp_path / "kp.onnx")
    assert plain.flip_permutation is None  # no flip_pairs: the flip test is not valid, so not run
    assert np.array_equal(plain.predict(img, boxes, flip_test=True)[0], plain.predict(img, boxes)[0])
    card["output"] = {**card["output"], "flip_pairs": [[0, 1], [2, 3], [4, 5]], "blur_kernel": 5}
    (tmp_path / "kp.json").write_text(json.dumps(card))
    model = KeypointModel(tmp_path / "kp.onnx")
    assert model.flip_permutation.tolist() == [1, 0, 3, 2, 5, 4] and model.card.blur_kernel == 5
    for bad, field in (([[0, 1], [1, 2]], "flip_pairs"), ([[0, 9]], "flip_pairs"), (4, "blur_kernel")):
        key = field
        (tmp_path / "kp.json").write_text(json.dumps({**card, "output": {**card["output"], key: bad}}))
        with pytest.raises(ModelCardError, match=f"output.{field}"):
            load_card(tmp_path / "kp.json")


def test_dark_decode_subpixel():
    yy, xx = np.mgrid[0:16, 0:16]
    hm = np.exp(-((xx - 6.3) ** 2 + (yy - 9.6) ** 2) / (2 * 2.0 ** 2))[None, None]
    uv, conf = dark_decode(hm)
    assert np.allclose(uv[0, 0], [6.3, 9.6], atol=0.05) and conf[0, 0] > 0.9


def test_onnx_segmenter_splits_instances_by_depth(tmp_path, chair):
    # 1x1 convolution: red pixels -> chair logits, the rest background.
    w = np.zeros((4, 3, 1, 1), np.float32)
    w[0, :, 0, 0] = [0.0, 0.5, 0.5]
    w[1, :, 0, 0] = [1.0, -0.5, -0.5]
    graph = helper.make_graph([helper.make_node("Conv", ["input", "W"], ["logits"])], "seg",
                              [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, 150, 200])],
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 4, 150, 200])],
                              [numpy_helper.from_array(w, "W")])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "seg.onnx")
    (tmp_path / "seg.json").write_text(json.dumps({"classes": ["background", "chair", "table", "person"],
                                                   "input_width": 200, "input_height": 150}))
    poses = [(chair, np.eye(4)), (chair, geometry.make_T(np.eye(3), [0, 0.65, 0]))]
    frame, ids = scene_frame(poses, w=200, h=150, eye=(2.0, 0.3, 1.4), target=(0, 0.3, 0.4))
    dets = OnnxSegmenter(tmp_path / "seg.onnx", cluster_radius=0.1, min_pixels=50).detect(frame)
    assert len(dets) == 2 and all(d.cls == "chair" for d in dets)
    for d in dets:
        owners = np.unique(ids[d.mask])
        assert len(owners) == 1 and owners[0] >= 0
    # People: online, the network's person pixels (none here), never the recording's mask;
    # the ground-truth detector passes the recording's on.
    from runtime.edge.segmentation import GroundTruthDetector, detector_person_mask

    frame.person_mask = np.ones(frame.depth_m.shape, bool)
    seg = OnnxSegmenter(tmp_path / "seg.onnx", cluster_radius=0.1, min_pixels=50)
    seg.detect(frame)
    assert not detector_person_mask(seg, frame).any()
    assert detector_person_mask(GroundTruthDetector(), frame).all()
    assert detector_person_mask(object(), frame) is None
    # configs/runtime.yaml `segmenter:`; min_pixels is given at 640x480 and scales with the area.
    from edgemap.config import ConfigError

    assert OnnxSegmenter.from_config(tmp_path / "seg.onnx", {"min_pixels": 200}).instance_min_pixels((240, 320)) == 50
    with pytest.raises(ConfigError, match="segmenter.min_pixel'"):
        OnnxSegmenter.from_config(tmp_path / "seg.onnx", {"min_pixel": 3})


def write_box_detector(path: Path, boxes, scores, labels, w: int, h: int, classes):
    """An ONNX 'detector' whose outputs are the given boxes (input pixels), scores and labels.
    The boxes depend on the input through 0 * mean(input), so the graph consumes its input."""
    b = np.asarray(boxes, np.float32)
    inits = [numpy_helper.from_array(b, "B"), numpy_helper.from_array(np.asarray(scores, np.float32), "S"),
             numpy_helper.from_array(np.asarray(labels, np.int64), "L"), numpy_helper.from_array(np.zeros((), np.float32), "Z")]
    nodes = [helper.make_node("ReduceMean", ["input"], ["m"], keepdims=0),
             helper.make_node("Mul", ["m", "Z"], ["zero"]),
             helper.make_node("Add", ["B", "zero"], ["boxes"]),
             helper.make_node("Identity", ["S"], ["scores"]),
             helper.make_node("Identity", ["L"], ["labels"])]
    graph = helper.make_graph(nodes, "det", [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, h, w])],
                              [helper.make_tensor_value_info("boxes", TensorProto.FLOAT, list(b.shape)),
                               helper.make_tensor_value_info("scores", TensorProto.FLOAT, [len(b)]),
                               helper.make_tensor_value_info("labels", TensorProto.INT64, [len(b)])], inits)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    path.with_suffix(".json").write_text(json.dumps({"task": "detection", "classes": classes, "input_width": w,
                                                     "input_height": h, "score_threshold": 0.5}))


def test_onnx_detector_boxes_to_instances(tmp_path, chair):
    from runtime.edge.segmentation import OnnxDetector, mask_box

    poses = [(chair, np.eye(4)), (chair, geometry.make_T(np.eye(3), [0, 0.65, 0]))]
    frame, ids = scene_frame(poses, w=200, h=150, eye=(2.0, 0.3, 1.4), target=(0, 0.3, 0.4))
    # Boxes at half resolution (the card's input is 100x75): chair 0 grown by 4 px so it reaches
    # into its neighbour, chair 1 tight, a person box (not an object class) and a weak chair box.
    x0, y0, w0, h0 = mask_box(ids == 0)
    x1, y1, w1, h1 = mask_box(ids == 1)
    boxes = [[(x0 - 4) / 2, (y0 - 4) / 2, (x0 + w0 + 4) / 2, (y0 + h0 + 4) / 2],
             [x1 / 2, y1 / 2, (x1 + w1) / 2, (y1 + h1) / 2], [0, 0, 20, 20], [10, 10, 60, 60]]
    write_box_detector(tmp_path / "det.onnx", boxes, [0.9, 0.8, 0.95, 0.2], [1, 1, 0, 1], 100, 75,
                       ["person", "chair"])
    dets = OnnxDetector(tmp_path / "det.onnx", cluster_radius=0.1, min_pixels=50).detect(frame)
    assert [d.cls for d in dets] == ["chair", "chair"] and [round(d.score, 2) for d in dets] == [0.9, 0.8]
    for d, own in zip(dets, (0, 1)):
        assert set(np.unique(ids[d.mask])) == {own}  # the central cluster, not the neighbour
        assert (ids[d.mask] == own).sum() > 0.8 * (ids == own).sum() or own == 1
    assert np.allclose(dets[1].box, [x1, y1, w1, h1], atol=1.0)


def test_onnx_detector_card_errors_name_the_field(tmp_path):
    from runtime.edge.keypoints import ModelCardError
    from runtime.edge.segmentation import OnnxDetector

    write_box_detector(tmp_path / "det.onnx", [[0, 0, 1, 1]], [1.0], [0], 32, 32, ["chair"])
    card = json.loads((tmp_path / "det.json").read_text())
    (tmp_path / "det.json").write_text(json.dumps({**card, "outputs": {"boxes": "dets"}}))
    with pytest.raises(ModelCardError, match="outputs.boxes"):
        OnnxDetector(tmp_path / "det.onnx")
    (tmp_path / "det.json").write_text(json.dumps({**card, "input_width": "32"}))
    with pytest.raises(ModelCardError, match="input_width"):
        OnnxDetector(tmp_path / "det.onnx")


def _world_height(frame) -> np.ndarray:
    """(H, W) world z of every pixel with depth, NaN elsewhere."""
    pts = pointcloud.depth_points(frame.depth_m, frame.depth_m > 0, frame.K)
    z = np.full(frame.depth_m.shape, np.nan)
    vv, uu = np.nonzero(frame.depth_m > 0)
    z[vv, uu] = geometry.transform_points(frame.T_world_cam, pts)[:, 2]
    return z


def test_grown_instances_recover_the_parts_the_network_missed(chair):
    from runtime.edge.segmentation import Detection2D, grow_detections, grow_instance, mask_box

    # Two chairs 0.65 m apart; the "network" found only the seat top of the first one.
    poses = [(chair, np.eye(4)), (chair, geometry.make_T(np.eye(3), [0, 0.65, 0]))]
    frame, ids = scene_frame(poses, w=200, h=150, eye=(2.0, 0.3, 1.4), target=(0, 0.3, 0.4))
    z = _world_height(frame)
    seat = (ids == 0) & (np.abs(z - 0.45) < 0.025)
    assert 50 < seat.sum() < 0.5 * (ids == 0).sum()
    free = ~seat
    grown = grow_instance(seat, free, frame, radius=0.05)
    assert (grown & (ids == 0)).sum() > 0.9 * (ids == 0).sum()  # legs and backrest joined
    assert not (grown & (ids == 1)).any()  # the neighbour did not
    # Without a floor plane nothing is grown (the floor would connect everything).
    frame_nofloor = dataclasses.replace(frame, floor_world=None)
    assert (grow_instance(seat, free, frame_nofloor) == seat).all()
    # Two fragments of the first chair, the seat and the backrest's top rail (not connected:
    # the backrest between them is "missed"), become one detection with the whole chair's box.
    rail = (ids == 0) & (z > z[ids == 0].max() - 0.05)
    assert rail.sum() > 20 and not (rail & seat).any()
    found = seat | rail
    dets = grow_detections([Detection2D("chair", mask_box(m), m, 0.8) for m in (seat, rail)], ~found, frame,
                           class_pixels={"chair": found})
    assert len(dets) == 1
    assert np.allclose(dets[0].box, mask_box(ids == 0), atol=2)


def test_shared_grow_grows_each_seed_over_its_own_object(chair):
    """grow_shared (segmenter.grow_shared): one clustering for the seeds of both chairs; each
    seat grows over its own chair and not the neighbour's, and the two fragments of one chair
    still merge into one detection with the whole chair's box."""
    from runtime.edge.segmentation import Detection2D, grow_detections, grow_shared, mask_box

    poses = [(chair, np.eye(4)), (chair, geometry.make_T(np.eye(3), [0, 0.65, 0]))]
    frame, ids = scene_frame(poses, w=200, h=150, eye=(2.0, 0.3, 1.4), target=(0, 0.3, 0.4))
    z = _world_height(frame)
    seats = [(ids == i) & (np.abs(z - 0.45) < 0.025) for i in (0, 1)]
    assert all(50 < s.sum() < 0.5 * (ids == i).sum() for i, s in enumerate(seats))
    grown = grow_shared(seats, ~(seats[0] | seats[1]), frame, radius=0.05)
    for i, g in enumerate(grown):
        assert (g & (ids == i)).sum() > 0.9 * (ids == i).sum()  # legs and backrest joined
        assert not (g & (ids == 1 - i)).any()  # the neighbour did not
    unchanged = grow_shared(seats, ~seats[0], dataclasses.replace(frame, floor_world=None))
    assert all(np.array_equal(g, m) for g, m in zip(unchanged, seats))  # no floor plane: nothing grown
    rail = (ids == 0) & (z > z[ids == 0].max() - 0.05)
    found = seats[0] | rail
    dets = grow_detections([Detection2D("chair", mask_box(m), m, 0.8) for m in (seats[0], rail)], ~found, frame,
                           class_pixels={"chair": found}, shared=True)
    assert len(dets) == 1
    assert np.allclose(dets[0].box, mask_box(ids == 0), atol=2)


def test_instance_labels_match_tree_query_everywhere():
    """The off-grid pixels settled by their neighbouring grid pixels (segmentation.
    _adjacent_labels) get the label the nearest-grid-point query gives; the radius graph's
    components (pointcloud.cluster_labels) are those of the symmetric graph."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    from runtime.edge import pointcloud, segmentation

    rng = np.random.default_rng(3)
    h, w, f = 90, 120, 300.0
    v, u = np.mgrid[0:h, 0:w]
    depth = np.where(u < 60, 2.0, 2.3) + 0.002 * rng.standard_normal((h, w))  # a step: depth edges
    depth[rng.random((h, w)) < 0.1] = 0  # holes: grid pixels missing
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    pts = np.column_stack([(u - w / 2) / f * z, (v - h / 2) / f * z, z])
    for min_points in (1, 400):
        labels, count = segmentation._instance_labels(v, u, pts, f, 0.05, min_points, 2)
        on = (v % 2 == 0) & (u % 2 == 0)
        assert count >= 1 and np.all(labels[on] >= -1)
        kept = on & (labels >= 0)
        radius = max(0.05, 1.5 * 2 * np.percentile(pts[on, 2], 90) / f)  # as _instance_labels grows it
        d, nn = cKDTree(pts[kept]).query(pts[~on], distance_upper_bound=radius)
        ref = np.where(np.isfinite(d), labels[kept][np.minimum(nn, kept.sum() - 1)], -1)
        assert np.array_equal(labels[~on], ref)
    cloud = rng.random((500, 3))
    pairs = cKDTree(cloud).query_pairs(0.08, output_type="ndarray")
    sym = csr_matrix((np.ones(2 * len(pairs)), (np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]])),
                     shape=(500, 500))
    n, ref = connected_components(sym, directed=False)
    got = pointcloud.cluster_labels(cloud, 0.08)
    assert got[0] == n and np.array_equal(got[1], ref)


def _conv_segmenter(path: Path, classes: list[str], rows: dict, w: int, h: int) -> OnnxSegmenter:
    """A 1x1-convolution segmenter: rows {class: RGB weights}, the other classes' logits 0."""
    wt = np.zeros((len(classes), 3, 1, 1), np.float32)
    for name, rgb in rows.items():
        wt[classes.index(name), :, 0, 0] = rgb
    graph = helper.make_graph([helper.make_node("Conv", ["input", "W"], ["logits"])], "seg",
                              [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, h, w])],
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, len(classes), h, w])],
                              [numpy_helper.from_array(wt, "W")])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    path.with_suffix(".json").write_text(json.dumps({"classes": classes, "input_width": w, "input_height": h}))
    return OnnxSegmenter(path, cluster_radius=0.1, min_pixels=50)


def test_the_static_view_takes_a_segmenters_static_classes(tmp_path, chair):
    """A segmenter with static classes (red: chair, the rest: wall) labels the node's static view;
    the 4-class one leaves the labels to geometry (no wall plane here: all "other")."""
    from edgemap.schema import SEG_CLASSES
    from runtime.edge.node import EdgeConfig, EdgeNode
    from runtime.transport import STATIC_LABELS

    frame, ids = scene_frame([(chair, np.eye(4))], w=200, h=150, eye=(2.0, 0.3, 1.4), target=(0, 0.3, 0.4))
    frame.depth_m = np.where(frame.depth_m > 0, frame.depth_m, 4.0).astype(np.float32)  # a backdrop 4 m away
    rows = {"chair": [1.0, -0.5, -0.5], "wall": [0.0, 0.5, 0.5]}
    labels = {}
    for name, classes in (("seven", list(SEG_CLASSES)), ("four", list(SEG_CLASSES[:4]))):
        seg = _conv_segmenter(tmp_path / f"{name}.onnx", classes, {k: v for k, v in rows.items() if k in classes},
                              200, 150)
        node = EdgeNode(EdgeConfig(), [chair], None, seg)
        node.process(frame)
        p = node.static_packet()
        labels[name] = p.labels[p.depth_m > 0]
        assert p.depth_m[ids[2::4, 2::4][:p.depth_m.shape[0], :p.depth_m.shape[1]] >= 0].max() == 0  # chair cleared
    assert np.mean(labels["seven"] == STATIC_LABELS.index("wall")) > 0.95
    assert not np.any(labels["four"] == STATIC_LABELS.index("wall"))


def test_ground_truth_masks_label_the_static_view_where_they_have_static_ids():
    from edgemap import masks
    from edgemap.schema import SEG_CLASSES
    from runtime.edge.segmentation import GroundTruthDetector
    from runtime.sources import Frame

    inst = np.array([[masks.FLOOR, masks.WALL, masks.CEILING, 3105, 1, 0]], np.uint16)
    frame = Frame(0, 0.0, np.zeros((1, 6, 3), np.uint8), np.ones((1, 6), np.float32), np.eye(3), np.zeros(5),
                  np.eye(4), instance_mask=inst)
    classes, labels = GroundTruthDetector().frame_classes(frame)
    assert [classes[i] for i in labels[0]] == ["floor", "wall", "ceiling", "background", "background", "background"]
    frame.instance_mask = np.array([[1, 0, 2]], np.uint16)  # an older recording: targets only
    assert GroundTruthDetector().frame_classes(frame) is None and classes == list(SEG_CLASSES)
