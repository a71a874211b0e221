# Model zoo export (export/zoo.py, `make export-jetson`). Override any value with --set key=value.
out: cache/zoo                    # the zoo folder: ONNX models, cards, checkpoints, SHA256SUMS, README.md, build_engines.sh
opset: 17
# What made this export, copied into every card (`python -m pipeline` fills it; docs/recipes.md).
recipe:
  name: null                      # the recipe's name (configs/recipes/<name>.yaml)
  file: null
  sha256: null
  provenance: null                # the recipe's provenance.json: each stage's wall time and machine
classes:
  # One entry per keypoint class, as `make train CLASS=<class>` and `make qat CLASS=<class>` write
  # them. A class whose checkpoint is missing is skipped with a message; null: left out. Data paths
  # left null come from the checkpoint's own run config (data.root/annotations/<split>.json, or
  # data.val_root for validation).
  chair:
    checkpoint: cache/runs/chair_small/last.pt
    # Quantization-aware fine-tuned copy (configs/train_qat.yaml, `make qat`) that INT8 candidates
    # with `from: qat` quantize; missing or null: those candidates are skipped. The gate still
    # compares with this entry's FP32 model.
    qat_checkpoint: cache/runs/chair_qat/last.pt
    qat_compute: null               # free text into the cards where no recipe records the compute
    compute: null                   # the same for the checkpoint
    # The class's turn model (training.orientation): the quarter turn that sets each box's object
    # upright before the keypoint crop. Exported beside the keypoint models as turn_<class>_fp32.onnx;
    # every keypoint file is then evaluated (and gated) with its turns, and without them as
    # metrics.without_turn_model. null: none.
    turn_checkpoint: null
    turn_compute: null
    turn_min_prob: 0.5              # a turn other than 0 is taken only at this probability or more
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
  table:
    checkpoint: cache/runs/table_small/last.pt
    qat_checkpoint: cache/runs/table_qat/last.pt
    qat_compute: null
    compute: null
    turn_checkpoint: null
    turn_compute: null
    turn_min_prob: 0.5
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
segmentation:
  # The segmentation network (training.segmentation, `make segment`) as segmentation_<precision>.onnx;
  # null (or a missing file) skips it with a message. Validation and calibration images come from
  # the data.sets of the checkpoint's run config.
  checkpoint: cache/runs/seg_small/last.pt
  compute: null                   # free text into the cards where no recipe records the compute
  # Export for another input size than training's (fully convolutional); null: the checkpoint's.
  # 480x352 keeps more pixels of small far objects than the training size 320x240 (docs/export.md).
  input_width: 480
  input_height: 352
  compare_images: 8               # validation images for the PyTorch vs onnxruntime check
  eval_batch_size: 8
  eval_threads: 0                 # onnxruntime threads while evaluating (0: library default)
  instance_images: 0              # box AP of the instances (training.segmentation.evaluate_instances, when it
                                  # exists) on the first N validation images of each set; 0: all
  calibration_images: 32          # INT8: whole training images (measured: the whole export peaked at 2.3 GB
                                  # with minmax and percentile on 32 images at 320x240)
  calibration_batch_size: 4
  calibration_seed: 0             # also draws the comparison images
  # INT8 candidates tried; the best mIoU among those that pass the gate is published; [] skips INT8.
  # Each: a calibration method (minmax, percentile, entropy) or {calibrate: M, float_ends: bool,
  # float_se: bool} (export.quantize: stem and last conv / squeeze-and-excitation blocks left float).
  int8_candidates: [percentile, {calibrate: percentile, float_ends: true}, {calibrate: percentile, float_se: true}]
  int8_max_miou_drop_points: 1.5  # the gate: INT8 validation mIoU at most this many points below FP32
calibration:
  split: train                    # calibrate on training crops, judge on validation crops
  count: 128                      # crops (percentile held ~3.9 GB, minmax ~1.2 GB at 256x192)
  batch_size: 8
  seed: 0
int8:
  max_ap_drop_points: 1.5         # the gate: INT8 OKS AP at most this many points below FP32
  # Tried in order; the best OKS AP among those that pass the gate is published.
  # deconv: per_tensor (TensorRT-safe), exclude (ConvTranspose stays float), per_channel (axis 1, TensorRT risk),
  #   subpixel (rewritten as Conv 3x3 + DepthToSpace: per-channel axis-0 weights, TensorRT-safe; docs/export.md)
  # float_ends / float_se: the stem and last convolution / the squeeze-and-excitation blocks stay float
  # (TensorRT runs them in FP16); conv_only / float_conv_outputs: see export.quantize.quantize_int8;
  # from: checkpoint (default) or qat
  candidates:
    # Post-training quantization of the published FP32 model, onnxruntime's default Q/DQ placement
    - {calibrate: minmax, deconv: per_tensor}
    # ... with TensorRT's placement: only convolution inputs and weights rounded (conv_only,
    # float_conv_outputs); Add / Mul / HardSwish / pooling and the heatmaps stay float (FP16 on TensorRT)
    - {calibrate: percentile, deconv: per_tensor, conv_only: true, float_conv_outputs: true}
    # from: qat - the quantization-aware fine-tuned checkpoint (classes.<c>.qat_checkpoint)
    - {calibrate: minmax, deconv: per_tensor, conv_only: true, float_conv_outputs: true, from: qat}
    - {calibrate: percentile, deconv: per_tensor, conv_only: true, float_conv_outputs: true, from: qat}
    # ... calibrated on 512 crops instead of calibration.count (calibration_count: its own draw from
    # calibration.seed): the draw of 128 crops moves the INT8 AP by up to 1.5 points, 512 by 0.3
    # (docs/export.md); percentile holds about 4x the memory of 128 crops
    - {calibrate: percentile, deconv: per_tensor, conv_only: true, float_conv_outputs: true, from: qat, calibration_count: 512}
evaluation:
  batch_size: 16
  threads: 0                      # onnxruntime threads while evaluating (0: library default)
  compare_crops: 32               # validation crops for the PyTorch vs onnxruntime check
  flip_test: true                 # also measure OKS AP with the flip test (cards: metrics.flip_test; gated too)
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
  seg_max_batch: 1                # the segmentation engine: one whole image per frame (min = opt = 1)
