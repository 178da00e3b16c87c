"""ResNet18 (He et al. 2016) in torchvision's parameter layout and initialisation, without torchvision.

Why a module of its own: every process that builds an encoder (each evaluation, study or Ray
worker, each CLI command) paid ``import torchvision`` for this one network, about 2.5 s on the
AVX2 VM beyond ``import torch`` (``torchvision.ops`` pulls in ``torch._dynamo``). This module
defines the same network with ``torch.nn`` alone.

"The same" is exact, and ``tests/test_resnet.py`` holds it against torchvision itself:

- the ``state_dict`` has torchvision's keys, in its order, with its shapes, so torchvision's
  files (``IMAGENET1K_V1``, any ``resnet18().state_dict()``) load strictly, and ours load there;
- :func:`resnet18` draws from the global torch RNG in torchvision's order (each layer's default
  initialisation as it is built, the ``downsample`` branch before its block, then He-normal
  ``fan_out`` for every convolution in ``modules()`` order), so a seed gives torchvision's bits;
- :meth:`ResNet18.forward` applies the same operations in the same order, so outputs agree bit
  for bit on the same weights and input.

Shapes: ``(B, 3, H, W)`` float32 (normalised image, NCHW) -> ``(B, num_classes)``; with
``fc = nn.Identity()`` the output is the 512-d global-average-pooled feature. ``H = W = 60`` in
this project (the last feature map is then 2x2).
"""

from __future__ import annotations

import torch
from torch import nn

IMAGENET1K_V1_URL = "https://download.pytorch.org/models/resnet18-f37072fd.pth"
"""Where torchvision publishes ResNet18's ``IMAGENET1K_V1`` weights (the file name is its hash prefix)."""

STAGE_WIDTHS = (64, 128, 256, 512)
"""Channels of the four stages; each stage has two :class:`BasicBlock` and all but the first halve H, W."""


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with batch norm and a residual connection: ``(B, C_in, H, W) -> (B, C, H/s, W/s)``.

    ``downsample`` (a 1x1 convolution with stride ``stride`` and a batch norm) maps the input to the
    output's shape when they differ; it is built by the caller before this block, as torchvision does.
    """

    def __init__(self, in_channels: int, channels: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(channels, channels, kernel_size=3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The block's output (B, C_out, H', W') for ``x`` (B, C_in, H, W): two 3x3 convolutions plus the shortcut."""
        out = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
        identity = x if self.downsample is None else self.downsample(x)
        out += identity
        return self.relu(out)


def _stage(in_channels: int, channels: int, stride: int) -> nn.Sequential:
    downsample = None
    if stride != 1 or in_channels != channels:
        downsample = nn.Sequential(nn.Conv2d(in_channels, channels, kernel_size=1, stride=stride, bias=False),
                                   nn.BatchNorm2d(channels))
    return nn.Sequential(BasicBlock(in_channels, channels, stride, downsample), BasicBlock(channels, channels))


class ResNet18(nn.Module):
    """ResNet18: stem (7x7/2 convolution, 3x3/2 max pool), four stages, global average pool, ``fc``.

    Input ``(B, 3, H, W)`` float32; output ``(B, num_classes)`` (``fc`` may be replaced, e.g. by
    ``nn.Identity()`` for the 512-d feature). ``initialise=False`` skips the He-normal pass over
    the convolutions and the batch-norm constants (each layer's own default initialisation still
    runs as it is built); :func:`resnet18` uses it to build on the meta device.
    """

    def __init__(self, num_classes: int = 1000, initialise: bool = True) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, STAGE_WIDTHS[0], kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(STAGE_WIDTHS[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = _stage(STAGE_WIDTHS[0], STAGE_WIDTHS[0], stride=1)
        self.layer2 = _stage(STAGE_WIDTHS[0], STAGE_WIDTHS[1], stride=2)
        self.layer3 = _stage(STAGE_WIDTHS[1], STAGE_WIDTHS[2], stride=2)
        self.layer4 = _stage(STAGE_WIDTHS[2], STAGE_WIDTHS[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(STAGE_WIDTHS[3], num_classes)
        if not initialise:
            return
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``fc`` of the average-pooled trunk: ``x`` (B, 3, H, W) float -> (B, num_classes)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def resnet18(num_classes: int = 1000, initialise: bool = True) -> ResNet18:
    """A randomly initialised ResNet18, drawn from the global torch RNG as torchvision's
    ``resnet18(weights=None, num_classes=num_classes)`` is (the same bits for the same seed).

    ``initialise=False``: every weight left as uninitialised CPU memory and every buffer zero,
    with no draw from the global RNG, for a caller that loads a whole ``state_dict`` strictly
    next. The layers are built on the meta device without the He-normal pass, then each weight is
    replaced by a ``torch.empty`` of its shape. Buffers are zeros because batch norm's strict load
    lets a file omit ``num_batches_tracked`` (older torchvision files do) and keeps the module's
    own value; leftover memory there would make a saved fine-tuned checkpoint's bytes vary. Two torch routes are avoided on purpose, both first-call costs
    of a new process on the AVX2 VM: ``normal_`` on a meta tensor runs torch's Python reference,
    whose import pulls in ``torch._dynamo`` (2.4 s), and ``Module.to_empty`` from meta runs
    ``empty_like``'s reference, which imports sympy (0.7 s; a real initialisation is 0.15 s).
    """
    if initialise:
        return ResNet18(num_classes)
    with torch.device("meta"):
        model = ResNet18(num_classes, initialise=False)
    for module in model.modules():  # assigning to a registered name keeps its registration
        for name, param in list(module.named_parameters(recurse=False)):
            setattr(module, name, nn.Parameter(torch.empty(param.shape, dtype=param.dtype),
                                               requires_grad=param.requires_grad))
        for name, buffer in list(module.named_buffers(recurse=False)):
            setattr(module, name, torch.zeros(buffer.shape, dtype=buffer.dtype))  # zeros: see above
    return model
