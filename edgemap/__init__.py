"""The project's contract: what every stage shares and every file format's reader and writer.

The keypoint schema, object folders, geometry, the 84-byte object messages, the heatmap decode
and the box-to-crop warp (topdown), stage configs, atomic file writes, camera calibration,
TRACKS.jsonl, recordings in the BEHAVE layout and the MCAP message log. Light by design: numpy,
scipy, OpenCV, PyYAML and trimesh, never torch or bpy, so the Jetson's runtime, the renderer,
the trainers and the exporter all import the same definitions (docs/formats/).
"""
