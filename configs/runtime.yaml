# Runtime config. The edge sensor node reads `edge:` (runtime/edge/node.py, EdgeConfig; docs/edge.md).
# Override any value with --set edge.KEY=VALUE.
edge:
  tau_dist: 0.15              # m, eq. 2: max skeleton-to-segment distance for an association
  association_keep: 0.5       # eq. 1 over this fraction of the keypoints, the nearest to the segment (1 with
                              #   tau_dist 0.25: the paper's; 0.5: legs the depth lost do not veto a pose; docs/edge.md)
  mask_erode_px: 0            # px, masks shrink by this (0: not; 1 px removed thin legs, docs/edge.md)
  mask_fill: true             # fill each mask's outer contour (wire-frame or holed masks)
  min_depth_m: 0.2            # depth outside [min, max] counts as missing
  max_depth_m: 8.0
  floor_margin: 0.02          # m, segment points this close to the floor are dropped
  voxel_size: 0.015           # m, voxel grid edge for segments
  outlier_k: 12               # statistical outlier filter: neighbours
  outlier_std: 2.0            #   and the std factor
  cluster_radius: 0.05        # m, Euclidean clustering radius
  cluster_merge_m: 0.25       # m, clusters whose nearest point is this close to the largest join it
  min_points: 40              # min segment points after the voxel grid
  cluster_noise_sigmas: 2.0   # the clustering reaches this many stereo-noise sigmas along the ray where that exceeds cluster_radius (0: off; docs/edge.md)
  stereo_baseline_m: 0.095    # m, the depth camera's stereo baseline (D455) ...
  stereo_disparity_sigma_px: 0.08  #   and its sub-pixel matching noise: sigma_z = z^2 sigma / (fx baseline)
  icp_noise_sigmas: 1.0       # ICP's final radius, its fitness radius and the view cost's margin: at least this many sigma_z at the segment's range (0: icp_max_dist_final everywhere)
  floor_threshold: 0.02       # m, RANSAC inlier distance for the floor plane
  floor_iterations: 200
  floor_max_angle_deg: 50.0   # floor normal within this angle of the image's up direction
  floor_stride: 4             # px, depth subsampling for the floor fit
  floor_refresh_frames: 30    # re-estimate the floor every N frames (static cameras)
  upright: true               # make PnP poses upright on the floor
  keypoint_flip_test: true    # also run mirrored crops, average the heatmaps (2x keypoint network time;
                              #   models whose card has output.flip_pairs, as the zoo's; docs/edge.md)
  turn_models: true           # the turn model beside a keypoint model file (turn_<class>_fp32.onnx): lying
                              #   objects cropped turned upright, their poses free of the floor (docs/edge.md)
  pnp_floor_fit: false        # refit the upright PnP pose to its keypoints on the floor (yaw + floor position: the
                              #   keypoints' image rows fix the range; measured mixed, off; docs/edge.md)
  pnp_slide_m: 0.0            # m, slide the upright PnP pose along the line of sight onto its segment (0: off)
  pnp_min_confidence: 0.3     # keypoints below this heatmap maximum are not used
  pnp_reproj_px: 8.0          # RANSAC inlier threshold, px
  pnp_iterations: 300
  model_candidates: 3         # ICP the N models of the class that PnP fits best, keep the lowest view cost (1: PnP's best)
  icp_iterations: 30
  icp_max_dist: 0.15          # m, correspondence distance at the start,
  icp_max_dist_final: 0.03    #   shrinking to this
  icp_model_points: 3000      # points sampled on each model surface
  icp_constrain_floor: true   # ICP only turns about the floor normal and slides on the floor
  icp_visible_only: true      # match only model points that face the camera
  icp_max_points: 600         # segment points the ICP iterations use, an even subset (0: all)
  icp_tolerance: 0.0005       # m, ICP stops once a step moves no corner of the model's box this far
  icp_coarse_stride: 2        # while the ICP radius shrinks (first half), every 2nd point of the subset
  icp_coarse_model_stride: 1  #   and every n-th model sample (1: all; docs/edge.md)
  icp_relative_tolerance: 0.01  # at the final radius, ICP stops once its mean distance changes less than this fraction
  icp_from_model: 0           # > 0: ICP matches this many visible model points to the segment (one tree per segment, never
                              #   rebuilt); 0: each segment point to the visible model side (a tree per iteration; docs/edge.md)
  icp_min_fitness: 0.3        # drop poses whose ICP fitness (fraction of segment points within icp_max_dist_final) is lower
  segment_yaw_hypotheses: 8   # segment mode: yaw starts around the segment's principal axis
  segment_screen_iterations: 6  # > 0: each yaw start gets this many ICP iterations on segment_screen_points points, the best the full ICP
  segment_screen_points: 200
  segment_fallback: false     # segment mode also where a keypoint model gave no pose
  segment_fallback_unassociated: true   # segment mode also for segments eq. 2 leaves without a skeleton (beyond the paper; docs/edge.md)
  segment_fallback_max_models: 1  #   only where the class has at most this many models (0: any; docs/edge.md)
  segment_fallback_person_ratio: 0.2  #   and, for segments whose keypoints gave no PnP pose, where person pixels beside the mask
                              #   are at least this fraction of its pixels (a person hides the keypoints; 0: any; docs/edge.md)
  segment_fallback_unposed_min_score: 0.8  #   and where the detector's score is at least this (online, parts of people called chair
                              #   scored 0.59-0.70; the recording's masks score 1; docs/edge.md)
  max_segment_points: 2000    # points per SegmentMessage
  send_segments: true
  send_static: true           # the static scene view (runtime/edge/staticcloud.py; docs/edge.md): a labelled
                              #   low-resolution depth image, objects and people cleared
  static_period_s: 1.0        # s of frame stamps between two looks at the static view
  static_keepalive_s: 10.0    # s, a view is sent at least this often; between, only when it changed (0: every look)
  static_change_fraction: 0.02  # a view changed when this share of its pixels is new or moved ...
  static_change_m: 0.05       # m, ... by more than this (growing with range, up to 3x at 5 m)
  static_stride: 4            # px, the static view's depth is every 4th pixel (160 x 120 from 640 x 480)
  static_mask_margin_px: 4    # px, object and person masks grow by this before they clear the depth
  static_floor_margin: 0.05   # m, points this close to the floor are labelled floor (labels by geometry: a
                              #   segmenter with floor / wall / ceiling classes labels the view instead)
  static_ceiling_min_height: 1.9  # m, downward-facing points this high are labelled ceiling
  static_wall_min_height: 1.8 # m, a vertical plane reaching this high (and 1 m wide) is a wall
  seed: 0

# The zoo's segmentation as the detector (runtime/edge/segmentation.py OnnxSegmenter; docs/edge.md).
segmenter:
  min_pixels: 150             # px at 640x480, scaled with the image area: smaller class-pixel clusters are no instance
  cluster_radius: 0.05        # m, Euclidean clustering of each class's depth points into instances
  stride: 3                   # px, clustering runs on every stride-th pixel (the rest join their nearest);
                              #   3 px and 150 px find more far chairs than 2 px and 200 px (docs/edge.md)
  grow: true                  # grow instances over the depth points of the same object the network missed
  grow_shared: false          #   one clustering of a class's candidates for all its seeds (faster; docs/edge.md)
  cluster_noise_sigmas: 0.0   # > 0: the instance clustering reaches this many stereo-noise sigmas along the ray (as edge.cluster_noise_sigmas; 0: off, docs/edge.md)
  stereo_baseline_m: 0.095    # m, as edge.stereo_baseline_m
  stereo_disparity_sigma_px: 0.08  # px, as edge.stereo_disparity_sigma_px
  class_weights: {chair: 10, table: 10, person: 6}   # prior shift (docs/edge.md): class probability times this before the per-pixel decision; {}: none

# The sensor links (runtime/security.py; docs/security.md): zenoh's TLS, user/password
# authentication and access control. Off by default (plain tcp/ on 127.0.0.1); `runtime launch`
# keeps its own children on plain loopback whatever is set here. Paths are relative to the
# working directory (in a deployment file's config: to that file). Flags: --tls-ca, --tls-cert, --tls-key.
transport:
  tls:
    enabled: false            # every endpoint tls/HOST:PORT; no plain tcp link is opened or accepted
    root_ca: null             # CA certificate (PEM) that signed the backend's and the sensors' certificates
    certificate: null         # this machine's certificate (PEM): the backend's server certificate or a sensor's client one
    private_key: null         #   and its private key (PEM)
    mutual: true              # mutual TLS: the backend admits only sensors with a certificate of the CA
    verify_name: true         # a sensor checks that the backend's certificate names the host it connects to
  auth:
    user: null                # sensor: its user name (zenoh usrpwd)
    password_file: null       # sensor: a file holding its password
    users_file: null          # backend: one `user:password` line per sensor
  access_control:
    enabled: false            # backend: sensor <id> may publish only on edgemap/sensors/<id>/..., nobody else at all
    common_name: "edgemap-sensor-{id}"   # the certificate common name of sensor <id> (mutual TLS)
    username: "sensor-{id}"              # the user name of sensor <id> (auth.users_file)
    interfaces: []            # if given, the sensors must also come in on one of these network interfaces
    ros2_consumers: []        # certificate common names / user names of ROS 2 consumers (e.g. [ros2-consumer]): may receive the ROS 2 output only

# The backend (runtime/backend/node.py; docs/backend.md). Override with --set backend.KEY=VALUE.
backend:
  sync:
    tolerance_s: 0.05         # s, frames this close (after offset correction) form one frame-set
    max_lag_s: 1.0            # s, emit a frame-set once the sensors' consensus (second-largest latest stamp) is this much newer (null: never)
    timeout_s: 2.0            # s wall time a frame-set the consensus reached waits for missing sensors (null: forever)
    offsets: {}               # sensor id -> clock offset in s (its stamps minus the common clock)
    estimate_offsets: false   # estimate offsets online from arrival times (live sensors only)
    max_jump_s: 60.0          # s, a stamp this far from the other sensors' latest stamps (their median) is dropped as an outlier (null: off)
    clock_window_s: 10.0      # s, a live sensor's stamp this far from the backend's wall clock is dropped as an outlier (null: off)
    live_sensors: null        # ids of the live sensors (stamps on the wall clock, NTP/PTP): null = a deployment's
                              #   realsense sensors without a recording (none without one); recordings replay old stamps
    alive_s: 5.0              # s of wall time without a frame before a sensor counts as stopped
  fusion:
    cluster_distance: 0.5     # m, views of one object model closer than this are one object
    identity_radius: 0.3      # m, views of one class this close naming different models: the best-supported model keeps them (0: off)
  tracking:
    tau_track: 0.75           # m, gate between a prediction and an observation
    velocity_window: 4        # past positions in the moving-average velocity
    t_lost: 10.0              # s unseen before a track is removed
    n_min: 2                  # hits a tentative track needs within its first n_window frame-sets
    n_window: 3
    confirm_views: 2          # seen by this many cameras at once: confirmed at once
    position_gain: 1.0        # 1 = take the fused position, less blends with the prediction
    rotation_gain: 0.8        # slerp fraction towards the fused orientation,
    rotation_snap_deg: 20.0   #   for turns up to this; larger turns are real, taken as observed
    unique_objects: true      # each --object folder is one physical object: no gate for it
    max_speed: 2.0            # m/s cap on the velocity estimate
  submap:
    voxel_size: 0.05          # m, object-frame voxels
    tau_occ: 3                # points a voxel needs to count as occupied
  icp: false                  # true: refine each fused object by ICP against the merged segments of its views
                              #   (or a mapping of runtime/backend/refine.py's BackendIcpConfig fields; docs/backend.md)
  static_map:                 # the map of the static scene (runtime/backend/staticmap.py; docs/backend.md), with --static-map
    voxel_size: 0.05          # m
    block_resolution: 8       # voxels per block edge (Open3D voxel block grid)
    trunc_voxels: 3.0         # TSDF truncation, in voxels
    weight_cap: 5.0           # TSDF weights are clipped to this: a surface that has gone is carved within a few views
    min_weight: 1.0           # a voxel needs this weight to be part of the map
    depth_max: 8.0            # m, farther depth is not integrated
    object_margin: 0.05       # m, tracked objects' boxes grow by this; what lies inside (but floor) is left out
    views_per_frame_set: 1    # static views integrated per frame-set (about 10 ms each), the rest wait, the newest per sensor (0: all)
    write_period_s: 10.0      # s, live: MAP.ply is rewritten this often (and at the end)
    state_period_s: 10.0      # s, with --state: the map's grid is saved this often (and at the end)
  report_coasting: true       # report confirmed tracks while unseen (views 0, predicted pose)
  idle_exit_s: null           # s without any message before the backend ends (null: run until stopped)
  viz:
    ellipsoid_sigma: 2.0
    show_mesh: true
    show_submap: true
  ros2:                       # ROS 2 messages on the zenoh session (runtime/backend/ros2.py, docs/backend.md "ROS 2")
    enabled: false            # or `--ros2`; the MCAP log (--mcap) holds the same messages either way
    keys: [ros2dds, rmw_zenoh]  # key conventions: zenoh-bridge-ros2dds, rmw_zenoh
    domain_id: 0              # ROS_DOMAIN_ID of the rmw_zenoh keys
    node_name: edgemap_backend  # the node rmw_zenoh's graph shows
    mesh_period_s: 2.0        # s between re-sends of a track's mesh marker (sent when the track appears)
  foxglove:                   # a live Foxglove WebSocket server (runtime/backend/foxglove.py, docs/backend.md "Foxglove")
    enabled: false            # or `--foxglove [HOST:PORT]`
    host: 127.0.0.1           # another address needs transport.tls (wss://) or allow_plain_remote
    port: 8765
    mesh_period_s: 2.0        # s between re-sends of a track's mesh (sent when the track appears)
    allow_plain_remote: false # serve ws:// (no TLS, no access control) on a non-loopback address
  recording:                  # applied by `runtime launch` / `runtime backend --recording`
    sync:
      max_lag_s: null         # nodes replay as fast as they run: wait for every sensor,
      timeout_s: 120.0        #   or give up on a silent one after this long;
      alive_s: null           #   a sensor that is quiet for a while is slow, not stopped
      live_sensors: []
    idle_exit_s: 120.0
    static_map:
      views_per_frame_set: 0  # a recording's frame-sets come as fast as the nodes run: integrate every view
