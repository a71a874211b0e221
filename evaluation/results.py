"""`make results`: one results table per source, regenerated from the files that hold the figures.

    python -m evaluation.results [--zoo assets/zoo] [--bench docs/benchmarks.json]
        [--report docs/report] [--out docs/results.md] [--readme README.md | --no-readme]

Reads
- the zoo's model cards (`ZOO/*.json`: keypoint, segmentation and turn models; written by
  `make export-jetson` / `python -m export.zoo`): OKS AP plain and with the flip test, the
  INT8 gate, mIoU, latency, the machines, training and validation image counts;
- `docs/benchmarks.json` (written by `make bench`, evaluation/bench.py): the edge node's stages,
  the online edge over a recording, the backend's scaling, latency per model;
- the system report's `results.json` (written by `python -m evaluation.evaluate --out DIR`):
  pose errors per input configuration and stage, missed and false poses, tracking;
and writes `docs/results.md` (one section per source, each with the command that regenerates
it and the machine it was measured on) and the README's short table between the markers
`<!-- results:begin -->` and `<!-- results:end -->`. Only figures present in those files are
printed; a missing source is said to be "not measured". Standard library only.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from edgemap.fileio import atomic_write_text
from edgemap.model_card import PRECISION_ORDER, ModelCardError, kind_of, read_card

REPO_ROOT = Path(__file__).resolve().parents[1]
BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"
NOT_MEASURED = "not measured"
STAGE_TITLES = {"pnp": "PnP only", "icp_sensor": "PnP + ICP on the sensor", "icp_backend": "PnP + ICP on the backend",
                "backend": "PnP + ICP fused on the backend"}
STAGE_ORDER = ("pnp", "icp_sensor", "icp_backend", "backend")
CONFIG_TITLES = {"online": "online (zoo segmentation + zoo keypoints)",
                 "gt-masks+zoo-keypoints": "recording's masks + zoo keypoints",
                 "gt-masks+gt-keypoints": "recording's masks + its 2D keypoints"}


class ResultsError(ValueError):
    pass


# ----------------------------------------------------------------------------- helpers

def shown(path: Path | str) -> str:
    """A path as the repository sees it (relative inside it)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(p)


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def num(x, digits: int) -> str:
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) and not isinstance(x, bool) else "-"


def dig(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ResultsError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise ResultsError(f"{path}: expected a JSON object")
    return data


def cpu(machine: dict | None) -> str:
    if not machine:
        return "not recorded"
    out = str(machine.get("cpu") or "unknown CPU")
    if machine.get("cores"):
        out += f", {machine['cores']} cores"
    if machine.get("intra_op_threads"):
        out += f", {machine['intra_op_threads']} thread(s)"
    return out


def latency(card: dict, key: str) -> str:
    v = dig(card, "latency", key, "median_ms")
    return f"{v:.1f} ms" if isinstance(v, (int, float)) else "-"


# ----------------------------------------------------------------------------- the zoo's cards

def load_cards(zoo: Path) -> dict[str, list[dict]]:
    """{"keypoints": [...], "segmentation": [...], "turn": [...]}: the zoo's cards by kind, each
    with its file name under "_file"."""
    out = {"keypoints": [], "segmentation": [], "turn": []}
    if not zoo.is_dir():
        return out
    for path in sorted(zoo.glob("*.json")):
        try:
            card = read_card(path)
        except ModelCardError as e:
            raise ResultsError(str(e)) from e
        if "model_file" not in card:
            continue
        card["_file"] = path.name
        kind = kind_of(card)
        if kind:
            out[kind].append(card)
    for cards in out.values():
        cards.sort(key=lambda c: (str(c.get("class", "")), PRECISION_ORDER.get(c.get("precision"), 3), c["model_file"]))
    return out


def _gate(card: dict, metric: str) -> str:
    """The INT8 gate's verdict as the card records it."""
    if card.get("precision") == "int8":
        g = dig(card, "quantization", "gate")
        if not g:
            return "-"
        flip = g.get("flip_test") or {}
        drops = " / ".join(f"-{x['drop_points']:.2f}" for x in (g, flip) if isinstance(x.get("drop_points"), (int, float)))
        return f"{'passed' if g.get('passed') else 'refused'}: {drops} points" + (" (plain / flip test)" if flip else "")
    if dig(card, "zoo", "int8", "published") is False:
        return "INT8 not published"
    return "-"


def keypoint_rows(cards: list[dict]) -> list[list[str]]:
    rows = []
    for c in cards:
        m = c.get("metrics") or {}
        flip = m.get("flip_test") or {}
        wo = m.get("without_turn_model") or {}
        without = (f"{num(wo.get('oks_ap'), 4)} / {num(dig(wo, 'flip_test', 'oks_ap'), 4)}" if wo else "-")
        ckpt = c.get("checkpoint_file") or "-"
        rows.append([f"`{c['model_file']}`", num(m.get("oks_ap"), 4), num(flip.get("oks_ap"), 4),
                     num(dig(flip, "upright", "oks_ap"), 4), without, _gate(c, "oks_ap"),
                     str(m.get("annotations", "-")), str(dig(c, "training_data", "image_count") or "-"),
                     latency(c, "batch_1"), latency(c, "batch_6"),
                     str(m.get("measured_on") or dig(c, "machine", "cpu") or "not recorded"), cpu(c.get("machine")),
                     f"`{ckpt}`" if ckpt != "-" else ckpt])
    return rows


def segmentation_rows(cards: list[dict]) -> list[list[str]]:
    rows = []
    for c in cards:
        m = c.get("metrics") or {}
        iou = m.get("IoU") or {}
        per = " / ".join(num(iou.get(k), 4) for k in ("chair", "table", "person"))
        sets = dig(c, "training_data", "sets") or []
        images = " + ".join(str(s.get("image_count")) for s in sets if s.get("image_count") is not None) or "-"
        ckpt = c.get("checkpoint_file") or "-"
        rows.append([f"`{c['model_file']}`", f"{c.get('input_width')}x{c.get('input_height')}", num(m.get("mIoU"), 4),
                     per, num(dig(m, "instances", "depth_grown", "box_AP"), 4), str(m.get("images", "-")),
                     _gate(c, "mIoU"), images, latency(c, "batch_1"), cpu(c.get("machine")),
                     f"`{ckpt}`" if ckpt != "-" else ckpt])
    return rows


def turn_rows(cards: list[dict]) -> list[list[str]]:
    rows = []
    for c in cards:
        m = c.get("metrics") or {}
        acc = " / ".join(num(m.get(k), 4) for k in ("accuracy", "upright_accuracy", "lying_accuracy"))
        rows.append([f"`{c['model_file']}`", acc, f"{m.get('upright_turned', '-')} of {m.get('upright', '-')}",
                     f"{m.get('lying_turned', '-')} of {m.get('lying', '-')}", num(m.get("min_prob", c.get("min_prob")), 2),
                     str(dig(c, "training_data", "train_annotations") or "-"), latency(c, "batch_1"),
                     cpu(c.get("machine"))])
    return rows


def zoo_section(zoo: Path, cards: dict[str, list[dict]]) -> list[str]:
    out = ["## The model zoo (`" + shown(zoo) + "`, model cards)", "",
           "Regenerate: `make export-jetson` (`python -m export.zoo`) or `make zoo RECIPE=...` writes the "
           "cards; `python -m export.zoo --remeasure-latency` re-times them on this machine. Accuracy on the "
           "validation split the card names (`metrics.split`), ground-truth boxes, `training.evaluate`; "
           "latency: onnxruntime CPU, median.", ""]
    if not any(cards.values()):
        return out + [f"{NOT_MEASURED}: no model cards in `{shown(zoo)}`.", ""]
    if cards["keypoints"]:
        split = sorted({str(dig(c, "metrics", "split")) for c in cards["keypoints"] if dig(c, "metrics", "split")})
        out += ["Keypoint networks (OKS AP; upright: objects within 20 degrees of upright; validation: "
                + ", ".join(f"`{s}`" for s in split) + "):", "",
                table(["model", "OKS AP", "flip test", "upright, flip test", "without turn model (plain / flip)",
                       "INT8 gate", "val annotations", "training images", "1 crop", "6 crops", "AP measured on",
                       "latency measured on", "checkpoint"], keypoint_rows(cards["keypoints"])), ""]
    else:
        out += [f"Keypoint networks: {NOT_MEASURED}.", ""]
    if cards["segmentation"]:
        out += ["Segmentation (mIoU over background, chair, table, person; box AP of the instances the runtime "
                "clusters and grows over the depth):", "",
                table(["model", "input", "mIoU", "IoU chair / table / person", "instance box AP", "val images",
                       "INT8 gate", "training images (per set)", "1 image", "measured on", "checkpoint"],
                      segmentation_rows(cards["segmentation"])), ""]
    else:
        out += [f"Segmentation: {NOT_MEASURED}.", ""]
    if cards["turn"]:
        out += ["Turn models (the quarter turn that sets a lying object upright before its keypoint crop):", "",
                table(["model", "accuracy: all / upright / lying", "upright objects turned", "lying objects turned",
                       "min_prob", "training crops", "1 crop", "measured on"], turn_rows(cards["turn"])), ""]
    return out


# ----------------------------------------------------------------------------- benchmarks.json

def parse_backend_output(text: str) -> list[list[str]]:
    """evaluation.bench_backend's printed table: sensors, objects, messages, ms/frame-set (the
    first four columns; --ros2 adds three)."""
    rows = []
    for line in (text or "").splitlines():
        parts = line.split()
        if len(parts) in (4, 7) and all(re.fullmatch(r"[0-9.]+", p) for p in parts):
            rows.append(parts[:4])
    return rows


def bench_section(path: Path, data: dict | None) -> list[str]:
    out = ["## Benchmarks (`" + shown(path) + "`)", "",
           "Regenerate: `make bench` (`python -m evaluation.bench`; `--only NAME` for one). Single runs: figures to "
           "plan with, not to promise; the edge and recording benchmarks run on one core.", ""]
    if data is None:
        return out + [f"{NOT_MEASURED}: no `{shown(path)}`.", ""]
    m = data.get("machine") or {}
    out += [f"Machine of the last run: {cpu(m)}" + (f", {m['memory_gib']} GiB" if m.get("memory_gib") else "")
            + (f"; {m['date']}" if m.get("date") else "") + (f", commit `{m['git_commit']}`" if m.get("git_commit") else "")
            + ".", ""]
    b = data.get("benchmarks") or {}

    def head(name: str, title: str) -> tuple[list[str], bool]:
        """The section's heading, machine and command; whether its figures can follow."""
        r = b.get(name)
        if r is None:
            return [f"### {title}", "", f"{NOT_MEASURED}.", ""], False
        where = dig(r, "machine", "cpu") or "not recorded"
        when = dig(r, "machine", "date")
        lines = [f"### {title}", "", f"Measured on {where}" + (f", {when}" if when else "") + "; command: `"
                 + str(r.get("command", "")).replace(str(REPO_ROOT) + "/", "") + "`.", ""]
        if r.get("status") != "ok":
            err = str(r.get("error", "")).strip().splitlines()
            return lines + [f"Failed: {err[-1] if err else 'no error recorded'}.", ""], False
        return lines, True

    # edge node stages
    lines, ok = head("edge", "Edge node stages (evaluation.bench_edge)")
    f = dig(b, "edge", "figures") or {}
    if ok and f.get("runs"):
        runs = f["runs"]
        cols = list(runs)
        stages = list(dict.fromkeys(s for r in runs.values() for s in r.get("stages_ms", {})))
        rows = [[s] + [num(runs[c].get("stages_ms", {}).get(s), 1) for c in cols] for s in stages]
        rows.append(["**whole frame**"] + [num(runs[c].get("total_ms"), 1) for c in cols])
        rows.append(["detections"] + [str(runs[c].get("detections", "-")) for c in cols])
        size = f.get("size") or ["?", "?"]
        lines += [f"CPU milliseconds per frame (median of {f.get('repeats', '?')}), {f.get('visible_objects', '?')} of "
                  f"{f.get('objects', '?')} objects visible, {size[0]}x{size[1]}; {f.get('frame', 'frame not recorded')}; "
                  "columns: keypoint source (a precision alone: the frame's masks with that zoo keypoint model; "
                  "`online`: the zoo's segmentation as the detector).", "", table(["stage"] + cols, rows), ""]
    out += lines
    # online edge over a recording
    lines, ok = head("recording", "Online edge over a recording (evaluation.bench_recording)")
    f = dig(b, "recording", "figures") or {}
    if ok and f.get("sequences"):
        seqs = f["sequences"]
        stages = list(dict.fromkeys(s for q in seqs for s in q.get("stages_ms", {})))
        rows = [[q.get("sequence", "?"), str(q.get("frames", "-")), num(q.get("ms_per_frame"), 1), str(q.get("poses", "-"))]
                + [num(q.get("stages_ms", {}).get(s), 1) for s in stages] for q in seqs]
        lines += [f"Every camera frame, the zoo's {f.get('precision', '')} networks, fastest of {f.get('passes', '?')} "
                  "passes; ms per camera frame:", "",
                  table(["sequence", "camera frames", "ms per frame", "poses"] + stages, rows), ""]
    out += lines
    # backend
    lines, ok = head("backend", "Backend scaling (evaluation.bench_backend)")
    rows = parse_backend_output(dig(b, "backend", "output") or "")
    if ok and rows:
        lines += ["Every sensor sees every object; ms per frame-set:", "",
                  table(["sensors", "objects", "messages", "ms per frame-set"], rows), ""]
    out += lines
    # latency
    lines, ok = head("latency", "Inference latency per model (export.latency)")
    models = dig(b, "latency", "figures", "models") or {}
    if ok and models:
        rows = [[f"`{Path(k).name}`"] + [num(dig(v, f"batch_{n}", "median_ms"), 1) for n in (1, 6)]
                for k, v in models.items()]
        lines += [f"onnxruntime, {cpu(dig(b, 'latency', 'figures', 'machine'))}; median ms:", "",
                  table(["model", "batch 1", "batch 6"], rows), ""]
    out += lines
    # training and render: their printed lines
    for name, title in (("training", "Training throughput (training.bench)"), ("render", "Render speed (scenegen.bench)")):
        lines, ok = head(name, title)
        text = [ln for ln in str(dig(b, name, "output") or "").splitlines() if ln.strip() and not ln.startswith("Error:")]
        if ok and text:
            note = str(dig(b, name, "note") or "").replace(str(REPO_ROOT) + "/", "")
            lines += ["```text", *text, "```"] + ([f"({note})"] if note else []) + [""]
        out += lines
    return out


# ----------------------------------------------------------------------------- the system report

def missed_totals(results: dict) -> dict[tuple[str, str], tuple[int, int, int]]:
    out = {}
    for key, v in (results.get("missed") or {}).items():
        config = key.split("|")[1]
        for stage in STAGE_ORDER:
            a, b, c = out.get((config, stage), (0, 0, 0))
            out[(config, stage)] = (a + (dig(v, "missed", stage) or 0), b + (dig(v, "gt", stage) or 0),
                                    c + (dig(v, "false", stage) or 0))
    return out


def pm(mean, std) -> str:
    return f"{mean:.2f} ± {std:.2f}" if isinstance(mean, (int, float)) and isinstance(std, (int, float)) else "-"


def report_command(results: dict, report_dir: Path) -> str:
    cmd = "python -m evaluation.evaluate " + " ".join(f"--source {s}" for s in results.get("sources", []))
    cmd += f" --out {shown(report_dir)}"
    precisions = {Path(p).stem.rsplit("_", 1)[-1] for c in results.get("configs", [])
                  for p in list((c.get("keypoints") or {}).values()) + ([c["segmenter"]] if c.get("segmenter") else [])}
    if len(precisions) == 1:
        cmd += f" --precision {precisions.pop()}"
    return cmd


def system_rows(results: dict) -> list[list[str]]:
    missed = missed_totals(results)
    configs = [c["name"] for c in results.get("configs", [])] or sorted({k.split("|")[0] for k in results.get("summary", {})})
    rows = []
    for config in configs:
        for stage in STAGE_ORDER:
            s = (results.get("summary") or {}).get(f"{config}|{stage}")
            if s is None:
                continue
            m = missed.get((config, stage))
            rows.append([config, STAGE_TITLES[stage], str(s.get("n", "-")), f"{m[0]} / {m[1]}" if m else "-",
                         str(m[2]) if m else "-", pm(s.get("t_mean_cm"), s.get("t_std_cm")),
                         pm(s.get("r_mean_deg"), s.get("r_std_deg"))])
    return rows


def report_section(path: Path, results: dict | None) -> list[str]:
    report_dir = path.parent
    out = ["## The system (`" + shown(path) + "`)", ""]
    if results is None:
        return out + ["Regenerate: `python -m evaluation.evaluate --source SEQ ... --out " + shown(report_dir) + "`.", "",
                      f"{NOT_MEASURED}: no `{shown(path)}`.", ""]
    machine = results.get("machine")
    out += ["Regenerate: `" + report_command(results, report_dir) + "` (docs/evaluation.md says how the held-out "
            "recordings are rendered). Machine: " + (cpu(machine) if machine else "not recorded in results.json") + ".",
            "", "Backend: " + str(results.get("backend", "?")) + "; a pose counts within "
            f"{results.get('pose_gate_m', 0.5)} m of its object's ground truth; *missed / GT*: visible ground-truth "
            "objects without such a pose (backend: object-frames); *false*: poses that matched no object; "
            "errors mean ± std.", "",
            table(["input", "stage", "poses", "missed / GT", "false", "translation (cm)", "rotation (deg)"],
                  system_rows(results)), ""]
    tracking = results.get("tracking") or {}
    if tracking:
        rows = [[k.split("|")[0], k.split("|")[1], num(t.get("mota"), 3), str(t.get("num_switches", "-")),
                 str(t.get("num_misses", "-")), str(t.get("num_false_positives", "-")), str(t.get("num_objects", "-"))]
                for k, t in tracking.items()]
        out += ["Tracking (motmetrics, 0.3 m gate):", "",
                table(["sequence", "input", "MOTA", "ID switches", "misses", "false positives", "GT objects"], rows), ""]
    static = results.get("static_map") or {}
    if static:
        rows = [[*k.split("|", 1), str(m.get("voxels", "-")), num(m.get("precision"), 3), num(m.get("recall"), 3),
                 num(m.get("floor_recall"), 3), num(m.get("floor_precision"), 3), str(m.get("ghosts", "-")),
                 str(m.get("object_voxels", "-"))] for k, m in static.items()]
        out += ["Static map (evaluation.staticmap, within 10 cm of what the cameras see of the static scene):", "",
                table(["sequence", "input", "voxels", "precision", "recall", "floor labelled floor",
                       "floor labels on the floor", "ghosts", "object voxels"], rows), ""]
    for n in results.get("notes") or []:
        out += [f"Note: {n}", ""]
    return out


# ----------------------------------------------------------------------------- README summary

def _kp_summary(cards: list[dict]) -> tuple[str, str]:
    parts, machines = [], []
    for cls in sorted({c.get("class") for c in cards}):
        by = {c.get("precision"): c for c in cards if c.get("class") == cls}
        bits, where = [], []
        for prec in ("fp32", "int8"):
            c = by.get(prec)
            if c is None:
                continue
            m = c.get("metrics") or {}
            bits.append(f"{prec.upper()} {num(m.get('oks_ap'), 4)} (flip test {num(dig(m, 'flip_test', 'oks_ap'), 4)})")
            where.append(str(m.get("measured_on") or dig(c, "machine", "cpu") or "not recorded"))
        if bits:
            ann = dig(by.get("fp32") or next(iter(by.values())), "metrics", "annotations")
            parts.append(f"{cls}: " + ", ".join(bits) + (f" on {ann} val crops" if ann else ""))
            machines.append(f"{cls}: " + ", ".join(dict.fromkeys(where)))
    return "; ".join(parts) or NOT_MEASURED, "; ".join(machines) or "-"


def _seg_summary(cards: list[dict]) -> tuple[str, str]:
    by = {c.get("precision"): c for c in cards}
    bits = [f"{p.upper()} mIoU {num(dig(by[p], 'metrics', 'mIoU'), 4)}" for p in ("fp32", "int8") if p in by]
    c = by.get("fp32") or (cards[0] if cards else None)
    if c is None:
        return NOT_MEASURED, "-"
    ap = dig(c, "metrics", "instances", "depth_grown", "box_AP")
    text = ", ".join(bits) + (f"; instance box AP {num(ap, 4)}" if ap is not None else "")
    return text + f" ({dig(c, 'metrics', 'images')} val images)", str(dig(c, "machine", "cpu") or "not recorded")


def _system_summary(results: dict | None, configs: tuple[str, ...]) -> str:
    if results is None:
        return NOT_MEASURED
    missed = missed_totals(results)
    bits = []
    for config in configs:
        s = (results.get("summary") or {}).get(f"{config}|backend")
        if s is None:
            continue
        m = missed.get((config, "backend"), (0, 0, 0))
        bits.append(f"{CONFIG_TITLES.get(config, config)}: {s['n']} of {m[1]} object-frames fused, {m[2]} false, "
                    f"{pm(s.get('t_mean_cm'), s.get('t_std_cm'))} cm / {pm(s.get('r_mean_deg'), s.get('r_std_deg'))} deg")
    return "; ".join(bits) or NOT_MEASURED


def _static_map_summary(results: dict | None, config: str = "online") -> str:
    """The static maps of one input configuration: the range of each figure over the recordings."""
    maps = [m for k, m in ((results or {}).get("static_map") or {}).items() if k.split("|")[-1] == config]
    if not maps:
        return NOT_MEASURED

    def span(key):
        v = [m[key] for m in maps if isinstance(m.get(key), (int, float))]
        return "-" if not v else f"{min(v):.2f}" if round(min(v), 2) == round(max(v), 2) else f"{min(v):.2f}-{max(v):.2f}"

    return (f"{CONFIG_TITLES.get(config, config)}, {len(maps)} recordings: precision {span('precision')}, "
            f"recall {span('recall')}, floor labelled floor {span('floor_recall')}, "
            f"{sum(int(m.get('ghosts', 0)) for m in maps)} ghost and "
            f"{sum(int(m.get('object_voxels', 0)) for m in maps)} object voxels")


def _edge_summary(bench: dict | None) -> tuple[str, str]:
    b = (bench or {}).get("benchmarks") or {}
    bits, where = [], []
    f = dig(b, "edge", "figures") or {}
    runs = f.get("runs") if dig(b, "edge", "status") == "ok" else None
    if runs:
        size = f.get("size") or ["?", "?"]
        for col, what in (("fp32", "with the frame's masks"), ("online fp32 seg + fp32", "online")):
            if col in runs:
                bits.append(f"{num(runs[col].get('total_ms'), 1)} ms {what} ({runs[col].get('detections', '?')} poses)")
        if bits:
            bits[-1] += f" per {size[0]}x{size[1]} frame of {f.get('objects', '?')} objects"
            where.append(str(dig(b, "edge", "machine", "cpu") or "not recorded"))
    seqs = dig(b, "recording", "figures", "sequences") if dig(b, "recording", "status") == "ok" else None
    for q in seqs or []:
        bits.append(f"{num(q.get('ms_per_frame'), 1)} ms per camera frame online over {q.get('sequence')} "
                    f"({q.get('frames')} frames, {q.get('poses')} poses)")
        where.append(str(dig(b, "recording", "machine", "cpu") or "not recorded"))
    return ("; ".join(bits) + ("; one core" if bits else "")) or NOT_MEASURED, ", ".join(dict.fromkeys(where)) or "-"


def _backend_summary(bench: dict | None) -> tuple[str, str]:
    b = (bench or {}).get("benchmarks") or {}
    if dig(b, "backend", "status") != "ok":
        return NOT_MEASURED, "-"
    rows = parse_backend_output(dig(b, "backend", "output") or "")
    if not rows:
        return NOT_MEASURED, "-"
    text = ", ".join(f"{s} sensors x {o} objects {ms} ms" for s, o, _, ms in rows) + " per frame-set"
    return text, str(dig(b, "backend", "machine", "cpu") or "not recorded")


def readme_table(zoo: Path, cards: dict, bench_path: Path, bench: dict | None, report_path: Path,
                 results: dict | None, results_md: Path, readme: Path) -> str:
    kp, kp_m = _kp_summary(cards["keypoints"])
    seg, seg_m = _seg_summary(cards["segmentation"])
    edge, edge_m = _edge_summary(bench)
    be, be_m = _backend_summary(bench)
    sys_machine = (cpu(results.get("machine")) if results and results.get("machine") else
                   "not recorded" if results else "-")
    rows = [["zoo keypoints (OKS AP)", kp, kp_m, f"cards in `{shown(zoo)}`"],
            ["segmentation", seg, seg_m, f"cards in `{shown(zoo)}`"],
            ["system, online", _system_summary(results, ("online",)), sys_machine, f"`{shown(report_path)}`"],
            ["system, ground truth in the loop", _system_summary(results, ("gt-masks+zoo-keypoints", "gt-masks+gt-keypoints")),
             sys_machine, f"`{shown(report_path)}`"],
            ["static map", _static_map_summary(results), sys_machine, f"`{shown(report_path)}`"],
            ["edge latency", edge, edge_m, f"`{shown(bench_path)}`"],
            ["backend latency", be, be_m, f"`{shown(bench_path)}`"]]
    return "\n".join([table(["stage", "result", "measured on", "from"], rows), "",
                      f"Every table with its command and machine: [{shown(results_md)}]"
                      f"({os.path.relpath(results_md.resolve(), readme.resolve().parent)}); "
                      "regenerate with `make results`."])


def update_readme(readme: Path, block: str) -> None:
    text = readme.read_text()
    i, j = text.find(BEGIN), text.find(END)
    if i < 0 or j < i:
        raise ResultsError(f"{readme}: no '{BEGIN}' ... '{END}' markers to write the results table between")
    new = text[:i + len(BEGIN)] + "\n" + block.rstrip("\n") + "\n" + text[j:]
    if new != text:
        atomic_write_text(readme, new)


# ----------------------------------------------------------------------------- main

def build(zoo: Path, bench_path: Path, report: Path, out: Path, readme: Path | None) -> str:
    report_path = report / "results.json" if report.is_dir() or report.suffix != ".json" else report
    cards = load_cards(zoo)
    bench = read_json(bench_path)
    results = read_json(report_path)
    lines = ["# Results", "",
             "Written by `make results` (`python -m evaluation.results`) from the files that hold the figures; "
             "do not edit by hand. Each section names its source, the command that regenerates it and the "
             "machine it was measured on. What each figure means: docs/export.md (cards), "
             "docs/benchmarks.md, docs/evaluation.md (the system report).", ""]
    lines += zoo_section(zoo, cards) + report_section(report_path, results) + bench_section(bench_path, bench)
    text = "\n".join(lines).rstrip("\n") + "\n"
    atomic_write_text(out, text)
    if readme is not None:
        update_readme(readme, readme_table(zoo, cards, bench_path, bench, report_path, results, out, readme))
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.results", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--zoo", type=Path, default=REPO_ROOT / "assets" / "zoo", help="zoo folder with the model cards")
    p.add_argument("--bench", type=Path, default=REPO_ROOT / "docs" / "benchmarks.json", help="what make bench recorded")
    p.add_argument("--report", type=Path, default=REPO_ROOT / "docs" / "report",
                   help="the system report's folder (or its results.json)")
    p.add_argument("--out", type=Path, default=REPO_ROOT / "docs" / "results.md")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--readme", type=Path, default=REPO_ROOT / "README.md",
                   help="README whose results section (between the markers) is rewritten")
    g.add_argument("--no-readme", dest="readme", action="store_const", const=None)
    args = p.parse_args(argv)
    try:
        build(args.zoo, args.bench, args.report, args.out, args.readme)
    except (ResultsError, OSError) as e:
        print(f"evaluation.results: error: {e}", file=sys.stderr)
        return 2
    print(f"results: wrote {shown(args.out)}" + (f" and the results section of {shown(args.readme)}" if args.readme else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
