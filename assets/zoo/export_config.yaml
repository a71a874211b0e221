out: assets/zoo
opset: 17
classes:
  chair:
    checkpoint: cache/runs/chair_d/best.pt
    qat_checkpoint: cache/runs/chair_qat_d2/best.pt
    qat_compute: '2-core Intel Xeon CPU, no GPU, 1 thread: 1600 quantization-aware
      steps x batch 32 (lr 2e-4, ranges frozen at step 1000) on the same 2760 images,
      from chair_d (chair_qat_d2, about 21 min wall beside other work; a 1000-step
      copy lost 2.0 points and was refused); configs/train_qat.yaml'
    compute: '2-core Intel Xeon CPU, no GPU, 1 thread: 3400 steps x batch 32 on 480
      images (chair_small, about 41 min wall), then warm-started 4000 steps x batch
      32 on 960 images (chair_b, about 47 min wall), then 4000 steps x batch 32 on
      1920 images (chair_c, about 50 min wall), then 3500 steps x batch 32 on 2760
      images (chair_d, round d adds 840 images of seed 9000, about 39 min wall beside
      another training); configs/train.yaml'
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
  table:
    checkpoint: cache/runs/table_d/best.pt
    qat_checkpoint: cache/runs/table_qat_d/best.pt
    qat_compute: '2-core Intel Xeon CPU, no GPU, 1 thread: 1000 quantization-aware
      steps x batch 32 (lr 2e-4, ranges frozen at step 600) on the same 2196 images
      at 160x160, from table_d (table_qat_d, about 14 min wall beside another training);
      configs/train_qat.yaml'
    compute: '2-core Intel Xeon CPU, no GPU, 1 thread: 3400 steps x batch 32 on 504
      images at 128x192 (table_small, about 41 min wall), then warm-started 4000 steps
      x batch 32 on 864 images at 160x160 (table_b, about 50 min wall), then 4000
      steps x batch 32 on 1344 images at 160x160 (table_c, about 45 min wall), then
      2500 steps x batch 32 on 2196 images at 160x160 (table_d, round d adds 852 images
      of seed 9000, about 28 min wall beside another training); configs/train.yaml'
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
segmentation:
  checkpoint: cache/runs/seg_f/last.pt
  compute: '2-core Intel Xeon CPU, no GPU, 1 thread: 30 epochs x batch 16 on 984 images
    (seg_small, about 41 min wall), then warm-started 8 epochs on 1824 images with
    random zoom (seg_b, about 20 min wall), then 6 epochs at lr 1e-3 on 3264 images
    (seg_c, about 48 min wall beside two other trainings), all at 320x240; then warm-started
    from seg_c''s 480x352 FP32 export (the zoo''s previous model, model.init_from=...onnx)
    for 4 epochs x batch 16 at lr 5e-4 on 1008 images of generator 0.1.1 at 480x352
    with random zoom 0.5 (seg_f, session 7, about 17 min wall beside two renders);
    configs/segment.yaml, docs/training.md item 7'
  input_width: 480
  input_height: 352
  compare_images: 8
  eval_batch_size: 8
  eval_threads: 0
  instance_images: 0
  calibration_images: 32
  calibration_batch_size: 4
  calibration_seed: 0
  int8_candidates:
  - calibrate: percentile
    float_ends: true
  - calibrate: percentile
    float_se: true
  int8_max_miou_drop_points: 1.5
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
    conv_only: true
    float_conv_outputs: true
  - calibrate: minmax
    deconv: per_tensor
    conv_only: true
    float_conv_outputs: true
    from: qat
  - calibrate: percentile
    deconv: per_tensor
    conv_only: true
    float_conv_outputs: true
    from: qat
evaluation:
  batch_size: 16
  threads: 0
  compare_crops: 32
  flip_test: true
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
  seg_max_batch: 1
