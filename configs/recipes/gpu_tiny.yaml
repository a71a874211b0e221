# The GPU round in miniature: `python -m pipeline gpu-round --tiny` (with --cpu: its smoke path on
# any machine, a few minutes on 2 cores; tests/test_pipeline.py runs it). A handful of training
# crops and val frames from 160x120 cameras per class, a few training steps, the same stages and
# files as configs/recipes/gpu.yaml.
name: gpu_tiny
description: the GPU round in miniature (smoke test)
work: cache/recipes/gpu_tiny
objects:
  catalogue: assets/objects/catalogue.json
data:
  workers: 1
  set: [scene.width=160, scene.height=120, scene.frames=2, scene.cameras.mounted=1, scene.cameras.free=0,
        "scene.people=[0, 1]", render.samples=1, render.denoiser=none, render.max_bounces=1, render.device=OPTIX,
        render.threads=1]
  train_mode: crops        # as gpu.yaml: the training sets in crop mode, the validation sets whole frames
  chair: {train_images: 6, val_images: 4, seed: 50000}
  table: {train_images: 6, val_images: 4, seed: 50000}
train:
  config: configs/train.yaml
  set: [schedule.steps=3, schedule.warmup_steps=1, optim.lr=2.0e-4, optim.batch_size=4, data.workers=0, eval.every_epochs=1000,
        output.checkpoint_every=2, output.log_every=1]
  chair: {init_from: published}
  table: {init_from: published, set: [model.input_width=224, model.input_height=224]}
qat:
  config: configs/train_qat.yaml
  set: [schedule.steps=2, schedule.warmup_steps=1, qat.freeze_observers_step=1, eval.every_epochs=1000,
        output.checkpoint_every=2, output.log_every=1]
  chair: {}
  table: {}
export:
  config: configs/export.yaml
  set: []
expected_minutes:
  data-chair-train: 0.3
  data-chair-val: 0.2
  train-chair: 0.3
  qat-chair: 0.3
  data-table-train: 0.3
  data-table-val: 0.2
  train-table: 0.4
  qat-table: 0.4
