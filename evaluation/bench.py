"""`make bench`: every benchmark of the project, each as a subprocess, recorded with the machine.

    python -m evaluation.bench [--only render training latency edge backend staticmap recording soak] [--full]
        [--zoo assets/zoo] [--timeout 600] [--md docs/benchmarks.md] [--json docs/benchmarks.json]

| name | module | what |
|---|---|---|
| render | scenegen.bench | useful crops per core-hour of the dataset generator, whole frames against the crop mode, and seconds per image (Blender Cycles, 480x360 scenes, one render thread) |
| training | training.bench | training throughput, crops/s (real loader and in-memory batches; on make dataset's chair set, or a tiny one rendered for it) |
| latency | export.latency | ONNX Runtime latency per precision of the zoo's models, 1 thread |
| edge | evaluation.bench_edge | per-stage time of the edge node, six objects, one core |
| backend | evaluation.bench_backend | backend CPU time per frame-set against sensors and objects, one core (plot: images/backend_scaling.png beside --md) |
| staticmap | evaluation.bench_staticmap | the static map: edge view time and bytes, backend time per view and frame-set, one core |
| recording | evaluation.bench_recording | the online edge (zoo models) per camera frame over the demo recording, per stage, one core |
| soak | evaluation.bench_soak | the backend over zenoh for two minutes: 16 sensors at 10 Hz, 1 % garbage; memory at start and end, packets per second |

Defaults are small (the whole run within about 15 minutes on a 2-core machine); --full uses
each module's own, bigger defaults. A benchmark whose module is missing, fails or runs past
--timeout is recorded as failed with its error, never skipped in silence. The figures go to
docs/benchmarks.json (machine-readable, merged with the benchmarks not run this time) and
docs/benchmarks.md (rewritten atomically from it, one section per benchmark), each with the
machine's description: CPU model, cores, memory, Python, package versions, date, git commit.
Everything in the old docs/benchmarks.md from the line NOTES_MARKER on (notes written by hand:
measurements of earlier runs, back-to-back comparisons) is kept, after the new sections.
"""
from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from edgemap.config import REPO_ROOT
from edgemap.fileio import atomic_write_text

PACKAGES = ("numpy", "scipy", "opencv-python-headless", "onnx", "onnxruntime", "torch", "torchvision", "bpy",
            "trimesh", "pyrender", "eclipse-zenoh", "rerun-sdk", "motmetrics")
ORDER = ("render", "training", "latency", "edge", "backend", "staticmap", "recording", "soak")
NOTES_MARKER = "<!-- notes: everything below is written by hand; make bench keeps it as it is -->"
DEMO_RECORDING = REPO_ROOT / "assets" / "recordings" / "demo"
BACKEND_PLOT = Path("images") / "backend_scaling.png"  # the backend benchmark's plot, beside the --md file
TITLES = {"render": "Render speed (scenegen.bench)", "training": "Training throughput (training.bench)",
          "latency": "Inference latency per precision (export.latency)",
          "edge": "Edge node stages (evaluation.bench_edge)", "backend": "Backend scaling (evaluation.bench_backend)",
          "staticmap": "Static map (evaluation.bench_staticmap)",
          "recording": "Online edge over a recording (evaluation.bench_recording)",
          "soak": "Backend soak over zenoh (evaluation.bench_soak)"}


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what platform reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2 ** 20, 1)
    except OSError:
        pass
    return None


def git_commit() -> str:
    """HEAD's commit, with "+changes" when the working tree differs from it (read-only)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO_ROOT, capture_output=True, text=True,
                               timeout=10).stdout.strip()
        return (head or "unknown") + (" +changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def machine() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = version(p)
        except PackageNotFoundError:
            versions[p] = None
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "memory_gib": memory_gib(), "platform": platform.platform(),
            "python": platform.python_version(), "packages": versions,
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "git_commit": git_commit()}


def zoo_onnx(zoo: Path) -> list[str]:
    return sorted(str(p) for p in Path(zoo).glob("*.onnx")) if Path(zoo).is_dir() else []


def commands(full: bool, zoo: Path, tmp: Path, md: Path | None = None) -> dict[str, tuple[str, list[str], Path | None]]:
    """name -> (module, arguments, JSON file the module writes or None). `md`: the markdown
    file, beside which figures go (images/)."""
    small = not full
    lat = zoo_onnx(zoo)
    return {
        "render": ("scenegen.bench", ["--scenes", "1" if small else "3", "--crop-max-zoom", "1",
                                      "--set", "scene.width=480", "--set", "scene.height=360"]
                   + (["--set", "scene.frames=2"] if small else []) + ["--json", str(tmp / "render.json")],
                   tmp / "render.json"),
        "training": ("training.bench", (["--steps", "5", "--warmup", "1", "--workers", "0"] if small else [])
                     + ["--out", str(tmp / "training.json")], tmp / "training.json"),
        "latency": ("export.latency", lat + (["--runs", "20", "--warmup", "3"] if small else [])
                    + ["--batch-sizes", "1", "6", "--threads", "1", "--json", str(tmp / "latency.json")],
                    tmp / "latency.json"),
        "edge": ("evaluation.bench_edge", (["--repeats", "8"] if small else ["--repeats", "30"])
                 + ["--zoo", str(zoo), "--json", str(tmp / "edge.json")], tmp / "edge.json"),
        "backend": ("evaluation.bench_backend", (["--sensors", "4", "16", "64", "--objects", "100", "--frames", "4", "--ros2"]
                    if small else ["--sensors", "4", "8", "16", "32", "64", "128", "256", "--objects", "10", "100"])
                    + ["--json", str(tmp / "backend.json")]
                    + (["--plot", str(Path(md).parent / BACKEND_PLOT)] if md else []), tmp / "backend.json"),
        "staticmap": ("evaluation.bench_staticmap", [str(DEMO_RECORDING), "--passes", "2" if small else "5",
                                                  "--json", str(tmp / "staticmap.json")], tmp / "staticmap.json"),
        "recording": ("evaluation.bench_recording", [str(DEMO_RECORDING), "--zoo", str(zoo), "--passes", "2" if small else "5",
                                                  "--json", str(tmp / "recording.json")], tmp / "recording.json"),
        "soak": ("evaluation.bench_soak", ["--seconds", "120" if small else "600", "--json", str(tmp / "soak.json")],
                 tmp / "soak.json"),
    }


TRAIN_DATA = REPO_ROOT / "cache" / "datasets" / "chair"  # configs/train.yaml's data.root for the chair (make dataset)


def training_data(tmp: Path, timeout: float) -> tuple[list[str], str]:
    """(extra training.bench arguments, a note): the chair dataset `make dataset` writes when it
    is there, else a tiny one rendered now with the project's generator (8 + 4 images at
    320x240, about 30 s here), so the benchmark runs on a fresh clone too."""
    if all((TRAIN_DATA / "annotations" / f"{s}.json").is_file() for s in ("train", "val")):
        return [], ""
    out = tmp / "bench_chair"
    cmd = [sys.executable, "-m", "scenegen.dataset", "render", "--class", "chair", "--size", "8", "--split", "both",
           "--out", str(out), "--merge", "--set", "scene.width=320", "--set", "scene.height=240"]
    p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"no dataset at {TRAIN_DATA} and rendering a tiny one failed: {_tail(p.stderr or p.stdout, 2000)}")
    return (["--set", f"data.root={out}"],
            f"no dataset at {TRAIN_DATA} (make dataset): timed on 8 + 4 images rendered for the benchmark at 320x240")


def run_one(name: str, module: str, args: list[str], json_path: Path | None, timeout: float) -> dict:
    """One benchmark as a subprocess (one thread for the libraries where the module does not
    choose, so figures compare across runs); its status, output and figures."""
    cmd = [sys.executable, "-m", module, *args]
    rec = {"name": name, "module": module, "command": " ".join(cmd), "status": "failed", "seconds": None}
    if importlib.util.find_spec(module.split(".")[0]) is None or importlib.util.find_spec(module) is None:
        rec["error"] = f"module {module} is missing"
        return rec
    if name == "latency" and not any(a.endswith(".onnx") for a in args):
        rec["error"] = "no ONNX models in the zoo to time (build it with make export-jetson)"
        return rec
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if name in ("edge", "recording", "staticmap", "backend"):
        env["OMP_NUM_THREADS"] = "1"
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired as e:
        rec["seconds"] = round(time.monotonic() - t0, 1)
        rec["error"] = f"ran past the {timeout:.0f} s timeout"
        rec["output"] = _tail((e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or ""))
        return rec
    rec["seconds"] = round(time.monotonic() - t0, 1)
    rec["returncode"] = p.returncode
    rec["output"] = _tail(p.stdout)
    if p.returncode != 0:
        rec["error"] = _tail(p.stderr or p.stdout, 3000) or f"exit code {p.returncode}"
        return rec
    rec["status"] = "ok"
    if json_path is not None and json_path.is_file():
        try:
            rec["figures"] = json.loads(json_path.read_text())
        except json.JSONDecodeError as e:
            rec["figures_error"] = f"{json_path}: not valid JSON ({e})"
    return rec


def _tail(text: str, n: int = 6000) -> str:
    text = text or ""
    return text if len(text) <= n else "...\n" + text[-n:]


def write_markdown(path: Path, data: dict) -> Path:
    m = data["machine"]
    pk = ", ".join(f"{k} {v}" for k, v in m["packages"].items() if v)
    out = ["# Benchmarks", "",
           "Written by `make bench` (`python -m evaluation.bench`); rerun it to refresh. Figures are single "
           "runs on the machine below: use them to plan, not to promise.", "",
           f"- Machine (last run): {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB, {m['platform']}",
           f"- Python {m['python']}; {pk}", f"- Date {m['date']}, git commit `{m['git_commit']}`", ""]
    for name in ORDER:
        r = data["benchmarks"].get(name)
        if r is None:
            continue
        out += [f"## {TITLES[name]}", "", f"- status: **{r['status']}**"
                + (f", {r['seconds']} s" if r.get("seconds") is not None else "")
                + (f", run {r['machine']['date']} at `{r['machine']['git_commit']}`" if r.get("machine") else ""),
                f"- command: `{r['command']}`"] + ([f"- note: {r['note']}"] if r.get("note") else [])
        if r["status"] != "ok":
            out += ["- error:", "", "```text", r.get("error", "").strip(), "```"]
        if name == "edge" and r.get("figures", {}).get("runs"):
            from evaluation.bench_edge import format_table

            f = r["figures"]
            out += ["", f"CPU milliseconds per frame (median of {f['repeats']}), {f['visible_objects']} of {f['objects']} "
                    f"objects visible, {f['size'][0]}x{f['size'][1]}, one core; columns: keypoint source.", "",
                    format_table(f)] + ([f"", f"*{f['note']}*"] if f.get("note") else [])
        if r.get("output", "").strip():
            out += ["", "```text", r["output"].rstrip(), "```"]
        if name == "backend" and r["status"] == "ok" and (Path(path).parent / BACKEND_PLOT).is_file():
            out += ["", f"CPU ms per frame-set (median), one core: ![backend cost against sensors]({BACKEND_PLOT.as_posix()})"]
        out.append("")
    notes = _notes(path)
    if notes:
        out += [notes.rstrip("\n")]
    return atomic_write_text(path, "\n".join(out) + "\n")


def _notes(path: Path) -> str:
    """The hand-written part of an existing benchmarks file: from NOTES_MARKER to the end."""
    if not path.is_file():
        return ""
    text = path.read_text()
    i = text.find(NOTES_MARKER)
    return text[i:] if i >= 0 else ""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="+", choices=ORDER, default=list(ORDER))
    p.add_argument("--full", action="store_true", help="the modules' own (bigger) default sizes")
    p.add_argument("--zoo", type=Path, default=REPO_ROOT / "assets" / "zoo")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per benchmark")
    p.add_argument("--md", type=Path, default=REPO_ROOT / "docs" / "benchmarks.md")
    p.add_argument("--json", type=Path, default=REPO_ROOT / "docs" / "benchmarks.json")
    args = p.parse_args(argv)
    mach = machine()
    data = {"machine": mach, "benchmarks": {}}
    if args.json.is_file():  # keep the benchmarks not run this time
        try:
            data["benchmarks"] = json.loads(args.json.read_text()).get("benchmarks", {})
        except json.JSONDecodeError:
            print(f"bench: {args.json} is not valid JSON; starting it afresh", file=sys.stderr)
    failed = []
    with tempfile.TemporaryDirectory(prefix="edgemap_bench_") as tmp:
        cmds = commands(args.full, args.zoo, Path(tmp), args.md)
        for name in [n for n in ORDER if n in args.only]:
            module, a, js = cmds[name]
            print(f"bench: {name} ({module}) ...", flush=True)
            note, rec = "", None
            if name == "training":  # needs a dataset: make dataset's, or a tiny one rendered now
                try:
                    extra, note = training_data(Path(tmp), args.timeout)
                    a = a + extra
                except (RuntimeError, subprocess.TimeoutExpired) as e:
                    rec = {"name": name, "module": module, "command": "", "status": "failed", "seconds": None,
                           "error": str(e)}
            if rec is None:
                rec = run_one(name, module, a, js, args.timeout)
            if note:
                rec["note"] = note
            rec["machine"] = {"date": mach["date"], "git_commit": mach["git_commit"], "cpu": mach["cpu"]}
            data["benchmarks"][name] = rec
            print(f"bench: {name}: {rec['status']}" + (f" in {rec['seconds']} s" if rec.get("seconds") else "")
                  + (f": {rec['error'].strip().splitlines()[-1]}" if rec.get("error") else ""), flush=True)
            if rec["status"] != "ok":
                failed.append(name)
            # Written after every benchmark, so a long run that is stopped keeps what it measured.
            atomic_write_text(args.json, json.dumps(data, indent=1) + "\n")
            write_markdown(args.md, data)
    print(f"bench: wrote {args.md} and {args.json}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
