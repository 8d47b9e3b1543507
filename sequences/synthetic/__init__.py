"""Synthetic event-camera sequences: analytic textured scenes, a numba ray caster and an ESIM simulator.

* :mod:`sequences.synthetic.scene`: primitives (rectangles, boxes, cylinders) with procedural log
  intensity textures, stored as flat arrays; ``street_scene`` (DSEC-like), ``street_scene_along``
  (the same street laid along any ground track) and ``room_scene`` (MVSEC indoor_flying-like)
  generators and matching camera paths.
* :mod:`sequences.synthetic.render`: ``render`` (log intensity and depth of raw sensor pixels),
  ``pixel_rays``, ``render_depth_pinhole``.
* :mod:`sequences.synthetic.esim`: ``simulate_events`` / ``simulate`` (adaptive-rendering ESIM),
  ``simulate_stereo``, ``ground_truth_depth`` and the per-pixel ``LogIntensityEventEmitter``.
* :mod:`sequences.synthetic.camera_presets`: ``load_camera_preset`` (DSEC zurich_city_04 and MVSEC
  indoor_flying stereo calibrations, shipped as YAML in ``presets/``).

World frame of the generated scenes: z up, the ground at z = 0; cameras use OpenCV axes.
"""

from sequences.synthetic.camera_presets import StereoCameraPreset, camera_preset_names, load_camera_preset
from sequences.synthetic.esim import (
    EventSimConfig,
    EventSimResult,
    EventSimulator,
    LogIntensityEventEmitter,
    ground_truth_depth,
    max_flow_px,
    simulate,
    simulate_events,
    simulate_stereo,
)
from sequences.synthetic.render import PreparedRays, pixel_rays, prepare_rays, render, render_depth_pinhole
from sequences.synthetic.scene import (
    Scene,
    SceneBuilder,
    Texture,
    camera_pose_looking,
    room_scene,
    room_trajectory,
    simplify_path,
    street_scene,
    street_scene_along,
    street_trajectory,
)

__all__ = [
    "EventSimConfig",
    "EventSimResult",
    "EventSimulator",
    "LogIntensityEventEmitter",
    "PreparedRays",
    "Scene",
    "SceneBuilder",
    "StereoCameraPreset",
    "Texture",
    "camera_pose_looking",
    "camera_preset_names",
    "ground_truth_depth",
    "load_camera_preset",
    "max_flow_px",
    "pixel_rays",
    "prepare_rays",
    "render",
    "render_depth_pinhole",
    "room_scene",
    "room_trajectory",
    "simplify_path",
    "simulate",
    "simulate_events",
    "simulate_stereo",
    "street_scene",
    "street_scene_along",
    "street_trajectory",
]
