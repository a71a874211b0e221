out: assets/zoo
opset: 17
classes:
  chair:
    checkpoint: cache/runs/chair_i14/last.pt
    qat_checkpoint: cache/runs/chair_qat_j15/last.pt
    qat_compute: '2-core Intel Xeon CPU, no GPU, both cores: 2400 quantization-aware
      steps x batch 32 (lr 2e-4, warm-up 50, cosine, ranges frozen at step 1600) on
      the same 3468 images, from chair_i14 (chair_qat_j15, about 37 min wall); configs/train_qat.yaml'
    compute: '2-core Intel Xeon CPU, no GPU, 1 thread: four runs (3400, 4000, 4000
      and 3500 steps x batch 32 on 480, 960, 1920 and 2760 images, about 3 h in all:
      the fourth run''s model), then warm-started from that model''s FP32 ONNX file
      for 1000 steps at lr 1e-4 on 576 images of generator 0.1.1 (chair_e_lowlr, about
      17 min), then 1200 steps x batch 32 at lr 2e-4 on 840 images (two further renders,
      chair_f, about 35 min wall beside other work); configs/train.yaml; then 1200
      steps x batch 32 at lr 2e-4 (warm-up 50, cosine) on 1392 images (r360e and r360g,
      chair_g13, 12 min on both cores), then 2000 steps x batch 32 at lr 2e-4 (warm-up
      50, cosine) on 3468 images / 13674 crops (r360e, r360g and r360h, chair_i14,
      20 min on both cores)'
    turn_checkpoint: cache/runs/turn_chair_s19/last.pt
    turn_compute: 2-core AMD EPYC CPU, no GPU, both cores; 1200 steps x batch 64 at
      lr 1e-3 (warm-up 50, cosine) at 128x128 on chair_r360t (600 images / 50 scenes
      of generator seed 17000, the 24-per-style object pool, scene.tip_prob 0.25),
      every crop turned by a random quarter turn and half of them mirrored; backbone
      from the zoo's keypoints_chair_fp32.onnx; last step, no checkpoint selection;
      training.orientation train, 18 min wall
    turn_min_prob: 0.5
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
  table:
    checkpoint: cache/runs/table_j15/last.pt
    qat_checkpoint: cache/runs/table_qat_j15/last.pt
    qat_compute: '2-core Intel Xeon CPU, no GPU, both cores: 1200 quantization-aware
      steps x batch 32 (lr 2e-4, ranges frozen at step 800, distilled from table_j15
      with qat.distill_weight 1.0) on the same 1440 images at 224x224, from table_j15
      (table_qat_j15, about 33 min wall); configs/train_qat.yaml'
    compute: '2-core Intel Xeon CPU, no GPU, 1 thread: four runs (3400, 4000, 4000
      and 2500 steps x batch 32 on 504, 864, 1344 and 2196 images, 160x160 from the
      second run, about 2.7 h in all: the fourth run''s model), then warm-started
      from that model''s FP32 ONNX file for 800 steps at lr 1e-4 on 432 images of
      generator 0.1.1 (table_e_lowlr, about 14 min), then 1200 steps x batch 32 at
      lr 2e-4 on 852 images (two further renders, table_f, about 30 min wall beside
      other work); then 1200 steps x batch 32 at lr 2e-4 (warm-up 50, cosine) on the
      same 852 images at 224x224 input instead of 160x160, from table_f (table_h224b,
      23 min wall on both cores); configs/train.yaml; then 1500 steps x batch 32 at
      lr 2e-4 (warm-up 50, cosine) at 224x224 on 1440 images (r360e and r360g, table_j15,
      43 min wall on both cores, partly beside the chair export)'
    turn_checkpoint: null
    turn_compute: null
    turn_min_prob: 0.5
    val_ann: null
    val_images: null
    calib_ann: null
    calib_images: null
segmentation:
  checkpoint: cache/runs/seg_g/last.pt
  compute: '2-core Intel Xeon CPU, no GPU, 1 thread: 30 epochs x batch 16 on 984 images
    (seg_small, about 41 min wall), then warm-started 8 epochs on 1824 images with
    random zoom (seg_b, about 20 min wall), then 6 epochs at lr 1e-3 on 3264 images
    (seg_c, about 48 min wall beside two other trainings), all at 320x240; then warm-started
    from seg_c''s 480x352 FP32 export (the zoo''s previous model, model.init_from=...onnx)
    for 4 epochs x batch 16 at lr 5e-4 on 1008 images of generator 0.1.1 at 480x352
    with random zoom 0.5 (seg_f, about 17 min wall beside two renders); configs/segment.yaml,
    docs/training.md; then warm-started from seg_f for 3 epochs x batch 16 at lr 5e-4
    on the 1692 images of two further renders (840 chair, 852 table, generator 0.1.1)
    plus 1928 recording frames (162 recordings of the five scenarios, 3 frame-sets
    x 4 corner cameras at 480x360, train-split objects, seeds 2000-2164, cache/recordings_train;
    seg_g, 25 min wall on 2 cores, data rendered in about 50 min on 2 cores); docs/training.md'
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
  - percentile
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
  - calibrate: percentile
    deconv: per_tensor
    conv_only: true
    float_conv_outputs: true
    from: qat
    calibration_count: 512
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
