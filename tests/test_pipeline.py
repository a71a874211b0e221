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
from runtime.config import CONFIG_DIR, apply_overrides, load_config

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
    ("name: x\nwork: w\ndata: {}\ntrain: {chair: {init: published}}\nexport: {}\n", "'train.chair.init'"),
])
def test_a_bad_recipe_names_file_and_field(tmp_path, text, field):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(RecipeError, match=f"bad.yaml: field {field}"):
        load_recipe(str(path))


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
