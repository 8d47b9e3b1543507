"""DERD-Net (NeurIPS 2025): learned depth from Sub-DSIs of event-based ray densities.

- :mod:`~mapping.derdnet.model`: the network, with the official checkpoints' module names;
- :mod:`~mapping.derdnet.checkpoints`: official and our checkpoints, JSON metadata sidecars;
- :mod:`~mapping.derdnet.subdsi`: pixel selection and network-ready Sub-DSIs (flip, max-normalisation);
- :mod:`~mapping.derdnet.inference`: batched depth maps, ensembles, multi-pixel merging.
"""

from mapping.derdnet.checkpoints import (
    OFFICIAL_CHECKPOINTS,
    OFFICIAL_DEPTH_RANGES_M,
    DerdNetCheckpoint,
    DerdNetMetadata,
    architecture_from_state_dict,
    load_checkpoint,
    network_from_state_dict,
    save_checkpoint,
    sidecar_path,
)
from mapping.derdnet.inference import (
    NEIGHBOUR_OFFSETS,
    depth_to_normalised,
    ensemble_forward,
    merge_neighbourhoods,
    normalised_to_depth,
    predict_depth,
    predict_normalised,
    resolve_device,
    thread_limit,
)
from mapping.derdnet.model import MULTIPIXEL_OUTPUTS, DerdNet
from mapping.derdnet.subdsi import (
    confidence_and_sub_dsis,
    extract_sub_dsis,
    gather_sub_dsis,
    normalise_by_max,
    selected_pixels,
    selection_mask,
)

__all__ = [
    "MULTIPIXEL_OUTPUTS",
    "NEIGHBOUR_OFFSETS",
    "OFFICIAL_CHECKPOINTS",
    "OFFICIAL_DEPTH_RANGES_M",
    "DerdNet",
    "DerdNetCheckpoint",
    "DerdNetMetadata",
    "architecture_from_state_dict",
    "confidence_and_sub_dsis",
    "depth_to_normalised",
    "ensemble_forward",
    "extract_sub_dsis",
    "gather_sub_dsis",
    "load_checkpoint",
    "merge_neighbourhoods",
    "network_from_state_dict",
    "normalise_by_max",
    "normalised_to_depth",
    "predict_depth",
    "predict_normalised",
    "resolve_device",
    "save_checkpoint",
    "selected_pixels",
    "selection_mask",
    "sidecar_path",
    "thread_limit",
]
