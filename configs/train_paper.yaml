# Paper-scale keypoint training (Hau et al. 2022 / SimpleBaseline settings) for GPU machines:
# MobileNetV3-Large, 256-channel head, 256x192 input, the full generated dataset.
#   torchrun --nproc_per_node 4 -m training.train --config configs/train_paper.yaml --set data.cls=table
name: "{cls}_paper"
seed: 0
data:
  root: cache/datasets/{cls}
  extra_roots: []
  val_root: null
  cls: chair
  train_split: train
  val_split: val
  workers: 8                      # per process
  turns: none
model:
  backbone: mobilenet_v3_large
  head: deconv
  head_channels: [256, 256, 256]
  input_width: 192
  input_height: 256
  backbone_weights: null          # local ImageNet weights for MobileNetV3-Large, when available
  init_from: null
codec:
  sigma: 2.0
  blur_kernel: 11                 # DARK's modulation at 64x48 heatmaps
crop:
  padding: 1.25
optim:
  batch_size: 256                 # total over all processes
  lr: 2.0e-3
  weight_decay: 1.0e-4
  grad_clip: 0.0
schedule:
  type: step
  steps: 0                        # 0: the run is `epochs` long
  epochs: 140
  warmup_steps: 500
  min_factor: 0.0
  milestones: [0.643, 0.857]      # epochs 90 and 120 of 140 (fractions of the run; >= 1: step numbers)
  gamma: 0.1
  max_steps: 0
augment:
  flip_prob: 0.5
  scale: 0.35
  rotation_deg: 45.0
  rotation_prob: 0.6
  shift: 0.15
  color_prob: 0.8
  blur_prob: 0.2
  noise_prob: 0.2
  jpeg_prob: 0.3
  occlusion_prob: 0.4
  downscale_prob: 0.0             # shrink the crop by a factor in downscale_range and enlarge it back
  downscale_range: [0.2, 0.5]
qat:                              # quantization-aware fine-tuning (training/qat.py; configs/train_qat.yaml)
  enabled: false
  freeze_observers_step: 0
  distill_weight: 0.0
eval:
  every_epochs: 5
output:
  dir: cache/runs
  log_every: 50
  checkpoint_every: 2000
