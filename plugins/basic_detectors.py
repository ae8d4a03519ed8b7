"""Reference detectors: ``none`` (reject nothing), ``oracle`` (the source's ground-truth
dynamic mask) and ``gt_labels`` (instances and moving classes from ground-truth labels)."""

from __future__ import annotations

import numpy as np

from semslam import MOVING_CLASS_NAMES, THING_CLASSES, ComponentOptions, DynamicMask, Frame, Instance, NoOptions, PluginError, class_name, hookimpl, validate_options


class NoneDetector:
    """Rejects nothing: every pixel is treated as static (the no-rejection baseline)."""

    name = "none"

    def __init__(self, options: dict) -> None:
        validate_options(NoOptions, options, self.name)

    @hookimpl
    def semslam_detect_dynamic(self, frame: Frame, ctx) -> DynamicMask:
        return DynamicMask(self.name, np.zeros(frame.shape, bool))


class OracleDetector:
    """The ground-truth dynamic mask the source provides (synthetic, or a TUM folder's masks/).

    ``exact_mask``: the mask guard (:mod:`semslam.guard`) does not check it when it is the only
    detector (with ``none``): it is the reference the guard's decisions are measured against."""

    name = "oracle"
    exact_mask = True

    def __init__(self, options: dict) -> None:
        validate_options(NoOptions, options, self.name)

    @hookimpl
    def semslam_detect_dynamic(self, frame: Frame, ctx) -> DynamicMask:
        if frame.gt_dynamic is None:
            raise PluginError(f"detector 'oracle': frame {frame.stamp_name} has no ground-truth dynamic mask; use the synthetic source or a TUM folder with masks/<timestamp>.png")
        return DynamicMask(self.name, frame.gt_dynamic)


class GtLabelsConfig(ComponentOptions):
    moving_classes: list[str] = list(MOVING_CLASS_NAMES)  # classes rejected as dynamic
    min_pixels: int = 50  # smaller instances are ignored


class GtLabelsSegmenter:
    """Instances from the source's ground-truth labels (a perfect segmenter, for mapping tests)."""

    name = "gt_labels"
    Config = GtLabelsConfig

    def __init__(self, options: dict) -> None:
        self.cfg = validate_options(GtLabelsConfig, options, self.name)
        self._things = {c.id for c in THING_CLASSES}

    @hookimpl
    def semslam_segment(self, frame: Frame, ctx) -> list[Instance]:
        if frame.gt_labels is None or frame.gt_instances is None:
            raise PluginError(f"detector 'gt_labels': frame {frame.stamp_name} has no ground-truth labels/instances")
        out = []
        for iid in np.unique(frame.gt_instances):
            if iid == 0:
                continue
            m = frame.gt_instances == iid
            n = int(m.sum())
            if n < self.cfg.min_pixels:
                continue
            cid = int(np.bincount(frame.gt_labels[m]).argmax())
            if cid not in self._things:
                continue
            ys, xs = np.nonzero(m)
            out.append(Instance(cid, class_name(cid), 1.0, m, (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)), self.name))
        return out

    @hookimpl
    def semslam_detect_dynamic(self, frame: Frame, ctx) -> DynamicMask:
        mask = np.zeros(frame.shape, bool)
        for inst in ctx.instances:
            if inst.source == self.name and inst.class_name in self.cfg.moving_classes:
                mask |= inst.mask
        return DynamicMask(self.name, mask)


@hookimpl
def semslam_register_detectors():
    return [NoneDetector, OracleDetector, GtLabelsSegmenter]
