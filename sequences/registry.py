"""Sequences by name: the built-in synthetic ones (generated on demand into a cache) and real drives.

Synthetic sequences are cached under ``$DERD_SLAM_CACHE`` (default ``$XDG_CACHE_HOME/derd-slam`` or
``~/.cache/derd-slam``) in ``synthetic/<name>-<key>``, where the key hashes the full generation spec
and the generator version, so changing either regenerates instead of reusing stale data.

Real data live where the user unpacked them: DSEC drives under ``--data-root`` or ``$DSEC_ROOT``
(``<root>/zurich_city_04_a/...``), MVSEC under ``$MVSEC_ROOT``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from core.errors import InputError
from sequences.sequence import Sequence
from sequences.synthetic.generate import GENERATOR_VERSION, SyntheticSequenceSpec, generate_synthetic_sequence

DEFAULT_SEQUENCE = "synthetic_street"

_STREET = {
    "scene": "street",
    "camera_preset": "dsec_zurich_city_04",
    "protocol": "dsec",
    "gt_max_depth_m": 100.0,
}
_ROOM = {"scene": "room", "camera_preset": "mvsec_indoor_flying", "protocol": "mvsec"}

SYNTHETIC: dict[str, SyntheticSequenceSpec] = {
    # The embedded default: a DSEC-like drive with the zurich_city_04 stereo calibration.
    "synthetic_street": SyntheticSequenceSpec(**_STREET, duration_s=10.0, seed=0),
    # Training data: other seeds give other street layouts and drives. 4 s each: three drives give
    # about 120 DSIs (~120k Sub-DSIs at 1000 per DSI), the size of the paper's training sets (the
    # shipped weights' protocol); train4..24 are more layouts for larger training sets.
    **{
        f"synthetic_street_train{i}": SyntheticSequenceSpec(**_STREET, duration_s=4.0, seed=100 + i)
        for i in range(1, 25)
    },
    "synthetic_room": SyntheticSequenceSpec(**_ROOM, duration_s=10.0, seed=0),
    **{
        f"synthetic_room_train{i}": SyntheticSequenceSpec(**_ROOM, duration_s=4.0, seed=100 + i)
        for i in (1, 2)
    },
    # Tiny versions for tests and quick looks (quarter / half resolution, under a second).
    "synthetic_street_tiny": SyntheticSequenceSpec(**_STREET, duration_s=0.6, seed=0, resolution_scale=0.25),
    "synthetic_room_tiny": SyntheticSequenceSpec(**_ROOM, duration_s=1.2, seed=0, resolution_scale=0.5),
}

DSEC_DRIVES = {"zurich_city_04a": "zurich_city_04_a"}
MVSEC_SEQUENCES = ("indoor_flying1", "indoor_flying2", "indoor_flying3")


@dataclass(frozen=True)
class SequenceInfo:
    name: str
    kind: str  # "synthetic", "dsec" or "mvsec"
    description: str


def discover_sequences(data_root: str | Path | None = None) -> list[SequenceInfo]:
    """Unregistered real sequences found under the data roots.

    DSEC drives are folders of ``$DSEC_ROOT`` (or ``data_root``) that hold ``events/left/events.h5``;
    MVSEC sequences are ``*_data.hdf5`` files in ``$MVSEC_ROOT``. They open by their folder or
    sequence name.
    """
    found = []
    dsec = data_root if data_root is not None else os.environ.get("DSEC_ROOT")
    registered = set(DSEC_DRIVES.values())
    if dsec and Path(dsec).expanduser().is_dir():
        for folder in sorted(Path(dsec).expanduser().iterdir()):
            if folder.name not in registered and (folder / "events" / "left" / "events.h5").is_file():
                found.append(SequenceInfo(folder.name, "dsec", f"DSEC drive found in {folder.parent}"))
    mvsec = os.environ.get("MVSEC_ROOT")
    if mvsec and Path(mvsec).expanduser().is_dir():
        for data in sorted(Path(mvsec).expanduser().glob("*_data.hdf5")):
            name = data.name[: -len("_data.hdf5")]
            if name not in MVSEC_SEQUENCES:
                found.append(SequenceInfo(name, "mvsec", f"MVSEC sequence found in {data.parent}"))
    return found


def available_sequences() -> list[SequenceInfo]:
    """Every registered name with a one-line description."""
    out = []
    for name, spec in SYNTHETIC.items():
        desc = (
            f"{spec.scene} scene, {spec.camera_preset} cameras x{spec.resolution_scale:g}, "
            f"{spec.duration_s:g} s, seed {spec.seed} ({spec.protocol} protocol)"
        )
        out.append(SequenceInfo(name, "synthetic", desc))
    for name, folder in DSEC_DRIVES.items():
        out.append(
            SequenceInfo(name, "dsec", f"DSEC {folder} (needs $DSEC_ROOT or --data-root, and --poses)")
        )
    for name in MVSEC_SEQUENCES:
        out.append(SequenceInfo(name, "mvsec", f"MVSEC {name} (needs $MVSEC_ROOT or --data-root)"))
    return out


def cache_root() -> Path:
    """The toolkit's cache folder (see the module docstring)."""
    if os.environ.get("DERD_SLAM_CACHE"):
        return Path(os.environ["DERD_SLAM_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "derd-slam"


def spec_key(spec: SyntheticSequenceSpec) -> str:
    """A short hash of everything that determines the generated data."""
    blob = json.dumps({"version": GENERATOR_VERSION, **spec.to_dict()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def synthetic_path(name: str) -> Path:
    """Where the synthetic sequence ``name`` is (or will be) cached."""
    return cache_root() / "synthetic" / f"{name}-{spec_key(_synthetic_spec(name))}"


def _synthetic_spec(name: str) -> SyntheticSequenceSpec:
    if name not in SYNTHETIC:
        raise InputError(f"unknown synthetic sequence {name!r}; known: {', '.join(SYNTHETIC)}")
    return SYNTHETIC[name]


def ensure_synthetic(name: str, *, progress: bool = True) -> Path:
    """The cached folder of ``name``, generated first if it is not there yet."""
    return ensure_synthetic_spec(_synthetic_spec(name), name, progress=progress)


def ensure_synthetic_spec(spec: SyntheticSequenceSpec, name: str, *, progress: bool = True) -> Path:
    """The cached folder ``<cache>/synthetic/<name>-<key>`` of any spec, generated first if missing.

    For variants of a registered spec (another trajectory, duration, ...): the key tells them apart.
    """
    path = cache_root() / "synthetic" / f"{name}-{spec_key(spec)}"
    if not path.is_dir():
        generate_synthetic_sequence(spec, path, name=name, progress=progress)
    return path


def dsec_layout_help(drive: str) -> str:
    """Where each DSEC download of ``drive`` goes under the data root, and what the poses must be."""
    return (
        f"Unpack DSEC's {drive} downloads under the data root as:\n"
        f"  {drive}/events/left/events.h5          <- {drive}_events_left.zip\n"
        f"  {drive}/events/right/events.h5         <- {drive}_events_right.zip\n"
        f"  {drive}/calibration/cam_to_cam.yaml    <- {drive}_calibration.zip (with cam_to_lidar.yaml)\n"
        f"  {drive}/disparity/event/NNNNNN.png     <- {drive}_disparity_event.zip\n"
        f"  {drive}/disparity/timestamps.txt       <- {drive}_disparity_timestamps.txt\n"
        "and give the poses with --poses: a LiDAR-IMU odometry .bag (T_world_lidar; needs "
        "cam_to_lidar.yaml) or a TUM file of the left camera on the event clock."
    )


def _data_root(data_root: str | Path | None, env: str, name: str) -> Path:
    root = data_root if data_root is not None else os.environ.get(env)
    if not root:
        raise InputError(
            f"{name} is real data: pass --data-root DIR or set ${env} to the folder that holds it"
        )
    root = Path(root).expanduser()
    if not root.is_dir():
        raise InputError(f"data root {root} (for {name}) is not a folder")
    return root


def open_sequence(
    name: str,
    *,
    data_root: str | Path | None = None,
    poses: str | Path | None = None,
    progress: bool = True,
) -> Sequence:
    """Open a registered sequence (synthetic ones are generated on first use), or a DSEC-layout folder.

    Args:
        name: a registered name (see :func:`available_sequences`) or the path of a folder in the DSEC
            layout (e.g. one written by ``slam-data generate``).
        data_root: folder holding real datasets (default ``$DSEC_ROOT`` / ``$MVSEC_ROOT``).
        poses: TUM file or LiDAR-IMU odometry bag with the poses (DSEC; overrides ground truth).
        progress: show progress bars while generating.
    """
    from sequences.dsec.sequence import open_dsec_sequence

    if name in SYNTHETIC:
        return open_dsec_sequence(ensure_synthetic(name, progress=progress), poses=poses, name=name)
    if name in DSEC_DRIVES:
        root = _data_root(data_root, "DSEC_ROOT", name)
        folder = root / DSEC_DRIVES[name]
        if not folder.is_dir():
            raise InputError(f"{folder} not found. {dsec_layout_help(DSEC_DRIVES[name])}")
        return open_dsec_sequence(folder, poses=poses, name=name)
    if name in MVSEC_SEQUENCES:
        from sequences.mvsec.sequence import open_mvsec_sequence

        root = _data_root(data_root, "MVSEC_ROOT", name)
        data, gt = root / f"{name}_data.hdf5", root / f"{name}_gt.hdf5"
        camchain = root / "camchain-imucam-indoor_flying.yaml"
        return open_mvsec_sequence(data, gt, camchain, name=name)
    folder = Path(name).expanduser()
    if folder.is_dir():
        return open_dsec_sequence(folder, poses=poses)
    discovered = {info.name: info for info in discover_sequences(data_root)}
    if name in discovered and discovered[name].kind == "dsec":
        return open_dsec_sequence(_data_root(data_root, "DSEC_ROOT", name) / name, poses=poses, name=name)
    if name in discovered:
        from sequences.mvsec.sequence import open_mvsec_sequence

        root = _data_root(None, "MVSEC_ROOT", name)
        camchain = root / "camchain-imucam-indoor_flying.yaml"
        return open_mvsec_sequence(root / f"{name}_data.hdf5", root / f"{name}_gt.hdf5", camchain, name=name)
    known = ", ".join(s.name for s in available_sequences())
    raise InputError(f"unknown sequence {name!r}: use one of {known}, or a folder in the DSEC layout")
