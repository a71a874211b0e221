# Paper-scale keypoint training (Hau et al. 2022 / SimpleBaseline settings) for GPU machines:
# MobileNetV3-Large, 256-channel head, 256x192 input, the full generated dataset, step decay.
#   torchrun --nproc_per_node 4 -m training.train --config configs/train_paper.yaml --set data.cls=table
# The values below change configs/train.yaml.
base: train.yaml
name: "{cls}_paper"
data:
  workers: 8                      # per process
model:
  backbone: mobilenet_v3_large
  head_channels: [256, 256, 256]
  input_width: 192
  input_height: 256
codec:
  sigma: 2.0
  blur_kernel: 11                 # DARK's modulation at 64x48 heatmaps
optim:
  batch_size: 256                 # total over all processes
schedule:
  type: step
  steps: 0                        # 0: the run is `epochs` long
  epochs: 140
  warmup_steps: 500
  min_factor: 0.0
  milestones: [0.643, 0.857]      # epochs 90 and 120 of 140 (fractions of the run; >= 1: step numbers)
augment:
  scale: 0.35
  rotation_deg: 45.0
  shift: 0.15
  occlusion_prob: 0.4
output:
  log_every: 50
  checkpoint_every: 2000
