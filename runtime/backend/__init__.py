"""The backend: synchronisation of the sensors' frames, weighted fusion of their views,
tracking, the per-object sub-maps, the rerun view and the state file for restarts. Imports no
edge module."""
