# Semantic segmentation (background, chair, table, person; floor, wall, ceiling where the data has
# static labels) for the edge sensors:
# LR-ASPP on MobileNetV3-Small, whole images at 320x240, trained on the generated datasets'
# instance masks (docs/dataset_format.md). CPU-sized defaults.
name: seg_small
seed: 0
data:
  workers: 1
  # One entry per generated dataset (a class each); a folder of BEHAVE recordings is
  # {root: DIR, format: behave, train_split: all, val_split: null} (docs/training.md).
  sets:
    - {root: cache/datasets/chair, cls: chair, train_split: train, val_split: val}
    - {root: cache/datasets/table, cls: table, train_split: train, val_split: val}
model:
  backbone: mobilenet_v3_small
  classes: null                          # null: background, chair, table, person, and floor, wall,
                                         # ceiling when a training set has static labels
  num_classes: null                      # follows the classes
  input_width: 320
  input_height: 240
  inter_channels: 128
  init_from: null                        # warm start: a checkpoint of an earlier segmentation run
loss:
  class_weights: null                    # {class: weight} (the rest 1), or one per class of model.classes; null: unweighted
optim:
  batch_size: 16
  lr: 3.0e-3
  weight_decay: 1.0e-4
schedule:
  epochs: 30
  max_steps: 0
  eval_every_epochs: 5
augment:
  flip_prob: 0.5
  scale: 0.0                             # random zoom: a window of 1/(1 + U(0, scale)) of the image
  rotation_deg: 0.0
  rotation_prob: 0.0
  shift: 0.0
  color_prob: 0.8
  blur_prob: 0.2
  noise_prob: 0.2
  jpeg_prob: 0.3
  occlusion_prob: 0.0
output:
  dir: cache/runs
