# The whole chain, tiny: object pool -> datasets -> keypoint training -> quantization-aware
# fine-tuning -> segmentation -> turn model -> export. What a new user runs first
# (`make zoo RECIPE=smoke`, into cache/zoo/smoke) and what the end-to-end test runs in miniature.
# The networks warm-start from the published zoo (assets/zoo), so the smoke zoo runs the system
# about as well as the published one; its figures measure the chain, not the models.
name: smoke
description: the whole chain in minutes on a 2-core CPU
work: cache/recipes/smoke
objects:
  catalogue: assets/objects/catalogue.json    # the committed pool, with its train and val splits
data:
  workers: 2
  set: [scene.width=320, scene.height=240, scene.frames=2, render.samples=4, render.threads=1]
  chair: {train_images: 36, val_images: 12, seed: 50000}
  table: {train_images: 36, val_images: 12, seed: 50000}
  recordings: {count: 1, frames: 2, seed: 52000, width: 320, height: 240}
train:
  config: configs/train.yaml
  set: [schedule.steps=40, schedule.warmup_steps=5, optim.lr=1.0e-4, eval.every_epochs=1000,
        output.checkpoint_every=20, output.log_every=10]
  chair: {init_from: published}
  table: {init_from: published, set: [model.input_width=224, model.input_height=224]}
qat:
  config: configs/train_qat.yaml
  set: [schedule.steps=20, schedule.warmup_steps=2, qat.freeze_observers_step=10, eval.every_epochs=1000,
        output.checkpoint_every=20, output.log_every=10]
  chair: {}
  table: {}
segment:
  config: configs/segment.yaml
  init_from: published
  set: [model.input_width=480, model.input_height=352, schedule.epochs=1, schedule.max_steps=8,
        optim.lr=5.0e-4, schedule.eval_every_epochs=1]
turn:
  chair: {steps: 20, batch_size: 16, eval_every: 20}
export:
  config: configs/export.yaml
  set: [calibration.count=16, evaluation.compare_crops=4, latency.warmup=1, latency.runs=5,
        "int8.candidates=[{calibrate: minmax, deconv: per_tensor, conv_only: true, float_conv_outputs: true, from: qat}]",
        segmentation.compare_images=2, segmentation.instance_images=4, segmentation.calibration_images=4,
        "segmentation.int8_candidates=[{calibrate: percentile, float_ends: true}]"]
# Measured on a 2-core AMD EPYC with nothing else running (9.4 min in all), for the ETA.
expected_minutes:
  data-chair-train: 1.2
  data-chair-val: 0.4
  data-table-train: 1.4
  data-table-val: 0.6
  data-recordings: 0.2
  train-chair: 0.9
  qat-chair: 0.8
  train-table: 1.4
  qat-table: 1.0
  segment: 0.6
  turn-chair: 0.2
  export: 0.7
