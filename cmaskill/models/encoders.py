"""Per-modality encoders: each maps one observation step of one modality to a D-dim token.

- low-dim (proprio, tactile): one Linear -> D (inputs already min-max normalised by the policy).
- images, ``conv``: a small trainable CNN (the default when no R3M weights are given).
- images, ``r3m``: the R3M ResNet-18 trunk (torchvision's parameter layout, written here because
  torchvision does not import beside this torch build), frozen, 512-d, plus a trainable Linear 512 -> D.
  Its frozen features can be computed once and fed in place of pixels (see ``cmaskill.models.r3m_cache``).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from cmaskill.errors import UserError

R3M_FEATURE_DIM = 512
# ImageNet statistics, applied by R3M itself after dividing pixels by 255
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class LowDimEncoder(nn.Module):
    """One fully connected layer: (..., in_dim) float -> (..., out_dim)."""

    def __init__(self, in_dim: int, out_dim: int = 128) -> None:
        super().__init__()
        self.proj = nn.Linear(in_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


def _hwc_uint8_to_nchw(images: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float in [0, 1]."""
    return images.permute(0, 3, 1, 2).float().div_(255.0)


class SpatialSoftmax(nn.Module):
    """Per channel, the softmax-weighted mean (x, y) position: (N, C, H, W) -> (N, 2C) in [-1, 1].

    Keeps *where* features fire (what manipulation needs), unlike global average pooling.
    """

    def __init__(self) -> None:
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        attn = torch.softmax(x.flatten(2) / self.log_temperature.exp(), dim=-1)  # (N, C, HW)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device).repeat_interleave(w)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device).repeat(h)
        return torch.cat((attn @ xs, attn @ ys), dim=-1)  # (N, 2C)


class ConvImageEncoder(nn.Module):
    """Small trainable CNN: (..., H, W, 3) uint8 -> (..., out_dim).

    A stride-4 patchify conv, a stride-2 and a stride-1 conv (GroupNorm + Mish; batch-size
    independent, so DDP and batch-1 inference behave the same), spatial-softmax keypoints and a
    Linear. Sized for CPU training: at 96x96 the activations stay at <= 24x24. ``crop_ratio`` < 1:
    a random crop of that side fraction per image while training (Diffusion Policy's augmentation),
    the centre crop in eval mode.
    """

    def __init__(self, out_dim: int = 128, width: int = 16, crop_ratio: float = 1.0) -> None:
        super().__init__()
        w = width
        self.trunk = nn.Sequential(
            nn.Conv2d(3, w, 4, stride=4),
            nn.GroupNorm(min(8, w), w),
            nn.Mish(),
            nn.Conv2d(w, 2 * w, 3, stride=2, padding=1),
            nn.GroupNorm(8, 2 * w),
            nn.Mish(),
            nn.Conv2d(2 * w, 4 * w, 3, padding=1),
        )
        self.keypoints = SpatialSoftmax()
        self.head = nn.Linear(8 * w, out_dim)
        self.crop_ratio = float(crop_ratio)

    def _crop(self, x: torch.Tensor) -> torch.Tensor:
        """(N, H, W, 3) -> (N, h, w, 3): the crop of ``crop_ratio``, random per image in training."""
        h, w = int(x.shape[1]), int(x.shape[2])
        ch, cw = max(1, round(h * self.crop_ratio)), max(1, round(w * self.crop_ratio))
        if (ch, cw) == (h, w):
            return x
        if not self.training:
            top, left = (h - ch) // 2, (w - cw) // 2
            return x[:, top : top + ch, left : left + cw]
        tops = torch.randint(0, h - ch + 1, (x.shape[0],)).tolist()
        lefts = torch.randint(0, w - cw + 1, (x.shape[0],)).tolist()
        return torch.stack([img[t : t + ch, lf : lf + cw] for img, t, lf in zip(x, tops, lefts, strict=True)])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        lead = images.shape[:-3]
        # crop the uint8 pixels (a quarter of the bytes of floats), then scale to [-1, 1] in place:
        # the same values as scaling first ((p / 255) * 2 - 1, rounded at each op, as before)
        pixels = images.reshape(-1, *images.shape[-3:])
        x = self._crop(pixels).permute(0, 3, 1, 2)
        if self.training and x.shape[-2:] != pixels.shape[1:3]:
            # the random crops are stacked into a new tensor: NCHW, as they were before this crop
            # moved ahead of the scaling (the conv's rounding depends on the memory format); the
            # eval crop and the uncropped images stay channels-last views, as they were
            x = x.contiguous()
        x = x.float().div_(255.0).mul_(2.0).sub_(1.0)  # centre pixels at 0
        x = self.trunk(x)
        return self.head(self.keypoints(x)).reshape(*lead, -1)


class BasicBlock(nn.Module):
    """ResNet basic block; attribute names follow torchvision so checkpoints load unchanged."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """ResNet-18 without its classifier: (N, 3, H, W) normalised float -> (N, 512)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        widths = (64, 128, 256, 512)
        c_in = 64
        for i, width in enumerate(widths):
            stride = 1 if i == 0 else 2
            setattr(
                self,
                f"layer{i + 1}",
                nn.Sequential(BasicBlock(c_in, width, stride), BasicBlock(width, width, 1)),
            )
            c_in = width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return x.mean(dim=(2, 3))  # adaptive average pool to 1x1, flattened


class R3MFeatureExtractor(nn.Module):
    """Frozen R3M ResNet-18: (..., H, W, 3) uint8 pixels -> (..., 512) features.

    Divides by 255 and applies ImageNet mean/std inside, as R3M does. ``input_size`` resizes to a
    square (R3M was trained at 224); None keeps the native resolution (faster on CPU).
    Always in eval mode: the BatchNorm statistics are part of the frozen weights.
    """

    def __init__(self, input_size: int | None = None) -> None:
        super().__init__()
        self.convnet = ResNet18Trunk()
        self.input_size = input_size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> R3MFeatureExtractor:  # noqa: ARG002 - frozen: stay in eval
        return super().train(False)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        lead = images.shape[:-3]
        x = _hwc_uint8_to_nchw(images.reshape(-1, *images.shape[-3:]))
        if self.input_size is not None and x.shape[-1] != self.input_size:
            x = F.interpolate(
                x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False
            )
        x = (x - self.mean) / self.std
        return self.convnet(x).reshape(*lead, R3M_FEATURE_DIM)


class R3MImageEncoder(nn.Module):
    """Frozen R3M features + trainable Linear 512 -> out_dim.

    forward accepts either pixels (..., H, W, 3) uint8 (runs the frozen trunk) or precomputed
    features (..., 512) float (skips it: the training path with the feature cache).
    """

    def __init__(self, out_dim: int = 128, input_size: int | None = None) -> None:
        super().__init__()
        self.features = R3MFeatureExtractor(input_size)
        self.proj = nn.Linear(R3M_FEATURE_DIM, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.uint8:
            x = self.features(x)
        return self.proj(x)


def load_r3m_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read an official R3M checkpoint file and return the ResNet-18 trunk's state dict.

    The file is a dict with key ``r3m`` holding a state dict keyed ``module.convnet.<torchvision name>``
    plus language-head keys (``module.lang_enc...``, ``module.lang_rew...``) that are dropped.
    Read with ``weights_only=True`` (a restricted loader: tensors and containers only, no code).
    Raises UserError when the file is missing or not in that format.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(
            f"R3M weights file not found: {path} (give the official R3M ResNet-18 model.pt via --r3m-weights)"
        )
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise UserError(
            f"cannot read R3M weights file {path}: {type(exc).__name__}; expected the official R3M model.pt"
        ) from None
    if not isinstance(blob, dict) or "r3m" not in blob or not isinstance(blob["r3m"], dict):
        raise UserError(
            f"{path} is not an R3M checkpoint: expected a dict with key 'r3m' holding a state dict"
        )
    prefix = "module.convnet."
    trunk = {k[len(prefix) :]: v for k, v in blob["r3m"].items() if k.startswith(prefix)}
    # torchvision's fc is replaced by Identity in R3M; drop it if a file still carries one
    trunk = {k: v for k, v in trunk.items() if not k.startswith("fc.")}
    expected = ResNet18Trunk().state_dict()
    missing = sorted(set(expected) - set(trunk))
    unexpected = sorted(set(trunk) - set(expected))
    if missing or unexpected:
        raise UserError(
            f"{path} does not hold an R3M ResNet-18 ('{prefix}*' keys): "
            f"{len(missing)} missing (e.g. {missing[:2]}), {len(unexpected)} unexpected (e.g. {unexpected[:2]})"
        )
    for key, ref in expected.items():
        if tuple(trunk[key].shape) != tuple(ref.shape):
            raise UserError(
                f"{path}: {prefix}{key} has shape {tuple(trunk[key].shape)}, expected {tuple(ref.shape)} (ResNet-18)"
            )
    return {k: trunk[k].to(ref.dtype) for k, ref in expected.items()}


def state_dict_hash(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 over names, shapes and bytes of a state dict (keys sorted): identifies frozen weights."""
    digest = hashlib.sha256()
    for key in sorted(state):
        tensor = state[key].detach().cpu().contiguous()
        digest.update(key.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(
            tensor.numpy().tobytes() if tensor.dtype != torch.bfloat16 else tensor.float().numpy().tobytes()
        )
    return digest.hexdigest()
