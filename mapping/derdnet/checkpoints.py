"""DERD-Net checkpoints: the official ``.pth`` format, a JSON metadata sidecar, the 24 official files.

File format (the reference's ``save_model``): a ``torch.save`` zip of ``{"model_state_dict": ...,
"optimizer_state_dict": ...}``; a bare state dict is accepted too. Files are read with
``weights_only=True``, so loading never runs pickled code.

Metadata says which DSIs the weights are meaningful for (D, depth range, plane spacing) and how to
map the output back to metres. It comes, in this order of precedence, from the ``metadata`` argument,
the sidecar ``<checkpoint stem>.json`` next to the file, or the table of the official checkpoints
(recognised by their SHA-256). Radius and output count are always read from the state-dict shapes; a
sidecar that disagrees with them is an error.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pickle
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from core.atomic import atomic_output
from core.errors import ConfigError, InputError
from mapping.depth_planes import DepthPlanes, PlaneSpacing
from mapping.derdnet.model import MULTIPIXEL_OUTPUTS, DerdNet

SIDECAR_VERSION = 1

STATE_DICT_KEYS = (
    "conv3d.0.weight",
    "conv3d.0.bias",
    "gru.weight_ih_l0",
    "gru.weight_hh_l0",
    "gru.bias_ih_l0",
    "gru.bias_hh_l0",
    "dense_output.0.weight",
    "dense_output.0.bias",
    "dense_output.3.weight",
    "dense_output.3.bias",
)

# The official releases (tub-rip/DERD-Net models/, MIT): file SHA-256 -> "<test split>_<modality>_<member>",
# stored as models/<dataset>/<test split>/<name>_model.pth. All: D = 100 planes uniform in inverse depth,
# 7x7 Sub-DSIs; MVSEC 1-6.5 m, DSEC 4-50 m.
OFFICIAL_CHECKPOINTS: dict[str, str] = {
    "872c5fa4ebbe03f60effa84c0f5a1d9387f0d1c4c882066085d71fe3b16fbee0": "dsec_half1_monocular_even",
    "869edbc6cb598b3b83501267917eddf215d2c9321f44f1417afd16e2da3f5f5c": "dsec_half1_monocular_odd",
    "998b67c8788d0bff2e30c509332ac679a7db5e17fda82c267f56795720ee655a": "dsec_half1_multipixel_even",
    "042e6b4e116ac4225d67bb34385b9762019cc608ab64d8ebc31aab8858c95f86": "dsec_half1_multipixel_odd",
    "298b696ddb52fd9150bf38b44b9c7bd649667f8dbbaa304fc8672799401b070f": "dsec_half1_stereo_even",
    "4cd3512aef594ac8ef5eb313cc480e85897277dd95f7f437d8a4672440bfeec5": "dsec_half1_stereo_odd",
    "583ae4d4907b9c58c39e55d824a5e4501d5e6e4ef93f08e11a6394091cc0f47b": "dsec_half2_monocular_even",
    "9d84fa8c71e8410bfd7a561e5d8e4dca2c2285eda66be377291f62de772e64a3": "dsec_half2_monocular_odd",
    "10488b453bc0f0069b9abc227be63c10687ddce0f90d22012fc86210487a1e39": "dsec_half2_multipixel_even",
    "0c51935c251b950fecc2dff1972d6b96fe1faee57f66497462b27d21591b74ac": "dsec_half2_multipixel_odd",
    "cc69397e50840d965e73621210802a72b690ac48a8762ebc54df71b480a92668": "dsec_half2_stereo_even",
    "04b0d062c94160f4dadd6e78f9cc8e01160e20cc6f65cc0c0e4f87e6f4014a34": "dsec_half2_stereo_odd",
    "0104823ee89cbc5d1f3c5b11d64cfecf087b763b584863a6ce934116019e0045": "indoor_flying1_multipixel_even",
    "32c637ffb8ad468325c490e3a384a34759e58cb94ad1cf89bf3ac871225eb621": "indoor_flying1_multipixel_odd",
    "1e55918142b64856fab0afbb422f1083abb16e076529109c62540c501360ec29": "indoor_flying1_stereo_even",
    "30c838b11e7d93f58512ef67ab51ad0422b881212610749ac51ea837f2e628b8": "indoor_flying1_stereo_odd",
    "f048cd3c56999566d336cc5540f8ee5e67f98f274e37046fd2685dfdd5df9400": "indoor_flying2_multipixel_even",
    "cf44805b86ddebc103695a73f86e37bb155b63d7436cc8d1c16ecd06b61c1609": "indoor_flying2_multipixel_odd",
    "870830aa5ff021d69b48c2b8a275675b625e026779473ffe3b855f2997c1574a": "indoor_flying2_stereo_even",
    "6385d478dd07451ec4e356257d7ae8124e216fd75ad0c2642bfd0cb95ee43f45": "indoor_flying2_stereo_odd",
    "a289930c3aebe9e366301aad2a7ddb064be185720dff7195817e5aae5ecb0611": "indoor_flying3_multipixel_even",
    "ee2017708c1d0da92ecdf13296a6dfd5ca1e2706677c685d04b4b00c42b9a5b9": "indoor_flying3_multipixel_odd",
    "ffd872aba6771770b270b48bc54ff44ab55ef949b350cb50ff75878caa616566": "indoor_flying3_stereo_even",
    "07f98e40eb4d0b0500fac247db7969f0b6fcb3333e13eaae796c34a1e3cd3e71": "indoor_flying3_stereo_odd",
}

OFFICIAL_DEPTH_RANGES_M: dict[str, tuple[float, float]] = {"mvsec": (1.0, 6.5), "dsec": (4.0, 50.0)}

_MVSEC_TRAIN = {
    "indoor_flying1": "MVSEC indoor_flying2 + indoor_flying3",
    "indoor_flying2": "MVSEC indoor_flying1 + indoor_flying3",
    "indoor_flying3": "MVSEC indoor_flying1 + indoor_flying2",
}
_DSEC_TRAIN = {
    "dsec_half1": "DSEC zurich_city_04_a DSIs 174..end (second half)",
    "dsec_half2": "DSEC zurich_city_04_a DSIs 0..173 (first half)",
}


@dataclass(frozen=True, eq=False)
class DerdNetMetadata:
    """What a checkpoint was trained for.

    Attributes:
        radius: Sub-DSI half size r (S = 2r + 1).
        outputs: 1 (single-pixel) or 9 (multi-pixel, 3x3 row-major).
        num_planes: D of the training DSIs; None = not fixed (any D is accepted).
        zmin_m, zmax_m: the depth range [m] of the output normalisation and of the training DSIs;
            None = unknown (inference then refuses to map the output to metres).
        spacing: plane spacing of the training DSIs (``"inverse"`` / ``"linear"``); None = not fixed.
        trained_on: free text describing the training data.
        extra: any further sidecar entries (kept on a round trip).
    """

    radius: int = 3
    outputs: int = 1
    num_planes: int | None = None
    zmin_m: float | None = None
    zmax_m: float | None = None
    spacing: PlaneSpacing | None = None
    trained_on: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (self.zmin_m is None) != (self.zmax_m is None):
            raise ConfigError(f"give both zmin_m and zmax_m or neither, got {self.zmin_m}, {self.zmax_m}")
        if self.zmin_m is not None:
            # DepthPlanes validates the range (and D, spacing) with the toolkit's usual messages
            DepthPlanes(self.zmin_m, self.zmax_m, self.num_planes or 2, self.spacing or "inverse")
            object.__setattr__(self, "zmin_m", float(self.zmin_m))
            object.__setattr__(self, "zmax_m", float(self.zmax_m))
        if self.num_planes is not None and (not isinstance(self.num_planes, int) or self.num_planes < 1):
            raise ConfigError(f"checkpoint num_planes must be a positive integer, got {self.num_planes!r}")
        if self.spacing not in (None, "inverse", "linear"):
            raise ConfigError(f"checkpoint plane spacing must be 'inverse' or 'linear', got {self.spacing!r}")
        if self.outputs not in (1, MULTIPIXEL_OUTPUTS):
            raise ConfigError(f"checkpoint outputs must be 1 or 9, got {self.outputs!r}")
        if not isinstance(self.radius, int) or self.radius < 1:
            raise ConfigError(f"checkpoint radius must be an integer >= 1, got {self.radius!r}")

    @property
    def multipixel(self) -> bool:
        return self.outputs == MULTIPIXEL_OUTPUTS

    def to_json(self) -> dict[str, Any]:
        """The sidecar content (``version`` and ``architecture`` added)."""
        out = {
            "version": SIDECAR_VERSION,
            "architecture": "DERD-Net PixelwiseConvGRU",
            "radius": self.radius,
            "outputs": self.outputs,
            "num_planes": self.num_planes,
            "zmin_m": self.zmin_m,
            "zmax_m": self.zmax_m,
            "spacing": self.spacing,
            "trained_on": self.trained_on,
        }
        out.update({k: v for k, v in self.extra.items() if k not in out})
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, source: str = "sidecar") -> DerdNetMetadata:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: a DERD-Net sidecar holds a JSON object, got {type(data).__name__}")
        version = data.get("version", SIDECAR_VERSION)
        if version != SIDECAR_VERSION:
            raise ConfigError(f"{source}: sidecar version {version!r} is not supported (expected 1)")
        known = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        kwargs = {k: data[k] for k in known if k in data}
        extra = {k: v for k, v in data.items() if k not in known and k not in ("version", "architecture")}
        try:
            return cls(**kwargs, extra=extra)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: invalid DERD-Net metadata: {exc}") from exc

    def check_planes(self, planes: DepthPlanes) -> None:
        """Raise InputError when DSIs with ``planes`` are not what these weights were trained on."""
        if self.num_planes is not None and planes.num_planes != self.num_planes:
            raise InputError(
                f"the checkpoint was trained on DSIs with D = {self.num_planes} planes, the DSI has "
                f"D = {planes.num_planes}; rebuild the DSI with {self.num_planes} planes or use weights "
                "trained for this D"
            )
        if self.spacing is not None and planes.spacing != self.spacing:
            raise InputError(
                f"the checkpoint was trained on DSIs with {self.spacing} plane spacing, the DSI uses "
                f"{planes.spacing} spacing"
            )
        if self.zmin_m is not None and not (
            math.isclose(planes.zmin_m, self.zmin_m, rel_tol=1e-6)
            and math.isclose(planes.zmax_m, self.zmax_m, rel_tol=1e-6)
        ):
            raise InputError(
                f"the checkpoint was trained for depths {self.zmin_m:g}-{self.zmax_m:g} m, the DSI spans "
                f"{planes.zmin_m:g}-{planes.zmax_m:g} m; rebuild the DSI over the checkpoint's range"
            )


@dataclass(frozen=True, eq=False)
class DerdNetCheckpoint:
    """A loaded network and what it was trained for.

    Attributes:
        net: the network (in eval mode after loading).
        metadata: its metadata (radius and outputs agree with the network).
        source: where it came from (a path, or a label).
    """

    net: DerdNet
    metadata: DerdNetMetadata
    source: str = "<memory>"

    def __post_init__(self) -> None:
        if (self.net.radius, self.net.outputs) != (self.metadata.radius, self.metadata.outputs):
            raise ConfigError(
                f"{self.source}: metadata says radius {self.metadata.radius}, {self.metadata.outputs} "
                f"outputs, but the network has radius {self.net.radius}, {self.net.outputs} outputs"
            )


def sidecar_path(path: str | Path) -> Path:
    """The metadata sidecar of a checkpoint: ``model.pth`` -> ``model.json``."""
    return Path(path).with_suffix(".json")


def architecture_from_state_dict(
    state_dict: Mapping[str, torch.Tensor], *, source: str = "state dict"
) -> dict:
    """Network hyperparameters ``{radius, outputs, channels, hidden}`` read from tensor shapes.

    Raises:
        ConfigError: keys missing or unexpected, or shapes that no DERD-Net has.
    """
    keys = set(state_dict)
    missing = [k for k in STATE_DICT_KEYS if k not in keys]
    unexpected = sorted(keys - set(STATE_DICT_KEYS))
    if missing or unexpected:
        raise ConfigError(
            f"{source} is not a DERD-Net state dict: missing keys {missing}, unexpected keys {unexpected}"
        )
    shapes = {k: tuple(state_dict[k].shape) for k in STATE_DICT_KEYS}
    conv = shapes["conv3d.0.weight"]
    ih = shapes["gru.weight_ih_l0"]
    head = shapes["dense_output.3.weight"]
    bad = ConfigError(f"{source} has shapes no DERD-Net has: {shapes}")
    if len(conv) != 5 or conv[1:] != (1, 3, 3, 3) or len(ih) != 2 or len(head) != 2:
        raise bad
    channels, hidden = conv[0], ih[0] // 3
    inner = math.isqrt(ih[1] // channels) if ih[1] % channels == 0 else 0
    if inner < 1 or inner % 2 == 0 or channels * inner * inner != ih[1] or ih[0] != 3 * hidden:
        raise bad
    outputs = head[0]
    if outputs not in (1, MULTIPIXEL_OUTPUTS):
        raise ConfigError(f"{source}: the output layer has {outputs} outputs; DERD-Net has 1 or 9")
    return {"radius": (inner + 1) // 2, "outputs": outputs, "channels": channels, "hidden": hidden}


def network_from_state_dict(state_dict: Mapping[str, torch.Tensor], *, source: str = "state dict") -> DerdNet:
    """A DerdNet shaped after ``state_dict`` with its weights loaded (``strict=True``), in eval mode."""
    arch = architecture_from_state_dict(state_dict, source=source)
    net = DerdNet(arch["radius"], arch["outputs"], channels=arch["channels"], hidden=arch["hidden"])
    try:
        net.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise ConfigError(f"{source} does not fit a DERD-Net: {exc}") from exc
    return net.eval()


def official_metadata(sha256: str, outputs: int) -> DerdNetMetadata | None:
    """Metadata of an official checkpoint recognised by its file SHA-256, else None."""
    name = OFFICIAL_CHECKPOINTS.get(sha256)
    if name is None:
        return None
    *split_parts, modality, member = name.split("_")
    split = "_".join(split_parts)
    dataset = "dsec" if split.startswith("dsec") else "mvsec"
    rel = f"{dataset}/{split}/{name}_model.pth"
    train = (_MVSEC_TRAIN if dataset == "mvsec" else _DSEC_TRAIN)[split]
    zmin, zmax = OFFICIAL_DEPTH_RANGES_M[dataset]
    text = (
        f"official DERD-Net checkpoint models/{rel}: {modality}, {member}-indexed training DSIs of {train} "
        f"(test split {split})"
    )
    return DerdNetMetadata(
        radius=3,
        outputs=outputs,
        num_planes=100,
        zmin_m=zmin,
        zmax_m=zmax,
        spacing="inverse",
        trained_on=text,
        extra={"official": rel, "dataset": dataset},
    )


def _read_state_dict(path: Path, map_location: str | torch.device) -> dict[str, torch.Tensor]:
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, OSError) as exc:
        raise InputError(f"{path} is not a readable torch checkpoint: {exc}") from exc
    if isinstance(payload, Mapping) and "model_state_dict" in payload:
        payload = payload["model_state_dict"]
    if not isinstance(payload, Mapping) or not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise ConfigError(
            f"{path} holds neither {{'model_state_dict': ...}} nor a state dict of tensors; "
            "it is not a DERD-Net checkpoint"
        )
    return dict(payload)


def load_checkpoint(
    path: str | Path,
    *,
    map_location: str | torch.device = "cpu",
    metadata: DerdNetMetadata | None = None,
) -> DerdNetCheckpoint:
    """Load an official or our DERD-Net checkpoint.

    Args:
        path: the ``.pth`` file.
        map_location: where the tensors are loaded (``"cpu"`` works everywhere).
        metadata: overrides the sidecar and the official table (radius/outputs must match the shapes).

    Returns:
        the network in eval mode and its metadata; a checkpoint with neither a sidecar nor an official
        hash gets metadata with the depth range unknown.

    Raises:
        InputError: the file is missing or unreadable.
        ConfigError: not a DERD-Net state dict, or metadata contradicting the shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"DERD-Net checkpoint {path} does not exist")
    raw = path.read_bytes()
    state_dict = _read_state_dict(path, map_location)
    net = network_from_state_dict(state_dict, source=str(path))
    if metadata is None:
        side = sidecar_path(path)
        if side.is_file():
            try:
                data = json.loads(side.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ConfigError(f"{side} is not valid JSON: {exc}") from exc
            metadata = DerdNetMetadata.from_json(data, source=str(side))
        else:
            metadata = official_metadata(hashlib.sha256(raw).hexdigest(), net.outputs)
    if metadata is None:
        metadata = DerdNetMetadata(radius=net.radius, outputs=net.outputs)
    return DerdNetCheckpoint(net, metadata, str(path))


def save_checkpoint(
    path: str | Path,
    net: DerdNet,
    metadata: DerdNetMetadata,
    *,
    optimizer_state: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``net`` in the official format (plus ``optimizer_state_dict`` when given) and its sidecar.

    Returns:
        the checkpoint path; the sidecar is :func:`sidecar_path` of it.
    """
    path = Path(path)
    DerdNetCheckpoint(net, metadata, str(path))  # radius / outputs must agree
    payload: dict[str, Any] = {"model_state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()}}
    if optimizer_state is not None:
        payload["optimizer_state_dict"] = optimizer_state
    with atomic_output(path) as tmp:
        torch.save(payload, tmp)
    text = json.dumps(metadata.to_json(), indent=2)
    with atomic_output(sidecar_path(path)) as tmp:
        tmp.write_text(text)
    return path
