# Keypoint dataset generator (scenegen/dataset.py). Override any value with --set key=value.
seed: 1000                # scene seed = seed + scene index (val: seed + val_seed_offset + index)
val_seed_offset: 1000000
sizes:                    # images per split for --size; --size N gives N train and N/5 val images
  small: {train: 200, val: 40}
  paper: {train: 13000, val: 2500}
objects:
  # Either a catalogue of the object library with train/val splits ...
  catalogue: assets/objects/catalogue.json
  train_split: train
  val_split: val
  # ... or explicit object folders (used for both splits when the catalogue is missing).
  folders: []
scene:
  frames: 4               # frames per scene (objects move between frames)
  width: 640
  height: 480
  room: {width: [3.5, 7.5], depth: [3.5, 7.5], height: [2.5, 3.2], l_shape_prob: 0.3}
  window_prob: 0.6
  targets: [3, 6]
  distractors: [3, 8]
  people: [0, 2]
  pose_probs: [0.3, 0.3, 0.15, 0.25]   # stand, walk, sit, push
  lights: [1, 4]
  light_power: [150, 600]              # watts per area light
  tip_prob: 0.08
  move_distance: [0.0, 1.2]            # metres over the scene's frames
  max_turn_deg: 60
  cameras:
    mounted: 2                         # like wall-mounted smart edge sensors
    free: 1                            # freer viewpoints, lower and closer
    mounted_height: [1.8, 2.8]
    mounted_pitch_deg: [20, 45]
    free_height: [0.7, 1.9]
    free_distance: [1.5, 4.0]
render:                   # chosen by measurement, see docs/scenegen.md
  samples: 4
  denoiser: oidn          # none | oidn (OpenImageDenoise with albedo + normal guides)
  denoise_prefilter: FAST # FAST | ACCURATE | NONE
  max_bounces: 2
  light_threshold: 0.01
  threads: 0              # 0: all cores; the CLI sets 1 per worker process
  device: CPU             # CPU | CUDA | OPTIX: Cycles on an NVIDIA GPU (python -m pipeline gpu-round)
  mode: frames            # frames: whole camera frames | crops: per target in view, the camera zoomed onto it
                          #   (the crops section; keypoint training only: segmentation needs whole frames)
  persistent_data: null   # keep Cycles' scene data between the renders of a scene; null: on in crop mode
crops:                    # render.mode=crops (scenegen/crops.py, docs/dataset_format.md)
  width: 144              # 1.125 x the keypoint network's input (configs/train.yaml: 128x192): the trainer's crop
  height: 216             #   (box x crop.padding 1.25 = 120x180 of these pixels) is enlarged only 1.07x to the input
  margin: 1.5             # the object's whole-mesh box times this is the rendered region: room for augmentation
                          #   (as little black fill in the trainer's crops as whole frames give, docs/scenegen.md)
  max_zoom: null          # at most this many crop pixels per camera pixel (smaller crops for far objects); null: no cap
  min_frame_px: 12        # skip an object whose whole-mesh box is smaller in the camera's frame
  per_view: 3.8           # crops per camera frame the size plan expects (3.3-4.1 measured, docs/scenegen.md)
labels:
  min_pixels: 400         # at 640x480; scaled with the image area
  min_keypoints: 2        # visible keypoints (v > 0) an annotation needs
  depth_tolerance_m: 0.02 # a keypoint at most this far behind the rendered surface counts as visible ...
  depth_tolerance_px: 3   # ... plus this many pixel footprints (z / f each), see scenegen/labels.py
  mask_radius_px: 1       # a v=2 keypoint must have its own instance id within this radius
