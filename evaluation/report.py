"""The evaluation report: markdown tables, error plots (matplotlib) and overlay pictures.

`write_report(path, results)` turns the results dict of evaluation.evaluate into report.md;
`error_plots` and `overlays` write the pictures it links (PNG under REPORT_DIR/images/).
matplotlib is a development package: it is imported inside the function that plots.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from edgemap.fileio import atomic_write_bytes, atomic_write_text
from evaluation import paper

STAGE_ORDER = ("pnp", "icp_sensor", "icp_backend", "backend")
STAGE_TITLES = {"pnp": "PnP only", "icp_sensor": "PnP + ICP on the sensor", "icp_backend": "PnP + ICP on the backend",
                "backend": "PnP + ICP fused on the backend"}
# The paper's figures (evaluation.paper, Tables I and II): (E_trans cm, E_rot deg) of its five
# BEHAVE sequences per stage, with the dataset's segments (gt) or online.
PAPER_TABLES = {key: [(r[0], r[2]) for r in rows] for key, rows in paper.TABLES.items()}
PAPER_FIGURES_NOTE = ("paper: the mean over the five BEHAVE sequences of Hau, Bultmann, Behnke (IRC 2022), "
                      "Tables I (the dataset's segments, beside our gt-masks rows) and II (online): the same "
                      "protocol on different data, not the same experiment")


def paper_figure(config: str, stage: str) -> str:
    """The paper's mean translation / rotation error for a row of ours."""
    m = paper.mean_errors(config, stage)
    return "-" if m is None else f"{m[0]:.2f} cm / {m[1]:.2f} deg"


def paper_scenario_figure(config: str, stage: str, scenario: str | None) -> str:
    """The paper's error for a per-sequence row of ours: the mean over its sequences that show
    the scenario's situation, named ("-" where none does or the stage is ours alone)."""
    seqs = paper.matching_sequences(scenario)
    m = paper.mean_errors(config, stage, seqs) if seqs else None
    if m is None:
        return "-"
    return f"{m[0]:.2f} cm / {m[1]:.2f} deg ({_sequences_label(seqs)})"


def _sequences_label(seqs: tuple[str, ...]) -> str:
    """"all five", one sequence's name, or "sit: chairblack, chairwood" for sequences that share
    their situation."""
    if seqs == paper.SEQUENCES:
        return "all five"
    if len(seqs) == 1:
        return seqs[0]
    situations = {s.split()[-1] for s in seqs}
    if len(situations) == 1:
        return f"{situations.pop()}: " + ", ".join(s.split()[0] for s in seqs)
    return ", ".join(seqs)


def paper_table_rows() -> list[list[str]]:
    """The paper's Tables I and II side by side: one row per sequence and stage."""
    rows = []
    for i, seq in enumerate(paper.SEQUENCES):
        for stage in paper.STAGES:
            cells = [seq, STAGE_TITLES[stage]]
            for table in ("gt", "online"):
                t, st, r, sr = paper.TABLES[(table, stage)][i]
                cells += [f"{t:.2f} ± {st:.2f}", f"{r:.2f} ± {sr:.2f}"]
            rows.append(cells)
    return rows


def paper_iou_note() -> str:
    """The paper's IoU (Tables III and IV), the mean of its five sequences' totals."""
    mean = {k: sum(v) / len(v) for k, v in paper.IOU_TOTALS.items()}
    return ("paper (Tables III and IV, the sensors' PnP + ICP poses, mean of the five sequences' totals): "
            f"with the dataset's segmentation mesh {mean[('gt', 'mesh')]:.2f}, sub-map {mean[('gt', 'submap')]:.2f}; "
            f"online mesh {mean[('online', 'mesh')]:.2f}, sub-map {mean[('online', 'submap')]:.2f}; "
            "ours are of the fused tracks")


PAPER_TABLE_HEADER = ["sequence", "stage", "Table I translation (cm)", "Table I rotation (deg)",
                      "Table II translation (cm)", "Table II rotation (deg)"]


def _fmt(mean: float, std: float, digits: int = 2) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if np.isfinite(mean) else "n/a"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def pose_rows(results: dict) -> list[list[str]]:
    rows = []
    missed = _missed_totals(results)
    for key, s in results["summary"].items():
        config, stage = key.split("|")
        m = missed.get((config, stage), (0, 0, 0))
        rows.append([config, STAGE_TITLES.get(stage, stage), str(s["n"]), f"{m[0]} / {m[1]}", str(m[2]),
                     _fmt(s["t_mean_cm"], s["t_std_cm"]), _fmt(s["r_mean_deg"], s["r_std_deg"]), paper_figure(config, stage)])
    # Configurations in the order they ran (the online system first), stages in pipeline order.
    order = [c["name"] for c in results.get("configs", [])]
    rows.sort(key=lambda r: (order.index(r[0]) if r[0] in order else len(order), r[0],
                             [STAGE_TITLES[s] for s in STAGE_ORDER].index(r[1])))
    return rows


def _missed_totals(results: dict) -> dict:
    out = {}
    for key, v in results["missed"].items():
        config = key.split("|")[1]
        for stage in STAGE_ORDER:
            a, b, c = out.get((config, stage), (0, 0, 0))
            # .get: results written before a stage existed lack its counts
            out[(config, stage)] = (a + v["missed"].get(stage, 0), b + v["gt"].get(stage, 0),
                                    c + v.get("false", {}).get(stage, 0))
    return out


POSE_HEADER = ["input", "stage", "poses", "missed / GT", "false", "translation error (cm)", "rotation error (deg)",
               "paper"]


def pose_table_text(results: dict) -> str:
    """The pose-error table as plain text for a terminal."""
    rows = pose_rows(results)
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(POSE_HEADER)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths))  # noqa: E731
    out = [line(POSE_HEADER), line(["-" * w for w in widths])] + [line(r) for r in rows]
    return "\n".join(out + [f"({PAPER_FIGURES_NOTE})"] + [f"note: {n}" for n in results.get("notes", [])])


def iou_rows(results: dict) -> list[list[str]]:
    """Mean IoU per input configuration and camera, and the total over cameras."""
    rows = []
    by = {}
    for r in results["iou"]:
        by.setdefault(r["config"], {}).setdefault(r["camera"], []).append(r)
    for config, cams in sorted(by.items()):
        everything = []
        for cam, rs in sorted(cams.items()):
            everything += rs
            rows.append([config, f"k{cam}", str(len(rs)), _mean(rs, "mesh_iou"), _mean(rs, "submap_iou"),
                         _mean(rs, "mesh_iou_gt_pose")])
        rows.append([config, "**total**", str(len(everything)), _mean(everything, "mesh_iou"),
                     _mean(everything, "submap_iou"), _mean(everything, "mesh_iou_gt_pose")])
    return rows


def _mean(rows, key) -> str:
    v = np.array([r[key] for r in rows], float)
    v = v[np.isfinite(v)]
    return f"{v.mean():.3f} ± {v.std():.3f}" if len(v) else "n/a"


def bandwidth_rows(results: dict) -> list[list[str]]:
    rows = []
    for key, b in results["bandwidth"].items():
        seq, config = key.split("|")
        per_obj = b["object_message_bytes"] / b["object_messages"] if b["object_messages"] else float("nan")
        per_fp = b["frame_packet_bytes"] / b["frame_packets"] if b["frame_packets"] else float("nan")
        per_seg = b["segment_message_bytes"] / b["segment_messages"] if b["segment_messages"] else float("nan")
        per_sp = b["segment_packet_bytes"] / b["segment_packets"] if b["segment_packets"] else float("nan")
        rows.append([seq, config, f"{b['object_messages']}", f"{per_obj:.0f}", f"{per_fp:.1f}",
                     f"{b['segment_messages']}", f"{per_seg:.0f}",
                     f"{b['segment_points'] / b['segment_messages']:.0f}" if b["segment_messages"] else "n/a", f"{per_sp:.0f}",
                     f"{(b['frame_packet_bytes'] + b['segment_packet_bytes']) / max(1, b['frame_packets']):.0f}",
                     f"{b['static_packet_bytes'] / b['static_packets']:.0f}" if b.get("static_packets") else "n/a"])
    return rows


def static_map_rows(results: dict) -> list[list[str]]:
    def f(v, fmt="{:.3f}"):
        return "n/a" if v is None else fmt.format(v)

    rows = []
    for key, m in results.get("static_map", {}).items():
        seq, config = key.split("|")
        rows.append([seq, config, f"{m['voxels']}", f(m.get("precision")), f(m.get("recall")), f(m.get("floor_recall")),
                     f(m.get("floor_precision")), f(m.get("wall_recall")), f(m.get("wall_precision")),
                     f(m.get("label_accuracy")), f"{m['ghosts']}", ", ".join(m.get("moved_objects", [])) or "none",
                     f"{m['object_voxels']}"])
    return rows


def static_label_rows(results: dict) -> list[list[str]]:
    """One row per run and static mask class (evaluation.staticmap's class_figures): the map
    label it is scored against, its voxels, precision, recall, coverage, and what the map
    labels its voxels (label_confusion, largest share first)."""
    def f(v):
        return "n/a" if v is None else f"{v:.3f}"

    rows = []
    for key, m in results.get("static_map", {}).items():
        seq, config = key.split("|")
        for cls, c in (m.get("class_figures") or {}).items():
            if not c["gt_voxels"] and c["precision"] is None:
                continue  # a class the cameras do not see and the map does not name there
            conf = m.get("label_confusion", {}).get(cls, {})
            total = sum(conf.values())
            labelled = ", ".join(f"{n} {k / total:.2f}" for n, k in sorted(conf.items(), key=lambda kv: -kv[1])) or "-"
            rows.append([seq, config, cls, c["map_label"] or "n/a", f"{c['gt_voxels']}", f"{c['map_voxels']}",
                         f(c["precision"]), f(c["recall"]), f(c["coverage"]), labelled])
    return rows


OCCLUSION_SCENARIOS = ("chair_sit", "lab")  # the generator's scenarios with people occluding objects


def tracking_rows(results: dict, occlusion=OCCLUSION_SCENARIOS) -> list[list[str]]:
    rows = []
    for key, t in results["tracking"].items():
        seq, config = key.split("|")
        scenario = results.get("scenarios", {}).get(key)
        occl = ("yes" if scenario in occlusion else "no") if scenario else "unknown"
        rows.append([seq, config, f"{scenario or '-'} ({occl})", str(t["num_frames"]), f"{t['mota']:.3f}", str(t["num_switches"]),
                     str(t["num_fragmentations"]), str(t["num_misses"]), str(t["num_false_positives"]),
                     str(t["num_objects"])])
    return rows


def per_sequence_rows(results: dict) -> list[list[str]]:
    """Per sequence, input and stage, with the paper's figure of the sequences that show the
    same situation (Table I beside the ground-truth masks, Table II beside online)."""
    by_seq = results.get("summary_by_sequence", {})
    seqs = list(dict.fromkeys(k.split("|")[0] for k in by_seq))
    configs = [c["name"] for c in results.get("configs", [])]
    configs += sorted({k.split("|")[1] for k in by_seq} - set(configs))
    rows = []
    for key, v in sorted(by_seq.items(), key=lambda kv: _sequence_order(kv[0], seqs, configs)):
        seq, config, stage = key.split("|")
        scenario = results.get("scenarios", {}).get(f"{seq}|{config}")
        rows.append([seq, config, STAGE_TITLES[stage], str(v["n"]), _fmt(v["t_mean_cm"], v["t_std_cm"]),
                     _fmt(v["r_mean_deg"], v["r_std_deg"]), paper_scenario_figure(config, stage, scenario)])
    return rows


def _sequence_order(key: str, seqs: list[str], configs: list[str]) -> tuple[int, int, int]:
    seq, config, stage = key.split("|")
    return seqs.index(seq), configs.index(config), STAGE_ORDER.index(stage)


def per_sequence_section(results: dict) -> list[str]:
    if len({k.split("|")[0] for k in results.get("summary_by_sequence", {})}) < 2:
        return []
    return ["Per sequence, with the paper's figure beside each stage it has: the mean over its sequences that "
            "show the same situation (a chair pushed by hand: chairblack and chairwood *hand*; a person seated "
            "on the chair: the two *sit*; a table pushed: tablesquare *move*; the lab holds all three).", "",
            _table(["sequence", "input", "stage", "poses", "translation error (cm)", "rotation error (deg)",
                    "paper (same situation)"], per_sequence_rows(results)), ""]


def _machine_text(machine: dict | None) -> str:
    if not machine:
        return ""
    return (f" Machine: {machine.get('cpu', 'unknown CPU')}, {machine.get('cores', '?')} cores; "
            f"{machine.get('date', '?')}, commit {machine.get('git_commit', '?')}.")


def write_report(path: Path, results: dict) -> Path:
    """REPORT_DIR/report.md from the results of evaluation.evaluate."""
    path = Path(path)
    out = ["# Evaluation report", "",
           f"Sources: {', '.join('`' + s + '`' for s in results['sources'])}. Backend: {results['backend']}."
           + _machine_text(results.get("machine")), ""]
    out += ["Input configurations:", ""]
    out += [f"- `{c['name']}`: {c['note']}" for c in results["configs"]]
    out += [f"- **{n}**" for n in results["notes"]]
    out += ["", "## Pose errors (shaped like the paper's Tables I and II)", "",
            "Translation at the mesh centroid, rotation by the geodesic angle, minimum over the "
            "object's symmetry group; mean ± std over every matched pose (sensor stages: every "
            "camera frame; backend: every frame-set). A pose counts when it lies within "
            f"{results.get('pose_gate_m', 0.5):.1f} m of its object's ground truth. *missed / GT*: ground-truth objects visible "
            "in a camera (backend: in any camera) that got no such pose; *false*: poses that matched "
            "no object (detections on people or clutter, or farther off than the gate). Stages: the "
            "sensors' PnP poses; their ICP poses; *on the backend*: the sensors' upright PnP poses "
            "fused and refined by ICP against the merged segments of all views (the paper's third "
            "variant, `backend.icp`); *fused on the backend*: the tracks of the sensors' ICP poses "
            "(what `runtime launch` reports by default).", "",
            _table(POSE_HEADER, pose_rows(results)), "", f"*{PAPER_FIGURES_NOTE}*", ""]
    out += per_sequence_section(results)
    out += ["### The paper's Tables I and II", "",
            "Hau, Bultmann, Behnke (IRC 2022): five BEHAVE sequences with four Kinects, mean ± std; Table I "
            "with the dataset's segmentation, Table II online. The same protocol on different data.", "",
            _table(PAPER_TABLE_HEADER, paper_table_rows()), ""]
    for p in results.get("plots", []):
        out += [f"![{Path(p).stem}]({p})", ""]
    out += ["## IoU with the ground-truth masks (shaped like the paper's Tables III and IV)", "",
            "Mesh at the fused track pose, rendered with pyrender (offscreen), meshes occluding "
            "each other; sub-map: occupied voxel centres projected and dilated 10x10 px. Against the "
            "full object silhouette (BEHAVE obj_rend_mask, or the project's instance mask).", "",
            "*mesh IoU at GT pose*: the same rendering at the ground-truth pose, the ceiling that the "
            "masks allow (the BEHAVE sample's obj_rend_mask, for one, has holes inside the seat).", "",
            _table(["input", "camera", "views", "mesh IoU", "sub-map IoU", "mesh IoU at GT pose"], iou_rows(results)), "",
            "*" + paper_iou_note() + "*", ""]
    out += ["## Bandwidth (bytes the backend received)", "",
            "Object messages are the 84-byte ObjectMessage; a frame packet adds the transport's "
            "22-byte header; segment messages carry the segment points, their packets add a 22-byte "
            "header and 4 bytes per segment.", "",
            _table(["sequence", "input", "object msgs", "B/object msg", "B/frame packet", "segment msgs",
                    "B/segment msg", "points/segment", "B/segment packet", "B/camera frame (all)", "B/static view"],
                   bandwidth_rows(results)), ""]
    if results.get("static_map"):
        out += ["## Static map (evaluation.staticmap)", "",
                "The backend's MAP.ply at the end of the recording against what the cameras see of the static "
                "scene (the recording's depth with the ground-truth object and person masks removed): precision, "
                "the share of map voxels within 10 cm of it; recall, the share of it within 10 cm of a map voxel; "
                "floor: the share of voxels on the floor labelled floor, and of those labelled floor the share on "
                "it; walls likewise (with the generator's scene.json); labels right: of the map voxels on the static "
                "scene the masks label (recordings with static labels), the share with their class's label; ghosts: "
                "voxels above the floor inside the first-frame box of an object that moved; object "
                "voxels: above the floor inside an object's last-frame box.", "",
                _table(["sequence", "input", "voxels", "precision", "recall", "floor labelled floor",
                        "floor labels on the floor", "walls labelled wall", "wall labels on walls", "labels right",
                        "ghosts", "moved", "object voxels"], static_map_rows(results)), ""]
        labels = static_label_rows(results)
        if labels:
            out += ["Labels per class, against the recordings' static mask ids (each voxel: the majority class of "
                    "its depth pixels; each map voxel scored against the nearest such voxel within 10 cm): "
                    "precision, of the map voxels with the class's label the share on the class; recall, of the map "
                    "voxels on the class the share with its label; coverage, of the class's voxels the share with a "
                    "map voxel within 10 cm; labelled as, the map's labels on the class's voxels.", "",
                    _table(["sequence", "input", "class", "map label", "voxels", "map voxels on it", "precision",
                            "recall", "coverage", "labelled as"], labels), ""]
    out += ["## Tracking (motmetrics, 0.3 m gate on mesh centroids)", "",
            _table(["sequence", "input", "scenario (occlusion)", "frames", "MOTA", "ID switches", "fragmentations",
                    "misses", "false positives", "GT objects"], tracking_rows(results)), ""]
    edge = results.get("edge_ms_per_frame", {})
    if edge:
        out += ["## Edge time in this evaluation", "",
                "CPU time of the evaluation's process per camera frame while the edge nodes run, all stages, "
                "summed over its threads: onnxruntime's thread pool, which spins while it waits, makes it an "
                "upper bound of the work; an edge's time on one core is `make bench`'s (docs/benchmarks.md).", "",
                _table(["sequence", "input", "CPU ms per camera frame"],
                       [[*k.split("|", 1), f"{v:.0f}"] for k, v in edge.items()]), ""]
    stats = results.get("edge_stats", {})
    if stats:
        keys = list(next(iter(stats.values())))
        out += ["## Edge stage counts (EdgeStats, all cameras)", "",
                "What each stage of the edge nodes kept, summed over cameras and frames (docs/edge.md, "
                "\"Stage counts\"): the first count that falls is where objects are lost.", "",
                _table(["sequence", "input", *keys],
                       [[*k.split("|", 1), *(str(v.get(c, "")) for c in keys)] for k, v in stats.items()]), ""]
    if results.get("overlays"):
        out += ["## Overlays", "", "Green: ground-truth silhouette outline; coloured fill: mesh at the fused "
                "track pose; white dots: the track's sub-map voxels.", ""]
        out += [f"![{Path(p).stem}]({p})" for p in results["overlays"]]
    return atomic_write_text(path, "\n".join(out) + "\n")


def error_plots(results: dict, image_dir: Path) -> list[str]:
    """Box plots of translation and rotation errors per stage and input; returns paths
    relative to the report folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errors = results["errors"]
    if not errors:
        return []
    configs = sorted({e["config"] for e in errors})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, scale, unit in ((axes[0], "t_m", 100.0, "translation error (cm)"), (axes[1], "r_deg", 1.0, "rotation error (deg)")):
        data, labels = [], []
        for c in configs:
            for s in STAGE_ORDER:
                v = [e[key] * scale for e in errors if e["config"] == c and e["stage"] == s]
                if v:
                    data.append(v)
                    labels.append(f"{c}\n{STAGE_TITLES[s]}".replace("PnP + ICP ", "ICP "))
        ax.boxplot(data)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right", fontsize=7)
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    image_dir.mkdir(parents=True, exist_ok=True)
    path = image_dir / "pose_errors.png"
    _save_figure(fig, path)
    plt.close(fig)
    return [f"images/{path.name}"]


def _save_figure(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def _colour(track_id: int) -> tuple[int, int, int]:
    import colorsys

    r, g, b = colorsys.hsv_to_rgb((track_id * 0.618034) % 1.0, 0.8, 1.0)
    return int(r * 255), int(g * 255), int(b * 255)


def overlay_image(frame, posed: list[tuple[int, object, np.ndarray]], masks: list[np.ndarray],
                  submaps: dict, gt_masks: list[np.ndarray]) -> np.ndarray:
    """(H, W, 3) RGB: the camera image with mesh silhouettes filled (per track colour), the GT
    silhouettes outlined in green and the sub-map voxels as white dots."""
    from evaluation.evaluate import submap_mask

    img = frame.color.astype(np.float32).copy()
    for (tid, _, _), m in zip(posed, masks):
        img[m] = 0.3 * img[m] + 0.7 * np.array(_colour(tid), np.float32)
    img = img.astype(np.uint8)
    for (tid, _, _) in posed:
        pts = submaps.get(tid)
        if pts is not None and len(pts):
            img[submap_mask(pts, frame, dilate_px=1)] = (255, 255, 255)
    for gm in gt_masks:
        contours, _ = cv2.findContours(gm.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, (0, 255, 0), 1)
    cv2.putText(img, f"k{frame.sensor_id} {frame.name}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
    return img


def mosaic(images: list[np.ndarray], columns: int = 2) -> np.ndarray:
    """Tile equal-size (H, W, 3) images, `columns` wide."""
    h, w = images[0].shape[:2]
    rows = math.ceil(len(images) / columns)
    out = np.zeros((rows * h, columns * w, 3), np.uint8)
    for i, im in enumerate(images):
        im = cv2.resize(im, (w, h)) if im.shape[:2] != (h, w) else im
        r, c = divmod(i, columns)
        out[r * h:(r + 1) * h, c * w:(c + 1) * w] = im
    return out


def overlays(run, by_name: dict, renderer, image_dir: Path, count: int = 1) -> list[Path]:
    """Overlay mosaics (all cameras) of `count` frame-sets spread over the run; returns paths."""
    from evaluation.evaluate import gt_mask, track_masks

    sets = [fs for fs in run.frame_sets if fs[0] in run.gt_frames]
    if not sets:
        return []
    picks = sorted({int(round(i)) for i in np.linspace(0, len(sets) - 1, min(count, len(sets)) + 2)[1:-1]}) \
        if len(sets) > 2 else [len(sets) // 2]
    out = []
    for i in picks:
        name, records, submaps = sets[i]
        posed = [(r["track_id"], by_name[r["object"]], np.array(r["T_world_object"]).reshape(4, 4))
                 for r in records if r["object"] in by_name and r["views"] > 0]
        tiles = []
        for cam, frame in sorted(run.gt_frames[name].items()):
            masks = track_masks(renderer, [(m, T) for _, m, T in posed], frame)
            gms = [g for g in (gt_mask(frame, g) for g in frame.gt_objects) if g is not None]
            tiles.append(overlay_image(frame, posed, masks, submaps, gms))
        path = image_dir / f"overlay_{run.seq}_{run.config}_{name}.png"
        ok, png = cv2.imencode(".png", cv2.cvtColor(mosaic(tiles), cv2.COLOR_RGB2BGR))
        atomic_write_bytes(path, png.tobytes())
        out.append(path)
    return out
