"""The YOLACT network: ResNet (or EfficientNet-Lite0) backbone, FPN, protonet, shared prediction head, priors.

Module names follow the official implementation so that its checkpoints
(``yolact_base_54_800000.pth``, ``yolact_resnet50_54_800000.pth``) load with
strict key checking: ``backbone.*``, ``fpn.*``, ``proto_net.*``,
``prediction_layers.0.*`` and ``semantic_seg_conv``.
"""

from __future__ import annotations

import math
from itertools import product

import torch
import torch.nn.functional as F
from torch import nn

from semslam_plugins.yolact.config import YolactArch

# -- backbone ---------------------------------------------------------------------------------


class Bottleneck(nn.Module):
    """ResNet bottleneck (1x1, 3x3 with the stride, 1x1 x4), as in ResNet v1.5."""

    expansion = 4
    conv_bn = (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3"))  # for fold_batchnorm

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions (ResNet-18 style), the stride on the first."""

    expansion = 1
    conv_bn = (("conv1", "bn1"), ("conv2", "bn2"))

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetBackbone(nn.Module):
    """ResNet trunk returning C3, C4, C5 (strides 8, 16, 32)."""

    conv_bn = (("conv1", "bn1"),)

    def __init__(self, arch: YolactArch) -> None:
        super().__init__()
        block = Bottleneck if arch.block == "bottleneck" else BasicBlock
        self.conv1 = nn.Conv2d(3, arch.stem_channels, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(arch.stem_channels)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layers = nn.ModuleList()
        inplanes = arch.stem_channels
        for i, (n, planes) in enumerate(zip(arch.layers, arch.widths)):
            stride = 1 if i == 0 else 2
            downsample = None
            if stride != 1 or inplanes != planes * block.expansion:
                downsample = nn.Sequential(
                    nn.Conv2d(inplanes, planes * block.expansion, 1, stride=stride, bias=False),
                    nn.BatchNorm2d(planes * block.expansion),
                )
            blocks = [block(inplanes, planes, stride, downsample)]
            inplanes = planes * block.expansion
            blocks += [block(inplanes, planes) for _ in range(1, n)]
            self.layers.append(nn.Sequential(*blocks))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for layer in self.layers:
            x = layer(x)
            outs.append(x)
        return outs[1:]  # C3, C4, C5


# -- FPN, protonet, head --------------------------------------------------------------------


#: P6 and P7: the official configurations' ``fpn.num_downsample``
NUM_DOWNSAMPLE = 2


class FPN(nn.Module):
    """Feature pyramid on C3..C5 plus two stride-2 convolutions (P6, P7).

    ``lat_layers[0]`` / ``pred_layers[0]`` act on C5 (the official ordering).
    """

    def __init__(self, in_channels: list[int], channels: int) -> None:
        super().__init__()
        self.lat_layers = nn.ModuleList([nn.Conv2d(c, channels, 1) for c in reversed(in_channels)])
        self.pred_layers = nn.ModuleList([nn.Conv2d(channels, channels, 3, padding=1) for _ in in_channels])
        self.downsample_layers = nn.ModuleList([nn.Conv2d(channels, channels, 3, padding=1, stride=2) for _ in range(NUM_DOWNSAMPLE)])

    def forward(self, convouts: list[torch.Tensor]) -> list[torch.Tensor]:
        n = len(convouts)
        out: list[torch.Tensor] = [convouts[0]] * n
        x: torch.Tensor | None = None
        for k, lat in enumerate(self.lat_layers):
            j = n - 1 - k
            lateral = lat(convouts[j])
            if x is None:
                x = lateral
            else:
                x = F.interpolate(x, size=convouts[j].shape[-2:], mode="bilinear", align_corners=False) + lateral
            out[j] = x
        for k, pred in enumerate(self.pred_layers):
            j = n - 1 - k
            out[j] = F.relu(pred(out[j]))
        for down in self.downsample_layers:
            out.append(down(out[-1]))
        return out  # P3..P7


class Upsample2x(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)


def make_protonet(in_channels: int, channels: int, num_prototypes: int) -> nn.Sequential:
    """Indices 0, 2, 4 (3x3), 6 (x2 upsample), 8 (3x3), 10 (1x1 to the prototypes), as in the official net."""
    c = channels
    return nn.Sequential(
        nn.Conv2d(in_channels, c, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True),
        Upsample2x(), nn.ReLU(inplace=True),
        nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(c, num_prototypes, 1),
    )  # fmt: skip


class PredictionModule(nn.Module):
    """The head shared by every pyramid level: boxes, class scores, mask coefficients per anchor."""

    def __init__(self, channels: int, num_classes: int, num_prototypes: int, num_anchors: int) -> None:
        super().__init__()
        self.num_classes, self.num_prototypes = num_classes, num_prototypes
        self.upfeature = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(inplace=True))
        self.bbox_layer = nn.Conv2d(channels, num_anchors * 4, 3, padding=1)
        self.conf_layer = nn.Conv2d(channels, num_anchors * num_classes, 3, padding=1)
        self.mask_layer = nn.Conv2d(channels, num_anchors * num_prototypes, 3, padding=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b = x.shape[0]
        x = self.upfeature(x)
        loc = self.bbox_layer(x).permute(0, 2, 3, 1).reshape(b, -1, 4)
        conf = self.conf_layer(x).permute(0, 2, 3, 1).reshape(b, -1, self.num_classes)
        coef = torch.tanh(self.mask_layer(x).permute(0, 2, 3, 1).reshape(b, -1, self.num_prototypes))
        return loc, conf, coef


def make_priors(
    feature_sizes: list[tuple[int, int]],
    scales: list[int],
    aspect_ratios: list[float],
    input_size: int,
    square: bool = True,
) -> torch.Tensor:
    """Centre-form anchors ``[N, 4]``, row-major over locations, then aspect ratios, level by level.

    Width is ``scale * sqrt(ar) / input_size``; with ``square`` the height
    equals the width (the official checkpoints were trained that way).
    """
    data: list[float] = []
    for (h, w), scale in zip(feature_sizes, scales):
        for j, i in product(range(h), range(w)):
            x, y = (i + 0.5) / w, (j + 0.5) / h
            for ar in aspect_ratios:
                r = math.sqrt(ar)
                pw = scale * r / input_size
                ph = pw if square else scale / r / input_size
                data += [x, y, pw, ph]
    return torch.tensor(data, dtype=torch.float32).view(-1, 4)


class Yolact(nn.Module):
    """YOLACT instance segmentation network.

    ``forward`` takes a normalised ``B x 3 x S x S`` batch and returns a dict:
    ``loc [B, N, 4]``, ``conf [B, N, C]`` (logits; softmax in eval mode),
    ``mask [B, N, P]`` (tanh coefficients), ``proto [B, h, w, P]`` (ReLU),
    ``priors [N, 4]`` and, in training mode, ``segm [B, C-1, h3, w3]``.
    """

    def __init__(self, arch: YolactArch) -> None:
        super().__init__()
        self.arch = arch
        if arch.block == "mbconv":
            from semslam_plugins.yolact.efficientnet import EfficientNetLite0Backbone

            self.backbone: nn.Module = EfficientNetLite0Backbone()
        else:
            self.backbone = ResNetBackbone(arch)
        self.fpn = FPN(arch.stage_channels[1:], arch.fpn_channels)
        self.proto_net = make_protonet(arch.fpn_channels, arch.proto_channels, arch.num_prototypes)
        n_anchors = len(arch.aspect_ratios)
        self.prediction_layers = nn.ModuleList([PredictionModule(arch.fpn_channels, arch.num_classes, arch.num_prototypes, n_anchors)])
        if arch.semantic_seg:
            self.semantic_seg_conv = nn.Conv2d(arch.fpn_channels, arch.num_classes - 1, 1)
        self._priors: dict[tuple, torch.Tensor] = {}

    def priors_for(self, sizes: list[tuple[int, int]], device: torch.device) -> torch.Tensor:
        key = (tuple(sizes), self.arch.input_size, str(device))
        if key not in self._priors:
            a = self.arch
            self._priors[key] = make_priors(sizes, a.scales, a.aspect_ratios, a.input_size, a.square_anchors).to(device)
        return self._priors[key]

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        feats = self.fpn(self.backbone(x))
        proto = F.relu(self.proto_net(feats[0])).permute(0, 2, 3, 1).contiguous()
        head = self.prediction_layers[0]
        locs, confs, coefs = zip(*(head(f) for f in feats))
        out = {
            "loc": torch.cat(locs, 1),
            "conf": torch.cat(confs, 1),
            "mask": torch.cat(coefs, 1),
            "proto": proto,
            "priors": self.priors_for([tuple(f.shape[-2:]) for f in feats], x.device),
        }
        if self.training:
            if self.arch.semantic_seg:
                out["segm"] = self.semantic_seg_conv(feats[0])
        else:
            out["conf"] = F.softmax(out["conf"], dim=-1)
        return out

    def init_weights(self) -> None:
        """He init for convolutions; the class layer biased towards background (focal-style prior)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        head = self.prediction_layers[0]
        for layer in (head.bbox_layer, head.conf_layer, head.mask_layer):
            nn.init.normal_(layer.weight, std=0.01)
        conf_b = head.conf_layer.bias.data.view(len(self.arch.aspect_ratios), -1)
        conf_b[:, 0] = math.log(self.arch.num_classes * 99.0)  # background prior ~0.99
        if self.arch.block == "mbconv":
            # the ImageNet trunk's C3..C5 (linear projections) have a std of 3-8 on real images
            # against ~0.6 of the slim ResNet: start the FPN's laterals 10x smaller to match
            for lat in self.fpn.lat_layers:
                lat.weight.data.mul_(0.1)
        for blocks in getattr(self.backbone, "layers", []):  # zero-init the last BN of each residual branch
            for blk in blocks:
                last = blk.bn3 if isinstance(blk, Bottleneck) else blk.bn2
                nn.init.zeros_(last.weight)


def _conv_bn_pairs(module: nn.Module) -> list[tuple[str, str]]:
    """The (convolution, batch norm) child names of ``module`` whose norm takes the
    convolution's output directly: the module's own ``conv_bn`` list, or consecutive
    ``Conv2d``, ``BatchNorm2d`` children of an ``nn.Sequential``."""
    if isinstance(module, nn.Sequential):
        names = list(module._modules)
        return [(a, b) for a, b in zip(names, names[1:]) if isinstance(module._modules[a], nn.Conv2d) and isinstance(module._modules[b], nn.BatchNorm2d)]
    return list(getattr(module, "conv_bn", ()))


def fold_batchnorm(model: nn.Module) -> int:
    """Fold every batch norm that follows a convolution into that convolution's weights and
    bias, in place, and replace the norm with ``nn.Identity``; return how many were folded.

    For inference only (the running statistics become constants): the network computes the same
    function up to float rounding, with one pass over each feature map fewer. Every
    ``BatchNorm2d`` of the YOLACT networks here follows a convolution; one that does not is
    left as it is.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    n = 0
    for module in list(model.modules()):
        for conv_name, bn_name in _conv_bn_pairs(module):
            conv, bn = getattr(module, conv_name, None), getattr(module, bn_name, None)
            if not isinstance(conv, nn.Conv2d) or not isinstance(bn, nn.BatchNorm2d):
                continue  # absent in this configuration (an MBConv block without expansion)
            setattr(module, conv_name, fuse_conv_bn_eval(conv.eval(), bn.eval()))
            setattr(module, bn_name, nn.Identity())
            n += 1
    return n


def inference_network(model: Yolact, dtype: torch.dtype | None = None) -> Yolact:
    """A copy of ``model`` for inference: batch norms folded (:func:`fold_batchnorm`), weights
    in channels-last memory order (the layout oneDNN and cuDNN convolve fastest), eval mode, in
    ``dtype`` (default: the model's). The model itself is left as it is."""
    import copy

    dtype = dtype or next(model.parameters()).dtype
    net = copy.deepcopy(model).eval().float()  # folded in float32 even for a half model
    fold_batchnorm(net)
    return net.to(dtype=dtype, memory_format=torch.channels_last)


def count_parameters(model: nn.Module, include_training_only: bool = False) -> int:
    n = 0
    for name, p in model.named_parameters():
        if not include_training_only and name.startswith("semantic_seg_conv"):
            continue
        n += p.numel()
    return n
