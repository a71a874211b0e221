out: assets/zoo
opset: 17
classes:
  chair:
    checkpoint: cache/runs/chair_small/best.pt
    compute: 2-core Intel Xeon CPU, no GPU, 1 thread; 3400 steps x batch 32 (configs/train.yaml),
      about 41 min wall
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
  table:
    checkpoint: cache/runs/table_small/best.pt
    compute: 2-core Intel Xeon CPU, no GPU, 1 thread; 3400 steps x batch 32 (configs/train.yaml),
      about 41 min wall
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
segmentation:
  checkpoint: null
calibration:
  split: train
  count: 128
  batch_size: 8
  seed: 0
int8:
  max_ap_drop_points: 1.5
  candidates:
  - calibrate: minmax
    deconv: per_tensor
  - calibrate: percentile
    deconv: per_tensor
  - calibrate: minmax
    deconv: exclude
evaluation:
  batch_size: 16
  threads: 0
  compare_crops: 32
latency:
  threads: 1
  batch_sizes:
  - 1
  - 6
  warmup: 10
  runs: 50
engines:
  min_batch: 1
  opt_batch: 6
  max_batch: 12
  workspace_mib: 1024
