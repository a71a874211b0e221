"""`make demo`: the online system on the short committed recording, with the project's zoo.

    python -m evaluation.demo [--source SEQ] [--object DIR ...] [--zoo DIR] [--out out/demo]
        [--max-frames N] [--online]

Runs `runtime launch` (one edge process per camera and the backend, over zenoh on loopback)
on the committed recording assets/recordings/demo/ (docs/recordings.md) with the zoo's
networks (assets/zoo/: segmentation, keypoints, turn models): the system a camera would run.
For comparison it then runs the same recording with the recording's masks (zoo keypoints), and
with its masks and 2D keypoints (the upper bound of the keypoint stage); --online runs the
online system alone. It evaluates the tracks against the ground truth (evaluation.evaluate) and
writes into --out: map .rrd (open with `rerun FILE.rrd`), an overlay picture, report.md and
TRACKS.jsonl. --max-frames N plays only the first N frames, with the backend in-process
(runtime launch always plays whole recordings). A zoo without the networks stops the demo
with the name of what is missing.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from edgemap.config import REPO_ROOT

DEMO_RECORDING = REPO_ROOT / "assets" / "recordings" / "demo"


def default_source() -> tuple[Path, list[str], str]:
    """(recording, object folders, description): the committed demo recording, whose object
    folders lie inside it (object/<name>/)."""
    return DEMO_RECORDING, [], f"committed demo recording {DEMO_RECORDING}"


def clear_previous(out: Path) -> None:
    """Remove what an earlier demo wrote into `out` (and only that), so the folder shows this
    run alone: a mix of old and new overlays or maps would mislead."""
    patterns = ("map_*.rrd", "tracks_*.jsonl", "tracks_*.mcap", "tracks_*.calibration.json", "tracks_*.config.yaml",
                "report.md", "results.json", "images/overlay_*.png", "images/pose_errors.png")
    for pattern in patterns:
        for p in out.glob(pattern):
            p.unlink()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", default=None, help="BEHAVE sequence or root (default: the demo recording)")
    p.add_argument("--object", dest="objects", action="append", default=[], metavar="DIR")
    p.add_argument("--zoo", default=str(REPO_ROOT / "assets" / "zoo"), help="model zoo folder")
    p.add_argument("--out", type=Path, default=REPO_ROOT / "out" / "demo")
    p.add_argument("--max-frames", type=int, default=None,
                   help="first N frames only (backend in-process instead of runtime launch)")
    p.add_argument("--online", action="store_true",
                   help="the online system alone, without the ground-truth comparison rows")
    args = p.parse_args(argv)

    from evaluation import evaluate
    from evaluation.report import pose_table_text

    t0 = time.monotonic()
    if args.source:
        source, objects, what = Path(args.source), args.objects, f"recording {args.source}"
    else:
        source, objects, what = default_source()
        objects = args.objects or objects
    kp, seg = evaluate.zoo_models(Path(args.zoo))
    if seg is None or not kp:
        missing = "segmentation model (segmentation_<precision>.onnx)" if seg is None else \
            "keypoint models (keypoints_<class>_<precision>.onnx)"
        print(f"demo: error: zoo {args.zoo}: no {missing} with its card; build one with "
              "`make zoo RECIPE=smoke` and pass --zoo DIR", file=sys.stderr)
        return 2
    backend = "inprocess" if args.max_frames else "launch"
    print(f"demo: {what}")
    print(f"demo: online system: segmentation {Path(seg).name}, keypoints "
          f"{', '.join(f'{c}: {Path(m).name}' for c, m in sorted(kp.items()))}, no ground truth in the loop"
          + ("" if args.online else "; then the recording's masks and keypoints as comparison rows"))
    print(f"demo: runtime {'launch (edge processes + backend over zenoh)' if backend == 'launch' else 'in-process'}"
          + (f", first {args.max_frames} frames" if args.max_frames else ""), flush=True)
    out = args.out
    clear_previous(out)
    try:
        res = evaluate.evaluate([str(source)], objects, out, args.zoo, "online" if args.online else None,
                                backend, args.max_frames, rrd_dir=out, overlays=1)
    except (evaluate.EvaluationError, ValueError, FileNotFoundError) as e:
        print(f"demo: error: {e}", file=sys.stderr)
        return 2
    configs = [c["name"] for c in res["configs"]]
    shown = configs[0]  # the online system
    print()
    print(pose_table_text(res))
    print()
    for key, t in res["tracking"].items():
        if key.endswith("|" + shown):
            print(f"tracking {key.split('|')[0]}: MOTA {t['mota']:.2f}, {t['num_switches']} identity switches, "
                  f"{t['num_fragmentations']} fragmentations over {t['num_frames']} frame-sets")
    for key, b in res["bandwidth"].items():
        if key.endswith("|" + shown) and b["object_messages"]:
            print(f"bandwidth: {b['object_message_bytes'] // b['object_messages']} B per object message, "
                  f"{(b['frame_packet_bytes'] + b['segment_packet_bytes']) / max(1, b['frame_packets']):.0f} B per "
                  "camera frame with segments")
    print()
    print(f"demo: finished in {time.monotonic() - t0:.0f} s. Outputs in {out}/:")
    for r in res["rrd"]:
        print(f"  map (rerun):    {r}    (view: rerun {r})")
    for o in res["overlays"]:
        print(f"  overlay:        {out / o}")
    print(f"  report:         {out / 'report.md'}")
    for t in res["tracks"].values():
        print(f"  tracks:         {t}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
