"""The two networks: a fully convolutional segmenter and the keypoint network (vote or mankey head).

Both are small residual encoder-decoders sized for one CPU thread (see the model cards for timings).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class Residual(nn.Module):
    """x + conv-bn-relu-conv-bn(x), then ReLU."""

    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(
            _conv(channels, channels),
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x))


class Down(nn.Sequential):
    """A stride-2 convolution and `blocks` residual blocks."""

    def __init__(self, c_in: int, c_out: int, blocks: int):
        super().__init__(_conv(c_in, c_out, 2), *[Residual(c_out) for _ in range(blocks)])


class Up(nn.Module):
    """Upsample the coarse map to the skip's size, concatenate, convolve."""

    def __init__(self, c_coarse: int, c_skip: int, c_out: int):
        super().__init__()
        self.conv = _conv(c_coarse + c_skip, c_out)

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(coarse, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([up, skip], dim=1))


@dataclass(frozen=True)
class EncoderDecoderConfig:
    """widths[i]: channels at stride 2^(i+1); blocks[i]: residual blocks there; out_channels at stride 2."""

    in_channels: int
    out_channels: int
    widths: tuple[int, ...]
    blocks: tuple[int, ...]

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "EncoderDecoderConfig":
        return cls(int(values["in_channels"]), int(values["out_channels"]), tuple(values["widths"]), tuple(values["blocks"]))


class EncoderDecoder(nn.Module):
    """(B, in, H, W) -> (B, out, ceil(H / 2), ceil(W / 2)): a U-Net of stride-2 stages and bilinear skips."""

    def __init__(self, config: EncoderDecoderConfig):
        super().__init__()
        self.config = config
        widths, channels = config.widths, (config.in_channels, *config.widths)
        self.down = nn.ModuleList(Down(channels[i], widths[i], config.blocks[i]) for i in range(len(widths)))
        self.up = nn.ModuleList(Up(widths[i + 1], widths[i], widths[i]) for i in reversed(range(len(widths) - 1)))
        self.head = nn.Conv2d(widths[0], config.out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for stage in self.down:
            x = stage(x)
            skips.append(x)
        for up, skip in zip(self.up, reversed(skips[:-1])):
            x = up(x, skip)
        return self.head(x)


def inference_network(config: dict, state_dict: dict, example_shape: tuple[int, ...]) -> torch.jit.ScriptModule:
    """The network in eval mode, traced on an input of example_shape and frozen (batch norm folded, weights packed)."""
    model = EncoderDecoder(EncoderDecoderConfig.from_dict(config))
    model.load_state_dict(state_dict)
    model.eval()
    with torch.inference_mode():
        return torch.jit.freeze(torch.jit.trace(model, torch.zeros(example_shape)))
