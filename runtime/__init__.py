"""What runs on the sensor network: the edge node (runtime.edge), the backend
(runtime.backend), the frame sources (BEHAVE recordings, RealSense cameras), the zenoh
transport, the zoo lookup and the `runtime` command (edge, backend, launch). Installs with
requirements/runtime.txt alone: no torch, no bpy, no training or export code."""
