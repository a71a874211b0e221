# A deployment: the sensors, where they are, the objects, where the backend listens and writes,
# and thresholds over configs/runtime.yaml. Paths are relative to this file
# (docs/formats/cli.md, section Deployment files).
#   runtime backend --deployment configs/deployment_example.yaml
#   runtime edge --deployment configs/deployment_example.yaml --sensor 0     (one per sensor)
# This example plays the BEHAVE sample committed with the tests (tests/fixtures/behave_sample,
# four cameras, three frames) as four "live" sensors on this machine. For
# RealSense cameras, give a sensor `source: realsense` and its `calibration` (YAML with
# sensor_id and T_world_cam; optional `recording` for a .bag/.db3), and put the same cameras
# in the backend's calibration JSON (edgemap/calibration.py).
calibration: ../tests/fixtures/behave_sample/sequences/Date05_Sub02_samplechair_hand
objects:
  - ../tests/fixtures/behave_sample/object/samplechair
backend:
  listen: [tcp/127.0.0.1:7447]
  out: ../out/deployment_example/TRACKS.jsonl
  state: ../out/deployment_example/backend_state.json
  rrd: ../out/deployment_example/map.rrd
  mcap: null
  static_map: null            # MAP.ply: the map of the static scene (docs/formats/static_map.md)
sensors:
  - {id: 0, source: behave, path: ../tests/fixtures/behave_sample, camera: 0, connect: [tcp/127.0.0.1:7447]}
  - {id: 1, source: behave, path: ../tests/fixtures/behave_sample, camera: 1, connect: [tcp/127.0.0.1:7447]}
  - {id: 2, source: behave, path: ../tests/fixtures/behave_sample, camera: 2, connect: [tcp/127.0.0.1:7447]}
  - {id: 3, source: behave, path: ../tests/fixtures/behave_sample, camera: 3, connect: [tcp/127.0.0.1:7447]}
config:
  backend:
    # Recorded sensors replay faster than real time: wait for every camera.
    sync: {max_lag_s: null, timeout_s: 60.0, alive_s: null}
    idle_exit_s: 60.0
