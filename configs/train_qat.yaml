# Quantization-aware fine-tuning (training/qat.py) of a trained keypoint model, so that its INT8
# export passes the zoo's accuracy gate: `make qat CLASS=chair` after `make train CLASS=chair`.
# Same data, crops and augmentation as the float run; small learning rate, short run (about
# 32 min on one CPU core). model.* must match the float run's (input size included).
# Measured (docs/export.md): the zoo's chair passed the INT8 gate after 1200 steps at lr 1e-4
# (ranges frozen at 600); the table needed these defaults (1200 steps left a 2-point drop).
name: "{cls}_qat"
seed: 0
data:
  root: cache/datasets/{cls}      # DIR with images/<split>/, annotations/<split>.json
  extra_roots: []                 # more datasets whose train split joins the training set
  val_root: null                  # validation from this dataset instead of root's
  cls: chair
  train_split: train
  val_split: val
  workers: 1                      # on 2 cores one worker keeps up (training/bench.py)
  turns: none                     # label: crops turned upright by quarter turns (configs/train.yaml)
model:
  backbone: mobilenet_v3_small
  head: deconv                    # deconv (ConvTranspose 4x4/2) or upsample (nearest 2x + 3x3 conv)
  head_channels: [128, 128, 128]
  input_width: 128                # multiples of 32 (backbone stride)
  input_height: 192
  backbone_weights: null          # local torchvision MobileNetV3 ImageNet state_dict, if you have one
  init_from: cache/runs/{cls}_small/best.pt   # the float model to fine-tune
codec:
  sigma: 1.5                      # heatmap cells (stride 4)
  blur_kernel: 5                  # DARK modulation when decoding network output
crop:
  padding: 1.25
optim:
  batch_size: 32                  # total over all processes
  lr: 2.0e-4
  weight_decay: 1.0e-4
  grad_clip: 0.0
schedule:
  type: cosine                    # cosine or step
  steps: 2400                     # run length in steps; 0: use epochs
  epochs: 40
  warmup_steps: 50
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
  downscale_range: [0.2, 0.5]
qat:                              # quantization-aware fine-tuning (training/qat.py; configs/train_qat.yaml)
  enabled: true
  freeze_observers_step: 1600     # activation ranges stop moving after this step (0: never)
  distill_weight: 0.0             # weight of the MSE to the float (init_from) model's heatmaps, a teacher (0: none)
eval:
  every_epochs: 1000              # validate at the end only
output:
  dir: cache/runs
  log_every: 20
  checkpoint_every: 500
