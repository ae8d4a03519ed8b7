"""Reading and writing YOLACT weights: official checkpoints and semslam's own files.

Two layouts are read:

* an **official** checkpoint (``yolact_base_54_800000.pth``...): a bare state
  dict in the original module layout. Its architecture is inferred from the
  keys (bottleneck vs basic blocks, blocks per stage, widths, number of
  classes, prototypes); class names default to COCO's when there are 81 classes;
* a **semslam** file: ``{"format": "semslam-yolact", "arch": {...},
  "state_dict": {...}, "meta": {...}}``, possibly in fp16.

Loading is strict: a missing, unexpected or wrongly shaped key is an error
that names the file and lists the keys.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import torch

from semslam_plugins.yolact.config import COCO_CLASSES, YolactArch
from semslam_plugins.yolact.keys import WeightsError, check_keys
from semslam_plugins.yolact.model import NUM_DOWNSAMPLE, Yolact

log = logging.getLogger(__name__)

FORMAT = "semslam-yolact"


def infer_arch(state: dict[str, torch.Tensor], input_size: int | None = None) -> YolactArch:
    """Rebuild the architecture description of an official-layout state dict from its keys and shapes."""
    try:
        blocks: dict[int, set[int]] = {}
        for k in state:
            m = re.match(r"backbone\.layers\.(\d+)\.(\d+)\.", k)
            if m:
                blocks.setdefault(int(m.group(1)), set()).add(int(m.group(2)))
        if sorted(blocks) != [0, 1, 2, 3]:
            raise KeyError(f"expected backbone.layers.0..3, found stages {sorted(blocks)}")
        layers = [max(blocks[i]) + 1 for i in range(4)]
        bottleneck = "backbone.layers.0.0.conv3.weight" in state
        widths = [int(state[f"backbone.layers.{i}.0.conv1.weight"].shape[0]) for i in range(4)]
        stem = int(state["backbone.conv1.weight"].shape[0])
        fpn_c = int(state["fpn.lat_layers.0.weight"].shape[0])
        proto_c = int(state["proto_net.0.weight"].shape[0])
        n_proto = int(state["proto_net.10.weight"].shape[0])
        n_anchor_out = int(state["prediction_layers.0.bbox_layer.weight"].shape[0])
        n_anchors = n_anchor_out // 4
        num_classes = int(state["prediction_layers.0.conf_layer.weight"].shape[0]) // n_anchors
    except KeyError as e:
        raise WeightsError(f"not a YOLACT state dict: missing {e}") from None
    if n_anchors != 3:
        raise WeightsError(f"expected 3 anchors per location (aspect ratios 1, 1/2, 2), found {n_anchors}")
    if num_classes == len(COCO_CLASSES) + 1:
        names = list(COCO_CLASSES)
    else:
        names = [f"class_{i}" for i in range(1, num_classes)]
    variant = "small"
    if bottleneck and layers == [3, 4, 6, 3]:
        variant = "resnet50"
    elif bottleneck and layers == [3, 4, 23, 3]:
        variant = "resnet101"
    elif bottleneck:
        variant = f"resnet_{'_'.join(map(str, layers))}"
    return YolactArch(
        variant=variant,
        block="bottleneck" if bottleneck else "basic",
        layers=layers,
        widths=widths,
        stem_channels=stem,
        fpn_channels=fpn_c,
        proto_channels=proto_c,
        num_prototypes=n_proto,
        class_names=names,
        input_size=input_size or 550,
        semantic_seg="semantic_seg_conv.weight" in state,
    )


def _legacy_key(key: str) -> bool:
    """What the official loader drops too: pre-1.0 ``backbone.layerN`` duplicates, and
    ``fpn.downsample_layers.K`` beyond ``num_downsample`` (left in files from its v1.0)."""
    if key.startswith("backbone.layer") and not key.startswith("backbone.layers"):
        return True
    parts = key.split(".")
    return key.startswith("fpn.downsample_layers.") and len(parts) > 2 and parts[2].isdigit() and int(parts[2]) >= NUM_DOWNSAMPLE


def _clean_official(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The state dict without the keys the official loader drops (:func:`_legacy_key`)."""
    return {k: v for k, v in state.items() if not _legacy_key(k)}


def check_state_dict(model: Yolact, state: dict[str, torch.Tensor], source: str) -> None:
    """Raise :class:`WeightsError` naming ``source`` unless ``state`` matches ``model`` key for key and shape for shape."""
    check_keys(model.state_dict(), state, source, f"YOLACT {model.arch.variant}")


def load_state_strict(model: Yolact, state: dict[str, torch.Tensor], source: str) -> None:
    """Check ``state`` against ``model`` (see :func:`check_state_dict`) and load it, converting dtypes."""
    check_state_dict(model, state, source)
    expected = model.state_dict()
    full = {k: v.to(expected[k].dtype) for k, v in state.items()}
    for k in expected:
        if k not in full:  # an absent num_batches_tracked
            full[k] = expected[k]
    model.load_state_dict(full, strict=True)


def read_file(path: str | Path) -> dict[str, Any]:
    """Read a weights file safely (``weights_only=True``); raise :class:`WeightsError` naming it."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(
            f"YOLACT weights file {p} does not exist; train one with `semslam yolact train DATA_DIR --out DIR` "
            "(after `semslam yolact render DATA_DIR`), or pass the path of an official checkpoint "
            "(yolact_resnet50_54_800000.pth / yolact_base_54_800000.pth from the YOLACT project page)"
        )
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is reported with the file
        raise WeightsError(f"{p}: cannot read as a torch checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(obj, dict):
        raise WeightsError(f"{p}: expected a state dict or a semslam YOLACT file, got {type(obj).__name__}")
    return obj


def state_dict_of(obj: dict[str, Any], source: str) -> dict[str, torch.Tensor]:
    """The tensors of a file read by :func:`read_file`: a semslam file's state dict, or an
    official checkpoint's (cleaned as the official loader cleans it)."""
    if obj.get("format") == FORMAT:
        return obj["state_dict"]
    state = _clean_official(obj)
    if not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{source}: neither a semslam YOLACT file nor a bare state dict of tensors")
    return state


def load_weights(path: str | Path, device: str | torch.device = "cpu", input_size: int | None = None) -> Yolact:
    """Build the network a weights file describes, load it strictly, and return it in eval mode.

    :param input_size: overrides the network input size (default: the file's: the input it
        records as the one to run at, ``meta["input_size"]``, chosen on validation data, else its
        training input; 550 for official files).
    """
    p = Path(path)
    obj = read_file(p)
    state = state_dict_of(obj, str(p))
    if obj.get("format") == FORMAT:
        arch = YolactArch.from_dict(obj["arch"])
        run_at = input_size or dict(obj.get("meta") or {}).get("input_size")
        if run_at:
            arch.input_size = int(run_at)
    else:
        arch = infer_arch(state, input_size)
    model = Yolact(arch)
    load_state_strict(model, state, str(p))
    model.meta = dict(obj.get("meta", {})) if obj.get("format") == FORMAT else {"source": "official"}  # type: ignore[attr-defined]
    log.info("loaded YOLACT %s (%d classes, input %d) from %s", arch.variant, arch.num_classes - 1, arch.input_size, p)
    return model.to(device).eval()


def save_weights(model: Yolact, path: str | Path, *, half: bool = False, meta: dict[str, Any] | None = None, inference_only: bool = False) -> Path:
    """Write a semslam YOLACT file (architecture + state dict [+ meta]).

    :param half: store floating tensors as fp16 (the shipped model).
    :param inference_only: drop the training-only semantic head.
    """
    arch = YolactArch.from_dict(model.arch.to_dict())
    state = {}
    for k, v in model.state_dict().items():
        if inference_only and k.startswith("semantic_seg_conv"):
            continue
        v = v.detach().cpu()
        state[k] = v.half() if half and v.is_floating_point() else v.clone()
    if inference_only:
        arch.semantic_seg = False
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    torch.save({"format": FORMAT, "arch": arch.to_dict(), "state_dict": state, "meta": dict(meta or {})}, tmp)
    tmp.replace(p)
    return p


def save_official(model: Yolact, path: str | Path) -> Path:
    """Write a bare state dict in the official layout (what the original ``Yolact.save_weights`` writes)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), p)
    return p
