# The cpu recipe (configs/recipes/cpu.yaml) with its keypoint training data rendered in crop mode
# (render.mode=crops, docs/scenegen.md): each target object in a camera's view rendered zoomed at
# the network's resolution instead of whole 480x360 frames. The same object pools, seed scheme,
# trainings, quantization-aware copies and export as cpu, so the two zoos differ only by how the
# keypoint networks' training images were rendered. Whole frames stay where they are needed: the
# fixed validation splits (the same images as cpu's, so the cards compare) and the segmenter's
# data, which gets whole-frame training sets of its own (`segment_images`: cpu's training
# images, the same seeds, so the segmenter sees what cpu's sees) and the recordings.
# `make zoo RECIPE=cpu_crops` writes cache/zoo/cpu_crops. About 5.5 h on 2 cores (cpu's 4.5 h
# plus the segmenter's whole frames).
name: cpu_crops
description: the cpu round with the keypoint networks trained on crop-mode renders at the same render cost
work: cache/recipes/cpu_crops
objects:
  per_style: 24            # training pool: 24 objects per style (144 chairs, 120 tables), train split
  val_per_style: 8         # validation: 8 per style of the val split, objects no training set holds
data:
  workers: 2               # one Blender per core
  set: [scene.width=480, scene.height=360, render.threads=1]
  # The validation splits use the generator's default seed: the same images every round, so the
  # cards' figures compare across rounds.
  # Sized for cpu's render cost: docs/scenegen.md measures 6.13 CPU s per 480x360 frame and 1.18 s
  # per 144x216 crop (38 microseconds per pixel, same render settings), so cpu's 600 chair frames
  # (3680 CPU s) buy 3120 crops (1.3x cpu's useful crops: 73 per 74 crops against 3.9 per frame).
  # The table network's input is 224x224: its crops are 252x252 (1.125x the input, as the chair's
  # 144x216 are for 128x192) so the trainer's crop is not upsampled; at 38 us per pixel one costs
  # an estimated 2.41 s, and cpu's 480 table frames (2940 CPU s) buy 1220 of them.
  train_mode: crops
  chair: {train_images: 3120, val_images: 480, seed: 21000, val_seed: 1000, segment_images: 600}
  table: {train_images: 1220, val_images: 288, seed: 21000, val_seed: 1000, segment_images: 480,
          set: [crops.width=252, crops.height=252]}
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
  data-chair-train: 33     # sized to cpu's 600 frames (estimate)
  data-chair-val: 20
  data-chair-frames: 33
  data-table-train: 25     # sized to cpu's 480 frames (estimate)
  data-table-val: 11
  data-table-frames: 25
  data-recordings: 15
  train-chair: 15
  qat-chair: 25
  train-table: 25
  qat-table: 30
  segment: 15
  turn-chair: 18
  export: 35
