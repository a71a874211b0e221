"""ICP on the backend: each fused object refined against the merged point segments of all
the views it was fused from (the paper's third variant, "PnP + ICP (backend)").

The segments already travel to the backend for the voxel sub-maps (SegmentMessage, camera
frame, moved to the world by fusion.to_world); a fused object carries their union. The
refinement is runtime.icp's, the edge's own ICP, with two differences the merged views ask for:
- the visible model side is what faces any of the cameras that saw the object (their centres
  from the calibration), not one camera;
- the update turns the object about its own up axis and slides it across that axis: the
  sensors made their poses upright on their floor, so the fused up axis is the floor normal,
  and the backend needs no floor plane of its own (a lying object keeps the tilt its views
  agree on).
A refined pose replaces the fused one only where its fitness (merged points within
max_dist_final of the model) reaches min_fitness; else the fused pose stays.
Enabled by `backend.icp: true` (configs/runtime.yaml) or `runtime launch --backend-icp`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from edgemap import geometry
from edgemap.config import ConfigError
from runtime import icp


@dataclass
class BackendIcpConfig:
    """`backend.icp`: true / false, or a mapping of these fields (metres, counts)."""

    enabled: bool = False
    iterations: int = 30
    max_dist: float = 0.15  # correspondence distance at the start,
    max_dist_final: float = 0.03  # shrinking to this (also the fitness radius)
    model_points: int = 3000  # samples on each model surface
    max_points: int = 1000  # merged points the iterations use, an even subset (0: all)
    tolerance: float = 0.0005
    coarse_stride: int = 2
    relative_tolerance: float = 0.01
    min_fitness: float = 0.3  # a refined pose with less keeps the fused pose
    min_points: int = 40  # fewer merged points: not refined
    constrain_up: bool = True  # yaw about the object's up axis + slide across it (False: free 6-DoF)
    from_model: int = 0  # runtime.icp.icp's from_model (0: segment -> model correspondences)
    seed: int = 0

    @classmethod
    def from_value(cls, value) -> "BackendIcpConfig":
        if value is None or isinstance(value, bool):
            return cls(enabled=bool(value))
        if not isinstance(value, dict):
            raise ConfigError(f"runtime config: field 'backend.icp' must be true, false or a mapping, got {value!r}")
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(value) - set(known))
        if unknown:
            raise ConfigError(f"runtime config: section 'backend.icp' has unknown keys {unknown}; known: {sorted(known)}")
        out = {}
        for key, v in value.items():
            kind = type(known[key].default)
            if (kind is bool) != isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ConfigError(f"runtime config: field 'backend.icp.{key}' must be "
                                  f"{'true or false' if kind is bool else f'a {kind.__name__} >= 0'}, got {v!r}")
            out[key] = kind(v)
        return cls(**{"enabled": True, **out})


class BackendIcp:
    """Refines fused objects (runtime.backend.fusion.FusedObject) against their merged points.
    models: object id -> ObjectModel; cameras: sensor id -> Camera (T_world_cam)."""

    def __init__(self, cfg: BackendIcpConfig, models: dict, cameras: dict):
        self.cfg, self.models, self.cameras = cfg, models, cameras
        self.rng = np.random.default_rng(cfg.seed)
        self._clouds: dict[int, icp.ModelCloud] = {}
        self.refined = 0  # fused objects whose pose the refinement replaced
        self.kept = 0  # fused objects it left as fused (too few points, low fitness)

    @classmethod
    def from_config(cls, value, models: dict, cameras: dict) -> "BackendIcp | None":
        cfg = BackendIcpConfig.from_value(value)
        return cls(cfg, models, cameras) if cfg.enabled else None

    def refine(self, fused: list) -> list:
        """The fused objects, each with its refined pose where the refinement holds."""
        return [self.refine_one(f) for f in fused]

    def refine_one(self, f):
        model = self.models.get(f.object_id)
        if model is None or f.points is None or len(f.points) < self.cfg.min_points:
            self.kept += 1
            return f
        r = self.fit(model, f.object_id, f.points, f.T_world_object, f.sensors)
        if not r.fitness >= self.cfg.min_fitness:
            self.kept += 1
            return f
        self.refined += 1
        return dataclasses.replace(f, T_world_object=r.T_cam_object)

    def fit(self, model, object_id: int, points: np.ndarray, T_world_object: np.ndarray, sensors) -> icp.IcpResult:
        """runtime.icp.icp of the model at T_world_object (4, 4) against world points (N, 3)
        seen by `sensors`; the result's pose is mesh -> world."""
        c = self.cfg
        eyes = np.array([self.cameras[s].T_world_cam[:3, 3] for s in sorted(set(sensors)) if s in self.cameras])
        return icp.icp(self._cloud(model, object_id), points, T_world_object, c.iterations, c.max_dist,
                       c.max_dist_final, up_frame(model, T_world_object) if c.constrain_up else None, True,
                       c.tolerance, c.max_points, c.coarse_stride, c.relative_tolerance,
                       from_model=c.from_model, eyes=eyes if len(eyes) else None)

    def _cloud(self, model, object_id: int) -> icp.ModelCloud:
        if object_id not in self._clouds:
            self._clouds[object_id] = icp.sample_model(model, self.cfg.model_points, self.rng)
        return self._clouds[object_id]


def up_frame(model, T_world_object: np.ndarray) -> np.ndarray:
    """(4, 4) world pose of a frame whose z is the object's up axis at T_world_object (the
    canonical frame's z, ObjectModel.T_canonical_mesh), origin at the object: runtime.icp's
    constraint frame (yaw about z, translation in x, y)."""
    up_mesh = model.T_canonical_mesh[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    z = T_world_object[:3, :3] @ up_mesh
    z /= np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return geometry.make_T(np.column_stack([x, np.cross(z, x), z]), T_world_object[:3, 3])
