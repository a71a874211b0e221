"""Run a recipe's stages in order: skip the complete ones, resume the cut one, show an ETA.

Stage markers live in <work>/stages/: `<stage>.started` (the stage's digest, written before its
command runs) and `<stage>.done` (digest, wall time, machine, written atomically after the
command exits 0). A stage's digest covers its command and the digests of the stages it reads,
so a changed recipe redoes exactly the stages it changes and those after them. A stage that
was started with the same digest and never finished resumes (the renderers skip finished
scenes, the trainers continue from their last.pt); one started with another digest has its
output folder moved aside first, so an old run never continues under a new recipe.
`<work>/provenance.json` collects the done markers for the export's model cards.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from pipeline.recipe import RecipeError, Stage, build_stages, load_recipe, resolve
from edgemap.config import REPO_ROOT
from edgemap.fileio import atomic_write_text


PRIOR_MIN = 10.0


def machine() -> str:
    """The CPU model and core count, for the record of what a stage cost."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores"


def digests(stages: list[Stage]) -> dict[str, str]:
    out: dict[str, str] = {}
    for st in stages:
        h = hashlib.sha256(json.dumps(st.cmd).encode())
        for name in st.after:
            h.update(out.get(name, "").encode())
        out[st.name] = h.hexdigest()[:16]
    return out


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def status(st: Stage, digest: str, markers: Path) -> str:
    """done, resume (cut with the same digest), stale (started under another digest) or new."""
    done = _read(markers / f"{st.name}.done")
    if done and done.get("digest") == digest:
        return "done"
    started = _read(markers / f"{st.name}.started")
    if started and started.get("digest") == digest:
        return "resume"
    return "stale" if (started or done) and st.output.exists() else "new"


def _clock(minutes: float) -> str:
    return time.strftime("%H:%M", time.localtime(time.time() + 60 * minutes))


def plan_table(stages: list[Stage], states: dict[str, str]) -> str:
    rows = [f"  {'stage':<22} {'state':<7} {'expected':>9}  output"]
    for st in stages:
        rows.append(f"  {st.name:<22} {states[st.name]:<7} {st.expect_min:>6.1f} min  {st.output}")
    return "\n".join(rows)


def write_provenance(work: Path, recipe: dict, markers: Path) -> Path:
    stages = {p.stem: _read(p) for p in sorted(markers.glob("*.done"))}
    doc = {"recipe": recipe["name"], "recipe_file": recipe["_path"], "recipe_sha256": recipe["_sha256"],
           "stages": {k: v for k, v in stages.items() if v}}
    return atomic_write_text(work / "provenance.json", json.dumps(doc, indent=1) + "\n")


def run_recipe(name: str, zoo: Path, base_zoo: Path | None = None, dry_run: bool = False,
               until: str | None = None) -> int:
    recipe = load_recipe(name)
    work = resolve(recipe["work"])
    stages = build_stages(recipe, zoo, base_zoo)
    if until is not None:
        names = [s.name for s in stages]
        if until not in names:
            raise RecipeError(f"--until {until}: no such stage (stages: {', '.join(names)})")
        stages = stages[:names.index(until) + 1]
    print(f"recipe {recipe['name']} ({recipe['_path']}): {len(stages)} stages, work folder {work}, zoo {zoo}")
    if dry_run:
        print(plan_table(stages, states(stages, work / "stages")))
        for st in stages:
            print(f"\n# {st.name}\n{st.shell()}")
        return 0
    code = run_stages(stages, work / "stages", lambda: write_provenance(work, recipe, work / "stages"))
    if code == 0:
        print(f"recipe {recipe['name']}: zoo in {zoo}" + (f" (stages up to {until})" if until else ""))
    else:
        print(f"recipe {recipe['name']}: run the same command again to resume", file=sys.stderr)
    return code


def states(stages: list[Stage], markers: Path) -> dict[str, str]:
    dig = digests(stages)
    return {st.name: status(st, dig[st.name], markers) for st in stages}


OUT_OF_TIME = 124  # run_stages' code when the deadline cut a stage (the timeout(1) convention)


def run_command(cmd: list[str], deadline: float | None = None, log: Path | None = None) -> int:
    """Run one stage's command in the repository: its exit code, or OUT_OF_TIME when
    time.monotonic() passed `deadline` first (the command and its children are then stopped:
    SIGTERM, SIGKILL after 15 s; a stage stopped so resumes like any cut one). log: also copy
    its output (stdout and stderr) into this file."""
    if deadline is None and log is None:
        return subprocess.run(cmd, cwd=REPO_ROOT).returncode
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, start_new_session=deadline is not None,
                            stdout=subprocess.PIPE if log else None, stderr=subprocess.STDOUT if log else None)
    copier = None
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        copier = threading.Thread(target=_tee, args=(proc.stdout, log), daemon=True)
        copier.start()
    try:
        code = proc.wait(timeout=None if deadline is None else max(0.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        _stop(proc)
        code = OUT_OF_TIME
    if copier is not None:
        copier.join(timeout=30)
    return code


def _tee(stream, log: Path) -> None:
    """Copy a child's output to this process's stdout and to `log` as it comes (progress bars too)."""
    with open(log, "ab") as f:
        for chunk in iter(lambda: stream.read1(65536), b""):
            sys.stdout.buffer.write(chunk)
            sys.stdout.buffer.flush()
            f.write(chunk)


def _stop(proc: subprocess.Popen) -> None:
    for sig, grace in ((signal.SIGTERM, 15), (signal.SIGKILL, 15)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=grace)
            return
        except subprocess.TimeoutExpired:
            continue


def run_stages(stages: list[Stage], markers: Path, on_done=lambda: None, deadline: float | None = None,
               log_dir: Path | None = None) -> int:
    """Run the stages that are not complete, in order; 0, or the exit code of the one that failed
    (OUT_OF_TIME: time.monotonic() passed `deadline` during a stage, which stays resumable).
    log_dir: each stage's output also goes to <log_dir>/<stage>.log."""
    dig = digests(stages)
    state = states(stages, markers)
    print(plan_table(stages, state), flush=True)
    markers.mkdir(parents=True, exist_ok=True)
    summary, spent, expected_spent = [], 0.0, 0.0
    for i, st in enumerate(stages, 1):
        if state[st.name] == "done":
            summary.append((st.name, "skipped (complete)", 0.0))
            continue
        if deadline is not None and time.monotonic() >= deadline:
            summary.append((st.name, "not started (no time)", 0.0))
            print(summary_table(summary))
            print(f"stage {st.name} not started: out of time; the same command runs it", file=sys.stderr)
            return OUT_OF_TIME
        if state[st.name] == "stale":
            aside = st.output.with_name(f"{st.output.name}.old-{int(time.time())}")
            st.output.rename(aside)
            print(f"[{i}/{len(stages)}] {st.name}: its inputs or command changed since it started; "
                  f"the old output moved to {aside}")
        remaining = sum(s.expect_min for s in stages[i - 1:] if state[s.name] != "done")
        # This machine against the recipe's figures, after PRIOR_MIN of evidence at pace 1: a few
        # short stages must not swing the ETA of hours.
        pace = (spent + PRIOR_MIN) / (expected_spent + PRIOR_MIN)
        print(f"\n[{i}/{len(stages)}] {st.name}{' (resuming)' if state[st.name] == 'resume' else ''}: expected "
              f"{st.expect_min * pace:.1f} min; ETA {_clock(remaining * pace)} for the rest "
              f"({remaining * pace:.0f} min)", flush=True)
        atomic_write_text(markers / f"{st.name}.started", json.dumps({"digest": dig[st.name]}) + "\n")
        cmd = st.command()
        t0 = time.monotonic()
        code = run_command(cmd, deadline, log_dir / f"{st.name}.log" if log_dir else None)
        wall = (time.monotonic() - t0) / 60
        if code == OUT_OF_TIME and deadline is not None and time.monotonic() >= deadline:
            summary.append((st.name, "cut (out of time)", wall))
            print(summary_table(summary))
            print(f"stage {st.name} stopped: out of time; the same command resumes it", file=sys.stderr)
            return code
        if code != 0:
            summary.append((st.name, f"FAILED (exit {code})", wall))
            print(summary_table(summary))
            print(f"stage {st.name} failed with exit code {code}: {st.shell()}", file=sys.stderr)
            return code
        spent, expected_spent = spent + wall, expected_spent + st.expect_min
        atomic_write_text(markers / f"{st.name}.done", json.dumps(
            {"digest": dig[st.name], "wall_min": round(wall, 2), "machine": machine(),
             "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": cmd}, indent=1) + "\n")
        on_done()
        summary.append((st.name, "resumed" if state[st.name] == "resume" else "ran", wall))
    print("\n" + summary_table(summary))
    return 0


def summary_table(rows) -> str:
    out = [f"  {'stage':<22} {'result':<20} {'wall':>9}"]
    out += [f"  {n:<22} {r:<20} {w:>6.1f} min" for n, r, w in rows]
    out.append(f"  {'total':<22} {'':<20} {sum(w for _, _, w in rows):>6.1f} min")
    return "\n".join(out)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a recipe's stages (skip complete ones, resume a cut one)")
    r.add_argument("--recipe", required=True, help="a name in configs/recipes/ (smoke, cpu, paper) or a YAML path")
    r.add_argument("--zoo", default=None, help="zoo folder the export writes (default: cache/zoo/<recipe>)")
    r.add_argument("--base-zoo", default=None, help="the zoo `init_from: published` starts from (default: assets/zoo)")
    r.add_argument("--dry-run", action="store_true", help="print the stages and their commands, run nothing")
    r.add_argument("--until", default=None, metavar="STAGE", help="stop after this stage")
    from pipeline import gpu_round

    gpu_round.add_parser(sub)
    return p


def main(argv=None) -> int:
    args = get_args_parser().parse_args(argv)
    if args.command == "gpu-round":
        from pipeline import gpu_round

        return gpu_round.main(args)
    try:
        recipe = load_recipe(args.recipe)
        zoo = resolve(args.zoo) if args.zoo else resolve(f"cache/zoo/{recipe['name']}")
        return run_recipe(args.recipe, zoo, resolve(args.base_zoo) if args.base_zoo else None, args.dry_run,
                          args.until)
    except RecipeError as e:
        print(f"pipeline: error: {e}", file=sys.stderr)
        return 2
