"""The DERD-Net network (``PixelwiseConvGRU`` of the reference code, NeurIPS 2025).

One Sub-DSI ``(D, S, S)`` (S = 2r + 1, planes ordered NEAR -> FAR, divided by its own maximum) goes
through

    Conv3d(1 -> 4, kernel 3, stride (2, 1, 1), padding (1, 0, 0)) -> ReLU
    -> per depth step, flatten (channel, h, w): feature index c (S-2)^2 + h (S-2) + w
    -> GRU(4 (S-2)^2 -> 100), zero initial state, the last hidden state (after the farthest plane)
    -> Linear(100, 100) -> ReLU -> Linear(100, 1 or 9)

and yields normalised LINEAR depth ``y`` (z = zmin + y (zmax - zmin)), unclipped. The conv pads only
the depth axis, so the spatial size shrinks by 2 and the depth axis halves (ceil(D/2) GRU steps):
any D works. The module names (``conv3d.0``, ``gru``, ``dense_output.0``, ``dense_output.3``) are the
reference's, so the official state dicts load with ``strict=True``.
"""

from __future__ import annotations

import torch
from torch import nn

from core.errors import ConfigError, InputError

MULTIPIXEL_OUTPUTS = 9  # the 3x3 neighbourhood, row-major


class DerdNet(nn.Module):
    """Pixel-wise Conv3d + GRU depth regressor.

    Args:
        radius: Sub-DSI half size r (S = 2r + 1: 2 -> 5x5, 3 -> 7x7 as released, 4 -> 9x9).
        outputs: 1 (single-pixel) or 9 (multi-pixel: the 3x3 neighbourhood, row-major).
        channels: conv output channels (4 in the paper).
        hidden: GRU hidden size and width of the first dense layer (100 in the paper).
        dropout: dropout rate after the conv and the first dense layer (0 in the paper; inactive
            in eval mode). The Dropout modules keep the reference's Sequential indices.
    """

    def __init__(
        self, radius: int = 3, outputs: int = 1, *, channels: int = 4, hidden: int = 100, dropout: float = 0.0
    ) -> None:
        super().__init__()
        if not isinstance(radius, int) or radius < 1:
            raise ConfigError(f"DERD-Net Sub-DSI radius must be an integer >= 1, got {radius!r}")
        if outputs not in (1, MULTIPIXEL_OUTPUTS):
            raise ConfigError(
                f"DERD-Net outputs must be 1 (single-pixel) or 9 (multi-pixel), got {outputs!r}"
            )
        if channels < 1 or hidden < 1 or not 0.0 <= dropout < 1.0:
            raise ConfigError(
                f"need channels >= 1, hidden >= 1 and 0 <= dropout < 1, got {channels}, {hidden}, {dropout}"
            )
        self.radius = radius
        self.outputs = outputs
        self.channels = channels
        self.hidden = hidden
        inner = 2 * radius - 1  # spatial size after the unpadded 3x3 kernel
        self.conv3d = nn.Sequential(
            nn.Conv3d(1, channels, kernel_size=3, stride=(2, 1, 1), padding=(1, 0, 0)),
            nn.ReLU(),
            nn.Dropout(dropout),
        )
        self.gru = nn.GRU(channels * inner * inner, hidden, num_layers=1, batch_first=True)
        self.dense_output = nn.Sequential(
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, outputs),
        )

    @property
    def side(self) -> int:
        """S = 2r + 1, the Sub-DSI width and height in pixels."""
        return 2 * self.radius + 1

    def forward(self, sub_dsi: torch.Tensor) -> torch.Tensor:
        """Raw normalised depth of a batch of Sub-DSIs.

        Args:
            sub_dsi: (B, D, S, S) float32, planes near -> far, each Sub-DSI divided by its maximum.

        Returns:
            (B, outputs) float32, unclipped normalised linear depth.
        """
        if sub_dsi.ndim != 4 or sub_dsi.shape[2:] != (self.side, self.side) or sub_dsi.shape[1] < 1:
            raise InputError(
                f"DERD-Net (radius {self.radius}) takes Sub-DSIs (B, D, {self.side}, {self.side}), "
                f"got {tuple(sub_dsi.shape)}"
            )
        x = self.conv3d(sub_dsi.unsqueeze(1))  # (B, C, ceil(D/2), S-2, S-2)
        x = x.transpose(1, 2).flatten(2)  # (B, steps, C (S-2)^2): channel-major features per step
        _, h_last = self.gru(x)  # (1, B, hidden): the state after the last (farthest) step
        return self.dense_output(h_last[0])


def widen_radius(net: DerdNet, radius: int) -> DerdNet:
    """A copy of ``net`` for larger Sub-DSIs that computes what ``net`` computes on their centre.

    The unpadded conv maps the central (2r + 1)^2 window of a larger Sub-DSI to the central
    (2r - 1)^2 positions of its larger output, so copying the GRU's input weights to those positions
    and zeroing the new border's keeps every gate input, hence the depth, unchanged: for a Sub-DSI
    ``x`` of the new size, ``widen_radius(net, R)(x) == net(x[..., k:-k, k:-k])`` with
    ``k = R - net.radius``. Training from there starts at the smaller network's accuracy and only
    has to learn what the wider context adds (the paper's 9x9 study trains from scratch).
    Per-Sub-DSI normalisation differs (a wider window can hold a larger maximum), so on normalised
    inputs the equality holds where the window's maximum lies in the centre.

    Args:
        net: a trained network.
        radius: the new Sub-DSI half size, >= ``net.radius``.

    Returns:
        a new DerdNet (eval mode, on ``net``'s device); ``net`` is not changed.

    Raises:
        ConfigError: ``radius`` smaller than ``net.radius``.
    """
    if not isinstance(radius, int) or radius < net.radius:
        raise ConfigError(
            f"can only widen a radius-{net.radius} DERD-Net to radius >= {net.radius}, got {radius!r}"
        )
    wide = DerdNet(radius, net.outputs, channels=net.channels, hidden=net.hidden)
    wide.to(next(net.parameters()).device)
    state = net.state_dict()  # a new dict: replacing an entry leaves net alone; loading copies
    k = radius - net.radius
    inner, wide_inner = net.side - 2, wide.side - 2
    w_ih = state["gru.weight_ih_l0"].view(-1, net.channels, inner, inner)  # (3 hidden, C, h, w)
    grown = w_ih.new_zeros(w_ih.shape[0], net.channels, wide_inner, wide_inner)
    grown[:, :, k : k + inner, k : k + inner] = w_ih
    state["gru.weight_ih_l0"] = grown.flatten(1)
    wide.load_state_dict(state, strict=True)
    return wide.eval()
