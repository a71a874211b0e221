# Multi-camera RGB-D recordings in the BEHAVE layout (scenegen/recording.py, docs/recordings.md).
# Override any value with --set key=value; --scenario, --seed, --frames, --cameras, --width,
# --height and --no-depth-noise are shortcuts for the keys below.
scenario: chair_hand      # one of scenegen/scenarios.py: chair_hand chair_sit chair_sit_alike two_chairs table_moved lab far
seed: null                # null: the scenario's own seed; held-out evaluation seeds are 1000 and up
frames: 10                # frame-sets (every camera at one stamp)
period_s: 1.0             # stamps t0001.000, t0002.000, ... like BEHAVE's 1 Hz image release
width: 640
height: 480
jpeg_quality: 90
pointcloud_table: true    # write calibs/intrinsics/<k>/pointcloud_table.npy (BEHAVE's ray table: its loader needs it; edgemap's reader falls back to K)
date: Date01              # calibs/<date>/ and the sequence name <date>_<sub>_<obj>_<action>
subject: Sub01
objects:
  catalogue: assets/objects/catalogue.json
  split: test             # objects never seen in training
cameras:
  count: 4                # static smart sensors, one towards each room corner
  sensor: realsense_d455_color   # scenegen.scene.SENSORS: horizontal field of view
  height: [2.0, 2.8]      # mount height, metres
  pitch_deg: [15, 50]     # looking down at the central area
  wall_inset_m: 0.15      # distance kept from the walls
  yaw_jitter_deg: 8       # spread around the corner directions
  aim_jitter_m: 0.15      # the aim point scatters this much around the objects' centre
  aim_height_m: 0.4
depth_noise:
  enabled: true           # scenegen/depthnoise.py (RealSense-like stereo noise and dropouts)
labels:                   # keypoint visibility, as in configs/dataset.yaml
  depth_tolerance_m: 0.02
  depth_tolerance_px: 3
  mask_radius_px: 1
scene:                    # room, materials and clutter as configs/dataset.yaml (targets, people and
                          # cameras come from the scenario)
  room: {width: [4.0, 5.5], depth: [4.0, 5.5], height: [2.7, 3.2], l_shape_prob: 0.0}
  window_prob: 0.6
  distractors: [3, 6]
  lights: [2, 4]
  light_power: [250, 600]
render:                   # measured in docs/recordings.md
  samples: 2
  denoiser: oidn
  denoise_prefilter: FAST
  max_bounces: 2
  light_threshold: 0.01
  threads: 0
  device: CPU             # CPU | CUDA | OPTIX (Cycles on an NVIDIA GPU)
