# Paper scale (Hau, Bultmann, Behnke, IRC 2022): 13k training and 2.5k validation images per
# class, MobileNetV3-Large SimpleBaseline at 256x192 with the paper's schedule
# (configs/train_paper.yaml), DistributedDataParallel over 4 GPUs with torchrun. Rendering runs
# as many Blender workers as the machine has cores (`data.workers`); across machines, render the
# data stages as shards (`python -m scenegen.dataset render ... --shard i/N`, SLURM or Ray,
# docs/scenegen.md) into the same folders, then run this recipe: complete stages are skipped.
name: paper
description: the paper's data and schedule, for a GPU machine (4 GPUs, 32+ cores)
work: cache/recipes/paper
objects:
  per_style: 48
  val_per_style: 8
data:
  workers: 32
  set: [scene.width=640, scene.height=480]
  chair: {train_images: 13000, val_images: 2500, seed: 100000, val_seed: 1000}
  table: {train_images: 13000, val_images: 2500, seed: 100000, val_seed: 1000}
  recordings: {count: 300, frames: 3, seed: 3000, width: 640, height: 480}
train:
  config: configs/train_paper.yaml
  launcher: torchrun --nproc_per_node 4
  chair: {init_from: null}
  table: {init_from: null}
qat:
  config: configs/train_qat.yaml
  launcher: torchrun --nproc_per_node 4
  set: [model.backbone=mobilenet_v3_large, "model.head_channels=[256, 256, 256]", model.input_width=192,
        model.input_height=256, codec.sigma=2.0, codec.blur_kernel=11, optim.batch_size=256, schedule.steps=3000,
        data.workers=8]
  chair: {}
  table: {}
segment:
  config: configs/segment.yaml
  launcher: torchrun --nproc_per_node 4
  init_from: null
  set: [model.input_width=480, model.input_height=352, schedule.epochs=40, optim.batch_size=64, data.workers=8]
turn:
  chair: {steps: 6000, batch_size: 256, lr: 1.0e-3, eval_every: 1000}
  table: {steps: 6000, batch_size: 256, lr: 1.0e-3, eval_every: 1000}
export:
  config: configs/export.yaml
  set: []
# Estimates for the ETA (not measured here).
expected_minutes:
  data-chair-train: 240
  data-chair-val: 50
  data-table-train: 240
  data-table-val: 50
  data-recordings: 60
  train-chair: 300
  qat-chair: 60
  train-table: 300
  qat-table: 60
  segment: 120
  turn-chair: 60
  turn-table: 60
  export: 60
