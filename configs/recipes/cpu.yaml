# The zoo's round on a 2-core CPU machine: fresh datasets from the project's generator, every
# network fine-tuned from the published zoo (assets/zoo), quantization-aware copies for INT8, the
# full export with its accuracy gate. Resumable: a cut run continues with the same command,
# stage by stage (renders skip finished scenes, trainings continue from their last.pt), so the
# compute of an interrupted round is kept. `make zoo RECIPE=cpu` writes cache/zoo/cpu;
# `make zoo RECIPE=cpu ZOO=assets/zoo` replaces the published zoo. About 4.5 h on 2 cores.
name: cpu
description: a round of the published zoo on a 2-core CPU, warm-started from the published checkpoints
work: cache/recipes/cpu
objects:
  per_style: 24            # training pool: 24 objects per style (144 chairs, 120 tables), train split
  val_per_style: 8         # validation: 8 per style of the val split, objects no training set holds
data:
  workers: 2               # one Blender per core
  set: [scene.width=480, scene.height=360, render.threads=1]
  # The validation splits use the generator's default seed: the same images every round, so the
  # cards' figures compare across rounds.
  chair: {train_images: 600, val_images: 480, seed: 21000, val_seed: 1000}
  table: {train_images: 480, val_images: 288, seed: 21000, val_seed: 1000}
  recordings: {count: 24, frames: 3, seed: 2200, width: 480, height: 360}
train:
  config: configs/train.yaml
  set: [schedule.steps=1200, schedule.warmup_steps=50, optim.lr=2.0e-4, eval.every_epochs=4]
  chair: {init_from: published}
  table: {init_from: published, set: [model.input_width=224, model.input_height=224]}
qat:
  config: configs/train_qat.yaml
  set: [schedule.steps=1200, qat.freeze_observers_step=800, eval.every_epochs=4]
  chair: {}
  table: {set: [qat.distill_weight=1.0]}
segment:
  config: configs/segment.yaml
  init_from: published
  set: [model.input_width=480, model.input_height=352, schedule.epochs=2, optim.lr=5.0e-4, augment.scale=0.5,
        schedule.eval_every_epochs=2]
turn:
  chair: {steps: 1200, batch_size: 64, lr: 1.0e-3, eval_every: 400}
export:
  config: configs/export.yaml
  set: []
# Measured or estimated on a 2-core AMD EPYC, for the ETA.
expected_minutes:
  objects-train: 0.5
  objects-val: 0.2
  data-chair-train: 33
  data-chair-val: 20
  data-table-train: 25
  data-table-val: 11
  data-recordings: 15
  train-chair: 15
  qat-chair: 25
  train-table: 25
  qat-table: 30
  segment: 15
  turn-chair: 18
  export: 35
