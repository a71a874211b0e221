# A round on one NVIDIA GPU machine (16 cores) in one ten-minute command:
# `python -m pipeline gpu-round --out DIR` (pipeline/gpu_round.py, docs/recipes.md) renders fresh
# keypoint data (crop mode) with Cycles on the GPU (OptiX), fine-tunes both keypoint networks from the
# published zoo and their quantization-aware copies, and brings the checkpoints and logs back;
# the export runs from them afterwards. `python -m pipeline run --recipe gpu` runs the same
# stages and the export as a plain recipe. Sizes are chosen to fit the budget on paper; the
# expected minutes below are estimates, not yet measured on a GPU.
name: gpu
description: a round on one NVIDIA GPU in ten minutes, warm-started from the published checkpoints
work: cache/recipes/gpu
objects:
  catalogue: assets/objects/catalogue.json    # the committed pool: train split for training, val split (unseen) for validation
data:
  workers: 4               # Blender processes sharing the GPU (their scene building and file writing overlap)
  set: [scene.width=480, scene.height=360, render.device=OPTIX, render.threads=4]
  # The keypoint training sets in crop mode (docs/scenegen.md), the validation sets whole frames.
  # Sized from the CPU's per-image costs (configs/recipes/cpu_crops.yaml) against the 360 frames a
  # class had here: the chair's 1440 144x216 crops are about the useful crops of 360 frames (3.9
  # each) for 0.77x their CPU cost (a GPU's fixed cost per image weighs more on small images, so
  # not the full 1870 the CPU cost would buy); the table's 920 252x252 crops cost what 360
  # frames did at 38 us per pixel.
  train_mode: crops
  chair: {train_images: 1440, val_images: 96, seed: 31000, val_seed: 1000}
  table: {train_images: 920, val_images: 96, seed: 31000, val_seed: 1000, set: [crops.width=252, crops.height=252]}
train:
  config: configs/train.yaml
  set: [schedule.steps=1200, schedule.warmup_steps=50, optim.lr=2.0e-4, eval.every_epochs=1000, data.workers=6,
        output.checkpoint_every=200]
  chair: {init_from: published}
  table: {init_from: published, set: [model.input_width=224, model.input_height=224]}
qat:
  config: configs/train_qat.yaml
  set: [schedule.steps=600, qat.freeze_observers_step=400, eval.every_epochs=1000, data.workers=6,
        output.checkpoint_every=200]
  chair: {}
  table: {set: [qat.distill_weight=1.0]}
export:
  config: configs/export.yaml
  set: []
# Estimates for the ETA (not measured on a GPU machine yet).
expected_minutes:
  data-chair-train: 1.5
  data-chair-val: 0.6
  train-chair: 1.0
  qat-chair: 0.8
  data-table-train: 1.5
  data-table-val: 0.6
  train-table: 1.2
  qat-table: 1.0
  export: 10
