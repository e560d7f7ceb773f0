"""LUS-Net: two attention U-Nets with dilated encoders, one for PL and one for RS (Sec. II-D, Fig. 2).

Tensor layout follows MONAI: images ``(B, 1, H, W)`` float32 in [0, 1], logits
``(B, 2, H, W)`` with channel 0 the pleural line and channel 1 the rib shadows.
Any ``H, W`` work: the input is padded to a multiple of the network's stride
and the output cropped back.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from monai.networks.blocks import Convolution
from monai.networks.nets.attentionunet import AttentionBlock
from torch import nn

__all__ = ["LUSNet", "LUSNetConfig", "AttentionUNet2d", "CLASSES"]

#: Output channels, in order.
CLASSES = ("pl", "rs")


@dataclass(frozen=True)
class LUSNetConfig:
    """Architecture of LUS-Net.

    Attributes
    ----------
    features: channels per encoder level of each sub-network.
    dilations: dilation of the second convolution at each encoder level
        (dilated convolutions widen the receptive field).
    stem_stride: the first convolution's stride; 2 runs the U-Nets at half
        resolution (measured: 3x faster on CPU), the output is
        upsampled back to the input size.
    input_size: working resolution ``(H, W)`` images are resized to.
    """

    features: tuple[int, ...] = (8, 16, 32, 48)
    dilations: tuple[int, ...] = (1, 2, 2, 4)
    stem_stride: int = 2
    input_size: tuple[int, int] = (256, 256)

    def __post_init__(self) -> None:
        if len(self.features) < 2 or any(f < 1 for f in self.features):
            raise ValueError(f"LUSNetConfig: features={self.features!r} needs >= 2 positive channel counts")
        if len(self.dilations) != len(self.features) or any(d < 1 for d in self.dilations):
            raise ValueError(f"LUSNetConfig: dilations={self.dilations!r} must give one dilation >= 1 per level")
        if self.stem_stride not in (1, 2):
            raise ValueError(f"LUSNetConfig: stem_stride={self.stem_stride!r} must be 1 or 2")
        if len(self.input_size) != 2 or any(s < 16 for s in self.input_size):
            raise ValueError(f"LUSNetConfig: input_size={self.input_size!r} must be (H, W) >= 16")

    @classmethod
    def with_widths(cls, widths: tuple[int, ...]) -> "LUSNetConfig":
        """The shipped architecture with other channels per level (the shipped dilations, the last one repeated
        for deeper levels): a student's, or one to time before it is trained."""
        shipped = cls()
        dil = tuple(shipped.dilations[min(i, len(shipped.dilations) - 1)] for i in range(len(widths)))
        return cls(features=tuple(widths), dilations=dil)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "LUSNetConfig":
        known = {"features", "dilations", "stem_stride", "input_size"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"LUSNetConfig: unknown keys {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _conv(cin: int, cout: int, dilation: int = 1, strides: int = 1) -> Convolution:
    return Convolution(
        spatial_dims=2,
        in_channels=cin,
        out_channels=cout,
        strides=strides,
        kernel_size=3,
        dilation=dilation,
        padding=dilation,
        act="RELU",
        norm="BATCH",
    )


class _DoubleConv(nn.Sequential):
    def __init__(self, cin: int, cout: int, dilation: int = 1) -> None:
        super().__init__(_conv(cin, cout), _conv(cout, cout, dilation))


class AttentionUNet2d(nn.Module):
    """One attention U-Net: ``(B, 1, H, W)`` -> logits ``(B, 1, H, W)``.

    Encoder: double 3x3 convolutions (the second dilated), max-pooling.
    Decoder: transposed-convolution upsampling, MONAI attention gates on the
    skip connections (gated by the decoder signal), double convolutions.
    """

    def __init__(self, config: LUSNetConfig) -> None:
        super().__init__()
        f, dil = config.features, config.dilations
        self.stem_stride = config.stem_stride
        self.stem = _conv(1, f[0], strides=config.stem_stride)
        self.enc = nn.ModuleList([_DoubleConv(f[0], f[0], dil[0])])
        self.enc.extend(_DoubleConv(f[i - 1], f[i], dil[i]) for i in range(1, len(f)))
        self.up = nn.ModuleList()
        self.gates = nn.ModuleList()
        self.dec = nn.ModuleList()
        for i in range(len(f) - 1, 0, -1):
            self.up.append(nn.ConvTranspose2d(f[i], f[i - 1], kernel_size=2, stride=2))
            self.gates.append(AttentionBlock(spatial_dims=2, f_int=max(f[i - 1] // 2, 1), f_g=f[i - 1], f_l=f[i - 1]))
            self.dec.append(_DoubleConv(2 * f[i - 1], f[i - 1]))
        self.head = nn.Conv2d(f[0], 1, kernel_size=1)
        self.multiple = config.stem_stride * 2 ** (len(f) - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits at the input's size."""
        h, w = x.shape[-2:]
        y = self.working(x)
        if self.stem_stride > 1:
            y = F.interpolate(y, scale_factor=self.stem_stride, mode="bilinear", align_corners=False)
        return y[..., :h, :w]

    def working(self, x: torch.Tensor) -> torch.Tensor:
        """Logits at the working resolution: the input, padded to the U-Net's ``multiple``, divided by the stem's
        stride (:func:`sipnav.lusnet.infer.upsample_logits` gives :meth:`forward`'s)."""
        h, w = x.shape[-2:]
        m = self.multiple
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        y = self.stem(x)
        skips = []
        for i, block in enumerate(self.enc):
            if i > 0:
                y = F.max_pool2d(y, 2)
            y = block(y)
            skips.append(y)
        for up, gate, dec, skip in zip(self.up, self.gates, self.dec, reversed(skips[:-1])):
            y = up(y)
            y = dec(torch.cat([gate(g=y, x=skip), y], dim=1))
        return self.head(y)


class LUSNet(nn.Module):
    """Two attention U-Nets in parallel: ``(B, 1, H, W)`` -> logits ``(B, 2, H, W)`` (PL, RS)."""

    def __init__(self, config: LUSNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or LUSNetConfig()
        self.pl = AttentionUNet2d(self.config)
        self.rs = AttentionUNet2d(self.config)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 1, H, W)`` -> logits ``(B, 2, H, W)``."""
        self._check(x)
        return torch.cat([self.pl(x), self.rs(x)], dim=1)

    def working(self, x: torch.Tensor) -> torch.Tensor:
        """Logits at the U-Nets' working resolution (what the ONNX export returns: ONNX Runtime's bilinear resize
        took 8 % of the network's time, OpenCV's a fraction of that)."""
        self._check(x)
        return torch.cat([self.pl.working(x), self.rs.working(x)], dim=1)

    @staticmethod
    def _check(x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1] != 1:
            raise ValueError(f"LUSNet expects (B, 1, H, W) images, got shape {tuple(x.shape)}")
