"""Recipes (pipeline): the committed recipes load and name only keys their stages know; the
runner skips complete stages, resumes a cut one, moves aside the output of a changed one and
stops at a failure; a bad recipe is refused naming the file and the field."""
from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import pytest

from pipeline.recipe import RECIPE_DIR, RecipeError, Stage, build_stages, load_recipe
from pipeline.run import run_stages, states
from edgemap.config import CONFIG_DIR, apply_overrides, load_config

RECIPES = sorted(p.stem for p in RECIPE_DIR.glob("*.yaml"))
# The config file each stage's --set keys must exist in (strict overrides fail late otherwise).
STAGE_CONFIG = {"scenegen.dataset": "dataset.yaml", "scenegen.recording": "recording.yaml"}


def test_the_three_recipes_are_there():
    assert {"smoke", "cpu", "paper"} <= set(RECIPES)


def _config_and_sets(cmd: list[str]) -> tuple[Path | None, list[str]]:
    module = cmd[cmd.index("-m") + 1]
    config = Path(cmd[cmd.index("--config") + 1]) if "--config" in cmd else (
        CONFIG_DIR / STAGE_CONFIG[module] if module in STAGE_CONFIG else None)
    sets = [cmd[i + 1] for i, c in enumerate(cmd) if c == "--set"]
    return config, sets


@pytest.mark.parametrize("name", RECIPES)
def test_every_recipe_key_exists_in_its_stage_config(name, tmp_path):
    recipe = load_recipe(name)
    stages = build_stages(recipe, tmp_path / "zoo", base_zoo=Path(__file__).parent.parent / "assets" / "zoo")
    assert stages[-1].name == "export" and all(s.cmd for s in stages)
    for st in stages:
        config, sets = _config_and_sets(st.cmd)
        if config is None:
            continue
        apply_overrides(load_config(config), sets, source=f"{name}: {st.name}")  # raises on an unknown key


def test_published_init_uses_the_zoo_checkpoint_or_its_onnx(tmp_path):
    from pipeline.recipe import published_checkpoint

    zoo = tmp_path / "zoo"
    zoo.mkdir()
    (zoo / "keypoints_chair_fp32.onnx").write_bytes(b"")
    assert published_checkpoint(zoo, "keypoints_chair").endswith("keypoints_chair_fp32.onnx")
    (zoo / "keypoints_chair.pt").write_bytes(b"")
    assert published_checkpoint(zoo, "keypoints_chair").endswith("keypoints_chair.pt")
    with pytest.raises(RecipeError, match="neither keypoints_table.pt nor keypoints_table_fp32.onnx"):
        published_checkpoint(zoo, "keypoints_table")


@pytest.mark.parametrize("text, field", [
    ("name: x\nwork: w\ndata: {}\ntrain: {}\nexport: {}\nextra: 1\n", "'extra' is not a recipe field"),
    ("name: x\nwork: w\ndata: {chair: {train_images: 4, val_images: -1, seed: 0}}\ntrain: {}\nexport: {}\n",
     "'data.chair.val_images' must be a non-negative integer"),
    ("name: x\nwork: w\ndata: {set: [scene.width]}\ntrain: {}\nexport: {}\n", "'data.set' must be a list"),
    ("name: x\nwork: w\ndata: {}\nexport: {}\n", "'train' missing"),
    ("name: x\nwork: w\ndata: {train_mode: crop}\ntrain: {}\nexport: {}\n", "'data.train_mode' must be one of"),
    ("name: x\nwork: w\ndata: {chair: {train_images: 4, val_images: 1, seed: 0, segment_images: 2.5}}\n"
     "train: {}\nexport: {}\n", "'data.chair.segment_images' must be a non-negative integer"),
    ("name: x\nwork: w\ndata: {}\ntrain: {chair: {init: published}}\nexport: {}\n", "'train.chair.init'"),
])
def test_a_bad_recipe_names_file_and_field(tmp_path, text, field):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(RecipeError, match=f"bad.yaml: field {field}"):
        load_recipe(str(path))


def test_crop_mode_renders_only_the_keypoint_training_sets_as_crops(tmp_path):
    recipe = load_recipe("cpu_crops")
    recipe["work"] = str(tmp_path / "work")
    stages = {s.name: s for s in build_stages(recipe, tmp_path / "zoo", base_zoo=Path(__file__).parent.parent / "assets" / "zoo")}

    def mode(stage: str) -> str:
        sets = [c for c in stages[stage].cmd if c.startswith("render.mode=")]
        return sets[-1].split("=", 1)[1] if sets else "frames"

    for cls in ("chair", "table"):
        assert mode(f"data-{cls}-train") == "crops"
        assert mode(f"data-{cls}-val") == "frames" and mode(f"data-{cls}-frames") == "frames"
    # The segmenter trains on the whole-frame sets (and the recordings), never on the crops.
    seg = stages["segment"].cmd
    sets = json.loads(next(c for c in seg if c.startswith("data.sets=")).split("=", 1)[1])
    roots = {Path(s["root"]).name for s in sets}
    assert roots == {"chair_frames", "table_frames", "chair_val", "table_val", "recordings"}
    assert set(stages["segment"].after) >= {"data-chair-frames", "data-table-frames"}
    # The keypoint trainings and the turn model read the crops; the cpu recipe's commands are unchanged.
    assert f"data.root={tmp_path / 'work' / 'datasets' / 'chair'}" in stages["train-chair"].cmd
    cpu = {s.name: s for s in build_stages(load_recipe("cpu"), tmp_path / "zoo")}
    assert "data-chair-frames" not in cpu
    assert not any(c.startswith("render.mode=") for c in cpu["data-chair-train"].cmd)


def test_crop_mode_without_a_segmenter_renders_no_frames(tmp_path):
    recipe = load_recipe("cpu_crops")
    recipe.pop("segment")
    recipe.pop("turn")
    names = [s.name for s in build_stages(recipe, tmp_path / "zoo")]
    assert "data-chair-train" in names and not any(n.endswith("-frames") for n in names)


def _stage(name: str, out: Path, code: str, after=(), resume_file: Path | None = None) -> Stage:
    """A stage whose command is a short Python program writing into `out`."""
    return Stage(name, [sys.executable, "-c", code], out, resume_flag="--resumed" if resume_file else None,
                 resume_file=resume_file, after=list(after))


def test_runner_skips_done_stages_and_redoes_changed_ones(tmp_path):
    a_out, b_out = tmp_path / "a", tmp_path / "b"
    write = "import pathlib, sys; p = pathlib.Path({!r}); p.mkdir(exist_ok=True); (p / 'n').write_text(str({}))"
    stages = [_stage("a", a_out, write.format(str(a_out), 1)), _stage("b", b_out, write.format(str(b_out), 2), ["a"])]
    markers = tmp_path / "stages"
    assert run_stages(stages, markers) == 0
    assert states(stages, markers) == {"a": "done", "b": "done"}
    done = json.loads((markers / "a.done").read_text())
    assert done["wall_min"] >= 0 and done["machine"] and done["command"] == stages[0].cmd
    (a_out / "n").write_text("touched")
    assert run_stages(stages, markers) == 0 and (a_out / "n").read_text() == "touched"  # complete: skipped
    # A changed first stage redoes both: the second reads the first.
    stages[0] = _stage("a", a_out, write.format(str(a_out), 3))
    assert states(stages, markers) == {"a": "stale", "b": "stale"}
    assert run_stages(stages, markers) == 0
    assert (a_out / "n").read_text() == "3" and (b_out / "n").read_text() == "2"
    assert len(list(tmp_path.glob("a.old-*"))) == 1 and len(list(tmp_path.glob("b.old-*"))) == 1  # kept aside


def test_runner_stops_at_a_failure_and_resumes_the_cut_stage(tmp_path):
    out, ckpt = tmp_path / "run", tmp_path / "run" / "last.pt"
    # The first try leaves its checkpoint and fails (a cut run); the second is given --resumed.
    code = ("import pathlib, sys; p = pathlib.Path({!r}); p.mkdir(exist_ok=True); "
            "c = p / 'last.pt'; resumed = '--resumed' in sys.argv; "
            "(p / 'args').write_text(' '.join(sys.argv[1:])); "
            "sys.exit(0 if resumed else (c.write_text('step 5') and 3))").format(str(out))
    stages = [_stage("train", out, code, resume_file=ckpt), _stage("export", tmp_path / "zoo", "pass", ["train"])]
    markers = tmp_path / "stages"
    assert run_stages(stages, markers) == 3
    assert not (markers / "train.done").exists() and not (markers / "export.done").exists()
    assert states(stages, markers)["train"] == "resume"
    assert run_stages(stages, markers) == 0
    assert (out / "args").read_text() == "--resumed" and ckpt.read_text() == "step 5"
    assert states(stages, markers) == {"train": "done", "export": "done"}


def test_dry_run_prints_every_command(capsys, tmp_path):
    from pipeline.run import main

    assert main(["run", "--recipe", "smoke", "--zoo", str(tmp_path / "zoo"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    for stage in ("data-chair-train", "train-chair", "qat-table", "segment", "turn-chair", "export"):
        assert f"# {stage}\n" in out
    export_line = out.split("# export\n", 1)[1].splitlines()[0]
    assert f"out={tmp_path / 'zoo'}" in shlex.split(export_line) and "recipe.name=smoke" in export_line


def test_unknown_recipe_lists_the_known_ones(capsys):
    from pipeline.run import main

    assert main(["run", "--recipe", "nosuch"]) == 2
    assert "recipe not found (recipes: " in capsys.readouterr().err


TINY_RENDER = ["scene.width=128", "scene.height=96", "render.samples=1", "render.denoiser=none", "render.max_bounces=1",
               "scene.frames=2", "scene.cameras.mounted=1", "scene.cameras.free=0", "scene.people=[1,1]",
               "labels.min_pixels=300", "render.threads=1"]


@pytest.mark.slow
def test_a_tiny_recipe_makes_a_zoo_that_launch_runs(tmp_path):
    """The whole chain in miniature, every stage real: Blender datasets, keypoint training, a
    quantization-aware copy, the segmentation network, a turn model, the export with cards and
    checkpoints; a second run skips every stage; `runtime launch` runs the zoo it made."""
    import subprocess

    import yaml

    from pipeline.run import main
    from sample_paths import BEHAVE_SAMPLE, SAMPLE_CHAIR

    tiny_train = ["model.input_width=64", "model.input_height=96", "optim.batch_size=4", "data.workers=0",
                  "schedule.warmup_steps=1", "eval.every_epochs=1000", "output.log_every=1"]
    recipe = {
        "name": "tiny", "work": str(tmp_path / "work"),
        "data": {"workers": 1, "set": TINY_RENDER, "chair": {"train_images": 4, "val_images": 2, "seed": 7}},
        "train": {"set": tiny_train + ["schedule.steps=2"], "chair": {"init_from": None}},
        "qat": {"set": ["schedule.steps=2", "qat.freeze_observers_step=1"], "chair": {}},
        "segment": {"init_from": None, "set": ["model.input_width=64", "model.input_height=64", "optim.batch_size=2",
                                                "schedule.epochs=1", "schedule.max_steps=1", "data.workers=0"]},
        "turn": {"chair": {"steps": 2, "batch_size": 4, "eval_every": 2}},
        "export": {"set": ["calibration.count=4", "evaluation.compare_crops=2", "latency.warmup=1", "latency.runs=2",
                           "latency.batch_sizes=[1]",
                           "int8.candidates=[{calibrate: minmax, deconv: per_tensor, from: qat}]",
                           "int8.max_ap_drop_points=100", "segmentation.compare_images=1",
                           "segmentation.instance_images=1", "segmentation.calibration_images=2",
                           "segmentation.int8_candidates=[minmax]", "segmentation.int8_max_miou_drop_points=100",
                           "segmentation.input_width=null", "segmentation.input_height=null"]},
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(recipe))
    zoo = tmp_path / "zoo"
    assert main(["run", "--recipe", str(path), "--zoo", str(zoo)]) == 0
    stems = {"keypoints_chair_fp32", "keypoints_chair_fp16", "keypoints_chair_int8", "segmentation_fp32",
             "turn_chair_fp32"}
    assert stems <= {p.stem for p in zoo.glob("*.onnx")}
    assert {"keypoints_chair.pt", "keypoints_chair_qat.pt", "segmentation.pt", "turn_chair.pt"} <= \
        {p.name for p in zoo.glob("*.pt")}
    card = json.loads((zoo / "keypoints_chair_fp32.json").read_text())
    assert card["recipe"]["name"] == "tiny" and card["checkpoint_file"] == "keypoints_chair.pt"
    assert {"data-chair-train", "data-chair-val", "train-chair"} <= set(card["recipe"]["stages"])
    assert card["training_data"]["compute"].startswith("recipe tiny: ")
    assert str(Path(__file__).resolve().parent.parent) not in json.dumps(card)  # checkout paths are relative
    sums = (zoo / "SHA256SUMS").read_text()
    assert "keypoints_chair.pt" in sums and "segmentation.pt" in sums

    again = subprocess.run([sys.executable, "-m", "pipeline", "run", "--recipe", str(path), "--zoo", str(zoo)],
                           capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and again.stdout.count("skipped (complete)") == 7, again.stdout

    out = tmp_path / "T.jsonl"
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "launch", "--source", str(BEHAVE_SAMPLE), "--object",
                        str(SAMPLE_CHAIR), "--out", str(out), "--zoo", str(zoo)], capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"segmenter {zoo}/segmentation_" in r.stderr and "ground truth used: none" in r.stderr
    assert len(out.read_text().splitlines()) == 3  # one line per frame-set, whatever a tiny zoo finds


def test_a_stage_past_the_deadline_is_stopped_and_stays_resumable(tmp_path):
    import time

    from pipeline.run import OUT_OF_TIME

    out = tmp_path / "slow"
    code = ("import pathlib, subprocess, sys, time; p = pathlib.Path({!r}); p.mkdir(exist_ok=True); "
            "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)']); "
            "(p / 'child').write_text(str(child.pid)); print('working', flush=True); time.sleep(600)").format(str(out))
    stages = [_stage("slow", out, code), _stage("after", tmp_path / "after", "pass", ["slow"])]
    markers, logs = tmp_path / "stages", tmp_path / "logs"
    t0 = time.monotonic()
    assert run_stages(stages, markers, deadline=time.monotonic() + 5, log_dir=logs) == OUT_OF_TIME
    assert time.monotonic() - t0 < 120
    assert states(stages, markers) == {"slow": "resume", "after": "new"}
    assert "working" in (logs / "slow.log").read_text()
    assert run_stages(stages, markers, deadline=time.monotonic() - 1) == OUT_OF_TIME  # no time: nothing starts
    assert states(stages, markers) == {"slow": "resume", "after": "new"}
    child = int((out / "child").read_text())
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and Path(f"/proc/{child}").exists() and \
            "Z" not in Path(f"/proc/{child}/stat").read_text().split()[2]:
        time.sleep(0.1)
    stat = Path(f"/proc/{child}/stat")
    assert not stat.exists() or stat.read_text().split()[2] == "Z"  # the stage's children went with it


def test_the_gpu_round_runs_each_class_whole_and_cpu_renders_on_the_cpu(tmp_path):
    from pipeline.gpu_round import round_recipe, round_stages

    base = Path(__file__).resolve().parent.parent / "assets" / "zoo"
    stages = round_stages(round_recipe(tiny=False, cpu=False, seed=None, work=str(tmp_path)), base)
    assert [s.name for s in stages] == ["data-chair-train", "data-chair-val", "train-chair", "qat-chair",
                                        "data-table-train", "data-table-val", "train-table", "qat-table"]
    assert "render.device=OPTIX" in stages[0].cmd
    assert "render.mode=crops" in stages[0].cmd and "render.mode=crops" not in stages[1].cmd  # val: whole frames
    cpu = round_stages(round_recipe(tiny=True, cpu=True, seed=123, work=str(tmp_path)), base)
    render = cpu[0].cmd
    assert "render.device=CPU" in render and "render.device=OPTIX" not in render and "seed=123" in render
    assert "seed=123" not in cpu[1].cmd  # the validation scenes stay the recipe's


@pytest.mark.slow
def test_the_gpu_round_smoke_path_brings_checkpoints_and_logs(tmp_path):
    """`gpu-round --cpu --tiny`: every stage real (Blender on the CPU, fine-tunes from the
    published zoo), the checkpoints without optimizer state, logs.tar.gz and round.json."""
    import subprocess
    import tarfile

    pytest.importorskip("bpy")
    import torch

    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pipeline", "gpu-round", "--cpu", "--tiny", "--out", str(out),
                        "--work", str(tmp_path / "work"), "--minutes", "60"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    names = {"keypoints_chair.pt", "keypoints_chair_qat.pt", "keypoints_table.pt", "keypoints_table_qat.pt"}
    assert {p.name for p in out.iterdir()} == names | {"logs.tar.gz", "round.json"}
    summary = json.loads((out / "round.json").read_text())
    assert summary["complete"] and summary["device"] == "CPU"
    assert all(s["state"] == "done" for s in summary["stages"].values())
    ckpt = torch.load(out / "keypoints_table.pt", map_location="cpu", weights_only=False)
    assert "optimizer" not in ckpt and ckpt["class"] == "table" and ckpt["step"] == 3
    assert summary["checkpoints"]["keypoints_table.pt"]["validation"]["step"] == 3
    with tarfile.open(out / "logs.tar.gz") as tar:
        members = set(tar.getnames())
    assert {"logs/train-chair.log", "runs/table_qat/log.jsonl", "stages/qat-table.done"} <= members
