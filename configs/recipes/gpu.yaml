# A round on one NVIDIA GPU machine (16 cores) in one ten-minute command:
# `python -m pipeline gpu-round --out DIR` (pipeline/gpu_round.py, docs/recipes.md) renders fresh
# keypoint data with Cycles on the GPU (OptiX), fine-tunes both keypoint networks from the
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
  chair: {train_images: 360, val_images: 96, seed: 31000, val_seed: 1000}
  table: {train_images: 360, val_images: 96, seed: 31000, val_seed: 1000}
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
