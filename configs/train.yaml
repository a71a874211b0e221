# Keypoint training on this project's CPU machines (2 cores): a chair model in about an hour.
# Settings chosen by measurement (docs/training.md): MobileNetV3-Small, 128-channel head,
# 192x128 input. Paper-scale settings for GPUs: configs/train_paper.yaml.
name: "{cls}_small"                # {cls} becomes data.cls
seed: 0
data:
  root: cache/datasets/{cls}      # DIR with images/<split>/, annotations/<split>.json
  extra_roots: []                 # more datasets whose train split joins the training set
  val_root: null                  # validation from this dataset instead of root's (e.g. rendered on its own)
  cls: chair
  train_split: train
  val_split: val
  workers: 1                      # on 2 cores one worker keeps up (training/bench.py)
  turns: none                     # label: crops turned upright by quarter turns from the 3D labels (lying objects)
  min_keypoints: 2                # a training sample (a useful crop, scenegen.coco.useful) has at least this many
  min_box_px: 16                  #   keypoints with v > 0 and a box at least this wide and tall in its image
model:
  backbone: mobilenet_v3_small
  head: deconv                    # deconv (ConvTranspose 4x4/2) or upsample (nearest 2x + 3x3 conv)
  head_channels: [128, 128, 128]
  input_width: 128                # multiples of 32 (backbone stride)
  input_height: 192
  backbone_weights: null          # local torchvision MobileNetV3 ImageNet state_dict, if you have one
  init_from: null                 # warm start: a checkpoint of an earlier run of this class
loss:
  symmetry: rule                  # rule: the labels as the dataset's camera-facing rule made them; best: each
                                  #   sample's loss is the minimum over its object's symmetry group (tables),
                                  #   and validation matches with the best labelling too (docs/training.md)
codec:
  sigma: 1.5                      # heatmap cells (stride 4)
  blur_kernel: 5                  # DARK modulation when decoding network output
crop:
  padding: 1.25
optim:
  batch_size: 32                  # total over all processes
  lr: 2.0e-3
  weight_decay: 1.0e-4
  grad_clip: 0.0
schedule:
  type: cosine                    # cosine or step
  steps: 6500                     # run length in steps (~1 h at ~60 crops/s, batch 32); 0: use epochs
  epochs: 40
  warmup_steps: 200
  min_factor: 0.01
  milestones: [0.7, 0.9]          # step schedule: fractions of the run (or step numbers)
  gamma: 0.1
  max_steps: 0                    # stop early at this step (0: run all epochs)
augment:
  flip_prob: 0.5
  scale: 0.25
  rotation_deg: 30.0
  rotation_prob: 0.6
  shift: 0.1
  color_prob: 0.8
  blur_prob: 0.2
  noise_prob: 0.2
  jpeg_prob: 0.3
  occlusion_prob: 0.3
  downscale_prob: 0.0             # shrink the crop by a factor in downscale_range and enlarge it back
  downscale_range: [0.2, 0.5]     #   (far objects come at a fraction of the pixels; docs/training.md)
qat:                              # quantization-aware fine-tuning (training/qat.py; configs/train_qat.yaml)
  enabled: false
  freeze_observers_step: 0        # activation ranges stop moving after this step (0: never)
  distill_weight: 0.0             # QAT only: weight of the MSE to the float (init_from) model's heatmaps (0: none)
eval:
  every_epochs: 5
output:
  dir: cache/runs
  log_every: 20
  checkpoint_every: 500
