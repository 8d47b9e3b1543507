"""The layout a recording opens to: the 3D scene, the depth comparison, the events, the plots.

::

    +------------------------------------+-----------------------------+
    | 3D: world (cameras, keyframe DSI,  | events: cam_left | cam_right |
    |     local map, trajectories)       |-----------------------------|
    |                                    | tracker: events | residual  |
    +------------------------------------+-----------------------------|
    | depth  [tab per pose source]       | plots: cost | inliers       |
    | derdnet | mcemvs | gt | confidence |        iterations | ATE     |
    +------------------------------------+-----------------------------+

Entity paths are the ones :class:`viz.rerun_observer.RerunObserver` writes (see its module docstring).
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

SENSOR_TIMELINE = "sensor_time"
KEYFRAME_TIMELINE = "keyframe"

DEFAULT_CAMERAS = ("left", "right")
DEFAULT_POSE_SOURCES = ("gt", "tracked")
DEFAULT_DEPTH_MAPS = ("derdnet", "mcemvs", "gt")
DEFAULT_PLOTS = ("cost", "inliers", "iterations", "ate_so_far_m")


def camera_path(camera: str) -> str:
    """Entity of camera ``camera`` (``Transform3D`` T_world_cam and ``Pinhole``)."""
    return f"world/cam_{camera}"


def keyframe_path(pose_source: str) -> str:
    """Entity of the current reference view built from ``pose_source`` poses (``Transform3D`` T_world_rv)."""
    return f"world/keyframes/{pose_source}"


def make_blueprint(
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    pose_sources: Sequence[str] = DEFAULT_POSE_SOURCES,
    depth_maps: Sequence[str] = DEFAULT_DEPTH_MAPS,
    plots: Sequence[str] = DEFAULT_PLOTS,
    tracked_camera: str = "left",
) -> rrb.Blueprint:
    """The default layout for a run with these cameras, keyframe pose sources, depth maps and plots.

    Views whose entities receive no data (e.g. the ``tracked`` tab of an offline run) stay empty.
    """
    # Depth images back-projected into the 3D view would triple the keyframe cloud (one per method);
    # the DSI points already show it there, so the 3D view keeps only frustums, events and confidence.
    # The tracker's images would sit in the same frustum plane as the window's events
    hidden_in_3d = [
        f"- {camera_path(tracked_camera)}/tracker_events",
        f"- {camera_path(tracked_camera)}/residual",
    ]
    for src in pose_sources:
        hidden_in_3d += [f"- {keyframe_path(src)}/image/depth/**", f"- {keyframe_path(src)}/image/selection"]
    view_3d = rrb.Spatial3DView(name="3D", origin="world", contents=["+ $origin/**", *hidden_in_3d])

    depth_tabs = []
    for src in pose_sources:
        image = f"{keyframe_path(src)}/image"
        row = [
            rrb.Spatial2DView(name=f"{name} ({src} poses)", origin=image, contents=[f"$origin/depth/{name}"])
            for name in depth_maps
        ]
        row.append(
            rrb.Spatial2DView(
                name=f"confidence + selection ({src})",
                origin=image,
                contents=["$origin/confidence", "$origin/selection"],
            )
        )
        depth_tabs.append(rrb.Horizontal(*row, name=f"depth, {src} poses"))

    event_views = [
        rrb.Spatial2DView(name=f"events {cam}", origin=camera_path(cam), contents=["$origin/events"])
        for cam in cameras
    ]
    tracker = camera_path(tracked_camera)
    tracker_views = [
        rrb.Spatial2DView(name="tracker events", origin=tracker, contents=["$origin/tracker_events"]),
        rrb.Spatial2DView(name="tracker residual", origin=tracker, contents=["$origin/residual"]),
    ]
    plot_views = [rrb.TimeSeriesView(name=key, origin=f"plots/{key}") for key in plots]

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(view_3d, rrb.Tabs(*depth_tabs), row_shares=[3, 2]),
            rrb.Vertical(
                rrb.Horizontal(*event_views),
                rrb.Horizontal(*tracker_views),
                rrb.Grid(*plot_views),
                row_shares=[1, 1, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=SENSOR_TIMELINE),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
