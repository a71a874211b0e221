# Model zoo export (export/zoo.py, `make export-jetson`). Override any value with --set key=value.
out: assets/zoo                   # the zoo folder: ONNX models, cards, SHA256SUMS, README.md, build_engines.sh
opset: 17
classes:
  # One entry per keypoint class; its checkpoint must exist. Data paths left null come from the
  # checkpoint's own run config (data.root/annotations/<split>.json and data.root/images/<split>).
  chair:
    checkpoint: cache/runs/chair_small/best.pt
    # the compute that trained the checkpoint, copied into the cards (free text)
    compute: "2-core Intel Xeon CPU, no GPU, 1 thread; 3400 steps x batch 32 (configs/train.yaml), about 41 min wall"
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
  table:
    checkpoint: cache/runs/table_small/best.pt
    # the compute that trained the checkpoint, copied into the cards (free text)
    compute: "2-core Intel Xeon CPU, no GPU, 1 thread; 3400 steps x batch 32 (configs/train.yaml), about 41 min wall"
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
segmentation:
  checkpoint: null                # detection/segmentation checkpoint; skipped with a message when absent
calibration:
  split: train                    # calibrate on training crops, judge on validation crops
  count: 128                      # crops (percentile held ~3.9 GB, minmax ~1.2 GB at 256x192)
  batch_size: 8
  seed: 0
int8:
  max_ap_drop_points: 1.5         # the gate: INT8 OKS AP at most this many points below FP32
  # Tried in order; the best OKS AP among those that pass the gate is published.
  # deconv: per_tensor (TensorRT-safe), exclude (ConvTranspose stays float), per_channel (axis 1, TensorRT risk)
  candidates:
    - {calibrate: minmax, deconv: per_tensor}
    - {calibrate: percentile, deconv: per_tensor}
    - {calibrate: minmax, deconv: exclude}
evaluation:
  batch_size: 16
  threads: 0                      # onnxruntime threads while evaluating (0: library default)
  compare_crops: 32               # validation crops for the PyTorch vs onnxruntime check
latency:
  threads: 1
  batch_sizes: [1, 6]
  warmup: 10
  runs: 50
engines:                          # build_engines.sh: the dynamic batch range and builder memory
  min_batch: 1
  opt_batch: 6
  max_batch: 12
  workspace_mib: 1024
