scenario: two_chairs
seed: 3
frames: 5
period_s: 1.0
width: 480
height: 360
jpeg_quality: 90
pointcloud_table: true
date: Date01
subject: Sub01
objects:
  catalogue: assets/objects/catalogue.json
  split: test
cameras:
  count: 4
  sensor: realsense_d455_color
  height:
  - 2.0
  - 2.8
  pitch_deg:
  - 15
  - 50
  wall_inset_m: 0.15
  yaw_jitter_deg: 8
  aim_jitter_m: 0.15
  aim_height_m: 0.4
depth_noise:
  enabled: true
labels:
  depth_tolerance_m: 0.02
  depth_tolerance_px: 3
  mask_radius_px: 1
scene:
  room:
    width:
    - 4.0
    - 5.5
    depth:
    - 4.0
    - 5.5
    height:
    - 2.7
    - 3.2
    l_shape_prob: 0.0
  window_prob: 0.6
  distractors:
  - 3
  - 6
  lights:
  - 2
  - 4
  light_power:
  - 250
  - 600
render:
  samples: 2
  denoiser: oidn
  denoise_prefilter: FAST
  max_bounces: 2
  light_threshold: 0.01
  threads: 0
