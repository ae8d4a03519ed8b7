"""Architecture descriptions of the YOLACT variants (what a checkpoint must carry to be rebuilt)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from semslam import THING_CLASSES

#: COCO's 80 thing classes, in the order of the official checkpoints' class ids 1..80
COCO_CLASSES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
    "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
    "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich", "orange",
    "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch", "potted plant",
    "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard", "cell phone",
    "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors",
    "teddy bear", "hair drier", "toothbrush",
)  # fmt: skip

#: semslam's thing classes (the synthetic generator's labels), in class-id order
SEMSLAM_THING_CLASSES: tuple[str, ...] = tuple(c.name for c in THING_CLASSES)

# mean / std of the official models, in RGB order (YOLACT lists them in BGR)
PIXEL_MEAN_RGB = (123.68, 116.78, 103.94)
PIXEL_STD_RGB = (58.40, 57.12, 57.38)


@dataclass
class YolactArch:
    """Everything needed to rebuild a network; stored inside semslam checkpoints.

    ``block`` is ``bottleneck`` (ResNet-50/101, expansion 4, stride on conv2),
    ``basic`` (two 3x3 convolutions, expansion 1: the slim CPU variant) or ``mbconv``
    (the EfficientNet-Lite0 backbone of :mod:`semslam_plugins.yolact.efficientnet`, whose
    stage layout is fixed: ``layers`` and ``widths`` are then its block counts per stage and
    the channels of C2..C5, informational). Every variant takes the same normalised input
    (:data:`PIXEL_MEAN_RGB`, :data:`PIXEL_STD_RGB`); the EfficientNet trunk converts it to
    the normalisation of its ImageNet weights itself.
    """

    variant: str = "resnet101"
    block: str = "bottleneck"
    layers: list[int] = field(default_factory=lambda: [3, 4, 23, 3])
    widths: list[int] = field(default_factory=lambda: [64, 128, 256, 512])  # planes per stage
    stem_channels: int = 64
    fpn_channels: int = 256
    proto_channels: int = 256
    num_prototypes: int = 32
    class_names: list[str] = field(default_factory=lambda: list(COCO_CLASSES))  # without background
    input_size: int = 550  # square network input (no aspect keeping)
    scales: list[int] = field(default_factory=lambda: [24, 48, 96, 192, 384])  # anchor px on P3..P7
    aspect_ratios: list[float] = field(default_factory=lambda: [1.0, 0.5, 2.0])
    square_anchors: bool = True  # the official models' kept quirk: height = width
    semantic_seg: bool = True  # keep the training-only semantic head (checkpoint compatibility)

    @property
    def num_classes(self) -> int:
        """Classes including background (index 0)."""
        return len(self.class_names) + 1

    @property
    def expansion(self) -> int:
        return 4 if self.block == "bottleneck" else 1

    @property
    def stage_channels(self) -> list[int]:
        return [w * self.expansion for w in self.widths]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> YolactArch:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def resnet101(class_names=COCO_CLASSES) -> YolactArch:
    """``yolact_base``: ResNet-101-FPN at 550."""
    return YolactArch(variant="resnet101", layers=[3, 4, 23, 3], class_names=list(class_names))


def resnet50(class_names=COCO_CLASSES) -> YolactArch:
    """``yolact_resnet50``: ResNet-50-FPN at 550."""
    return YolactArch(variant="resnet50", layers=[3, 4, 6, 3], class_names=list(class_names))


#: anchor shapes of the small variant: the official three plus a tall one, with true heights.
#: Square anchors (the official quirk) reach at most IoU ~0.4 with a standing person's box
#: (about 1:3), below the 0.5 positive threshold, so people would get only their forced match.
SMALL_ASPECT_RATIOS = [1.0, 0.5, 2.0, 0.25]


def small(class_names=SEMSLAM_THING_CLASSES, input_size: int = 320) -> YolactArch:
    """A slim ResNet-18-style network (about 2 M parameters, FPN 64, protonet 48) for real-time CPU use.

    Unlike the official models it has rectangular anchors (:data:`SMALL_ASPECT_RATIOS`).
    """
    return _slim("small", "basic", [2, 2, 2, 2], [24, 48, 96, 192], 24, class_names, input_size)


def _slim(variant: str, block: str, layers: list[int], widths: list[int], stem: int, class_names, input_size: int) -> YolactArch:
    """A CPU-sized variant: FPN 64, protonet 48, rectangular anchors (:data:`SMALL_ASPECT_RATIOS`)."""
    return YolactArch(
        variant=variant,
        block=block,
        layers=list(layers),
        widths=list(widths),
        stem_channels=stem,
        fpn_channels=64,
        proto_channels=48,
        class_names=list(class_names),
        input_size=input_size,
        aspect_ratios=list(SMALL_ASPECT_RATIOS),
        square_anchors=False,
    )


#: EfficientNet-Lite0's outputs C2..C5 (strides 4, 8, 16, 32); the FPN takes C3..C5
EFFNET_LITE0_CHANNELS = [24, 40, 112, 320]
#: the normalisation of the EfficientNet-Lite ImageNet weights: ``(rgb - 127) / 128``
LITE_MEAN_RGB = (127.0, 127.0, 127.0)
LITE_STD_RGB = (128.0, 128.0, 128.0)


def effnet_lite0(class_names=SEMSLAM_THING_CLASSES, input_size: int = 320) -> YolactArch:
    """EfficientNet-Lite0 (ImageNet-pretrained, 3.4 M trunk parameters) with the small
    variant's FPN 64, protonet 48 and rectangular anchors (:data:`SMALL_ASPECT_RATIOS`)."""
    return _slim("effnet_lite0", "mbconv", [1, 2, 2, 3, 3, 4, 1], EFFNET_LITE0_CHANNELS, 32, class_names, input_size)


VARIANTS = {"resnet101": resnet101, "resnet50": resnet50, "small": small, "effnet_lite0": effnet_lite0}


def make_arch(variant: str, class_names=None, input_size: int | None = None) -> YolactArch:
    """Architecture for a variant name (``small``, ``effnet_lite0``, ``resnet50``, ``resnet101``)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown YOLACT variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    arch = VARIANTS[variant]() if class_names is None else VARIANTS[variant](class_names)
    if input_size is not None:
        arch.input_size = int(input_size)
    return arch
