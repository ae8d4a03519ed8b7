"""The per-instance mask fusion (plugins/fusion.py) on small crafted masks."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from semslam.config import FusionOptions, RunConfig
from semslam.types import DynamicMask, Instance
from semslam_plugins.fusion import fuse, fuse_instances, semslam_fuse_masks, semslam_metrics

SHAPE = (60, 80)


def box(y0, y1, x0, x1) -> np.ndarray:
    m = np.zeros(SHAPE, bool)
    m[y0:y1, x0:x1] = True
    return m


def inst(name: str, mask: np.ndarray, score: float = 0.9, source: str = "yolact") -> Instance:
    ys, xs = np.nonzero(mask)
    return Instance(0, name, score, mask, (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)), source)


def run(motion: np.ndarray, instances: list[Instance], verdict: np.ndarray | None = None, depth=None, state=None, tracks=None, **opts) -> np.ndarray:
    """Fuse a motion detector's mask with a segmenter's instances and its own verdict (by
    default, as yolact makes it: its people and dogs)."""
    if verdict is None:
        verdict = np.zeros(SHAPE, bool)
        for i in instances:
            if i.class_name in ("person", "dog"):
                verdict |= i.mask
    masks = [DynamicMask("lk_vibe", motion), DynamicMask("yolact", verdict)]
    out = fuse_instances(masks, instances, SHAPE, FusionOptions(**opts), depth, {"yolact"}, state, tracks)
    assert out is not None and out.dtype == bool and out.shape == SHAPE
    return out


def test_person_without_motion_is_masked_whole():
    person = box(5, 45, 10, 25)
    out = run(np.zeros(SHAPE, bool), [inst("person", person)])
    assert np.array_equal(out, person)


def test_chair_with_motion_on_part_of_it_is_masked_whole():
    chair = box(20, 50, 40, 70)  # 900 px
    motion = box(20, 29, 40, 70)  # its top 30 %
    assert np.array_equal(run(motion, [inst("chair", chair)], instance_overlap=0.25), chair)  # 30 % of it moves: the whole chair
    half = box(20, 38, 40, 70)  # 60 %: over the default instance_overlap (0.5)
    assert np.array_equal(run(half, [inst("chair", chair)]), chair)
    # 30 % is under the default instance_overlap: not moved whole, but too much to be noise (veto_cover): its motion stays
    assert np.array_equal(run(motion, [inst("chair", chair)]), motion)
    assert not run(motion, [inst("chair", chair)], veto_cover=1.0).any()  # every motion pixel on a static instance dropped


def test_a_box_the_segmenter_calls_static_keeps_the_motion_on_it():
    # a box sliding sideways: the motion detector sees its leading and trailing edges (25 % of it),
    # the segmenter a box, not a mover; too little moves to mask the box whole, too much to be noise
    crate = box(15, 45, 20, 60)  # 1200 px
    edges = box(15, 45, 20, 25) | box(15, 45, 55, 60)  # 300 px
    assert np.array_equal(run(edges, [inst("box", crate)]), edges)
    speck = box(28, 31, 38, 42)  # 1 %: noise, dropped
    assert not run(speck, [inst("box", crate)]).any()
    assert not run(edges, [inst("box", crate)], veto_cover=0.3).any()  # under the option's share: dropped


def test_a_static_verdict_does_not_overrule_an_overlapping_instance_that_keeps_its_motion():
    # a box sliding in front of a wall that the segmenter also calls one wall-sized object ("tv"):
    # the box's moving edges are too few pixels of the huge instance to count, but its own box keeps them
    wall = box(0, 60, 0, 80)  # 4800 px
    crate = box(15, 45, 20, 60)  # 1200 px
    edges = box(15, 45, 20, 25) | box(15, 45, 55, 60)  # 300 px: 25 % of the box, 6 % of the wall
    assert not run(edges, [inst("tv", wall)]).any()  # the wall alone: noise on a still object, dropped
    assert np.array_equal(run(edges, [inst("tv", wall), inst("box", crate)]), edges)
    assert np.array_equal(run(edges, [inst("box", crate), inst("tv", wall)]), edges)  # in either order


def test_a_static_instance_vetoes_motion_on_its_own_surface_only():
    depth = np.full(SHAPE, 4.0, np.float32)  # a cabinet 4 m away fills the mask ...
    cabinet = box(10, 50, 10, 70)  # 2400 px
    mover = box(20, 30, 30, 40)  # 100 px (4 %) moving 1.5 m in front of it, the segmenter missed it
    depth[mover] = 2.5
    assert not run(mover, [inst("cabinet", cabinet)]).any()  # without depth: noise on the cabinet
    assert np.array_equal(run(mover, [inst("cabinet", cabinet)], depth=depth), mover)  # off its surface: not judged, kept
    speck = box(40, 43, 50, 53)  # on the cabinet's surface: still dropped
    assert np.array_equal(run(mover | speck, [inst("cabinet", cabinet)], depth=depth), mover)


def test_the_background_a_mover_uncovers_is_no_motion():
    # a person 1.5 m away in front of a wall 4 m away; the motion detector also fires on the wall
    # beside the person (where they just were) and on a second mover far from them
    depth = np.full(SHAPE, 4.0, np.float32)
    person = box(10, 50, 30, 40)
    depth[person] = 1.5
    trail = box(10, 50, 40, 46)  # right behind the person, on the wall
    other = box(5, 15, 65, 75)  # far from the person: another mover the segmenter does not know
    depth[other] = 3.0
    ahead = box(10, 50, 26, 30)  # the person's own front edge the segmenter missed (their depth)
    depth[ahead] = 1.5
    motion = person | trail | other | ahead
    out = run(motion, [inst("person", person)], depth=depth)
    assert np.array_equal(out, person | other | ahead)
    assert np.array_equal(run(motion, [inst("person", person)], depth=depth, trail_px=0), motion)  # off
    assert np.array_equal(run(motion, [inst("person", person)], depth=depth, trail_px=3), person | other | ahead | box(10, 50, 43, 46))
    assert np.array_equal(run(motion, [inst("person", person)]), motion)  # without depth nothing is known to lie behind


def test_motion_outside_instances_must_persist_from_one_frame_to_the_next():
    # beside a person the segmenter outlines: a mover it does not know (a box sliding 3 px a
    # frame) and a speck of noise that blinks on for one frame, then another elsewhere
    person = box(10, 50, 30, 40)
    crate = lambda k: box(5, 15, 60 + 3 * k, 68 + 3 * k)  # noqa: E731
    specks = [box(52, 55, 5, 8), box(40, 43, 10, 13), box(52, 55, 5, 8)]
    state: dict = {}
    outs = [run(person | crate(k) | specks[k], [inst("person", person)], state=state) for k in range(3)]
    assert np.array_equal(outs[0], person | crate(0) | specks[0])  # the first frame: nothing to compare with
    assert np.array_equal(outs[1], person | crate(1))  # the box persists, the new speck does not
    assert np.array_equal(outs[2], person | crate(2))  # a speck where one was two frames ago is still new
    state = {}
    outs = [run(person | crate(k) | specks[k], [inst("person", person)], state=state, persist_px=0) for k in range(2)]
    assert np.array_equal(outs[1], person | crate(1) | specks[1])  # off
    far = [run(person | crate(4 * k), [inst("person", person)], state=state, persist_px=2) for k in range(2)]
    assert np.array_equal(far[1], person)  # moved 12 px: out of reach of 2 px


@pytest.mark.parametrize("frames", [1, 3])
def test_in_the_first_frames_an_unsure_person_stands_on_the_segmenters_word(frames):
    person = box(5, 45, 10, 25)
    unsure = inst("person", person, 0.45)  # over moving_min_score, under confirm_below: a candidate
    verdict = person.copy()
    empty = np.zeros(SHAPE, bool)
    masks = [DynamicMask("lk_vibe", empty), DynamicMask("yolact", verdict, candidates=[person])]
    state: dict = {}
    opts = FusionOptions(verdict_frames=frames)
    for _ in range(frames):  # the motion detectors have too few earlier frames to confirm motion: the segmenter's verdict stands
        assert np.array_equal(fuse_instances(masks, [unsure], SHAPE, opts, None, {"yolact"}, state), person)
    later = fuse_instances(masks, [unsure], SHAPE, opts, None, {"yolact"}, state)
    assert not later.any()  # from then on, unconfirmed by motion: left out


def test_chair_without_motion_is_not_masked_and_its_noise_is_dropped():
    chair = box(20, 50, 40, 70)
    assert not run(np.zeros(SHAPE, bool), [inst("chair", chair)]).any()
    speck = box(30, 33, 50, 53)  # 1 % of it: noise on a still chair
    assert not run(speck, [inst("chair", chair)]).any()  # instance_veto drops it
    assert np.array_equal(run(speck, [inst("chair", chair)], instance_veto=False), speck)


def test_motion_outside_every_instance_passes_through():
    chair = box(20, 50, 40, 70)
    elsewhere = box(2, 10, 2, 30)  # something the segmenter does not know (a door, a panel)
    out = run(elsewhere, [inst("chair", chair)])
    assert np.array_equal(out, elsewhere)
    low = inst("chair", box(0, 12, 0, 35), score=0.1)  # under instance_min_score: not judged, the motion passes over it
    assert np.array_equal(run(elsewhere, [low]), elsewhere)


def test_an_unsure_person_needs_motion():
    person = box(5, 45, 10, 25)  # 600 px, not in the segmenter's own verdict (scoring too low for it)
    empty = np.zeros(SHAPE, bool)
    assert not run(empty, [inst("person", person, 0.35)], verdict=empty).any()
    legs = box(30, 45, 10, 25)  # 37 % of it moves: over confirm_overlap (0.2)
    assert np.array_equal(run(legs, [inst("person", person, 0.35)], verdict=empty), person)


def test_a_dynamic_instance_is_filled_without_its_spill_onto_the_wall():
    depth = np.full(SHAPE, 4.0, np.float32)  # a wall 4 m away
    chair = box(20, 50, 40, 70)
    depth[22:50, 42:68] = 1.5  # the chair, 1.5 m away; the mask's rim lies on the wall
    out = run(box(20, 50, 40, 70), [inst("chair", chair)], depth=depth, instance_veto=True)
    assert out[22:50, 42:68].all()
    part = box(30, 45, 45, 65)  # 300 of the 728 chair pixels move (41 %) ...
    out = run(part, [inst("chair", chair)], depth=depth)
    assert np.array_equal(out, part)  # ... under 0.5: not filled whole, only the motion itself stays
    out = run(box(22, 45, 42, 68), [inst("chair", chair)], depth=depth)  # 598 of 728 (82 %): the chair, not the wall rim
    assert out[22:50, 42:68].all() and not out[20:22, 40:70].any() and not out[:, 40:42].any()


def test_noisy_motion_is_no_evidence():
    """With ``motion_trust`` set, motion that mostly lies away from the segmenter's movers is not
    trusted: it neither makes a chair dynamic nor passes outside the instances, except right
    beside a mover. By default (0) the motion is trusted and passes outside the instances."""
    person = box(5, 45, 10, 25)
    chair = box(20, 50, 40, 70)
    noise = box(0, 60, 30, 80) | box(5, 45, 25, 27)  # the whole right side, and two columns beside the person
    state: dict = {}
    default = run(noise, [inst("person", person), inst("chair", chair)], state={})
    assert (default & noise & ~chair & ~person).sum() == (noise & ~chair & ~person).sum()  # passes where no instance is judged static
    out = run(noise, [inst("person", person), inst("chair", chair)], state=state, trust_min_px=100, motion_trust=0.9)
    assert state["trust"] < 0.9
    assert np.array_equal(out, person | box(5, 45, 25, 27) & box(0, 60, 0, 28))  # the person, and the motion within near_px (3) of it
    trusting: dict = {}
    out = run(box(5, 45, 10, 27), [inst("person", person)], state=trusting, trust_min_px=100, motion_trust=0.9)  # the motion is on the mover
    assert trusting["trust"] >= 0.9 and np.array_equal(out, box(5, 45, 10, 27))
    out = run(box(20, 38, 40, 70) | box(2, 8, 2, 8), [inst("chair", chair)], state=trusting, trust_min_px=100, motion_trust=0.9, persist_px=0)  # a later frame: the chair moves
    assert np.array_equal(out, chair | box(2, 8, 2, 8))  # (the speck is new: kept only with persist_px 0)
    out = run(box(20, 38, 40, 70) | box(2, 8, 2, 8), [inst("chair", chair)], state=state, trust_min_px=100, motion_trust=0.9)  # the same, after the noise
    assert not out.any()


def test_a_movers_spill_stays_only_on_its_own_motion_evidence():
    # a person the segmenter outlines, and the motion detector's region around them: the floor it
    # grew onto (no track), a box the person carries (its tracks move with them), a ghost where they
    # stood (tracks on the camera motion), and a mover elsewhere that touches no instance (no track)
    person = box(10, 50, 30, 40)
    floor = box(50, 58, 32, 50)  # below the person's feet, joined to them
    carried = box(20, 30, 40, 60)  # held out to the right
    ghost = box(10, 50, 10, 30)  # on the left, where they were
    other = box(2, 8, 65, 78)
    motion = person | floor | carried | ghost | other
    uv = np.array([[50.0, 22.0], [55.0, 27.0], [57.0, 24.0], [15.0, 20.0], [16.0, 40.0], [14.0, 30.0], [12.0, 45.0]])
    state = np.array([-1, -1, 1, 1, 1, -1, 1], np.int8)  # the box: two off, one on; the ghost: three on, one off
    near = lambda m, px: box(max(0, 10 - px), 50 + px, 30 - px, 40 + px) & m  # noqa: E731  (what lies within px of the person)
    kept: dict = {}
    out = run(motion, [inst("person", person)], tracks=(uv, state), state=kept, clip_px=5, persist_px=0)
    assert np.array_equal(out, person | carried | other | near(floor | ghost, 5))
    assert kept["spill_px"] == int(((floor | ghost) & ~near(floor | ghost, 5)).sum())  # counted for metrics.json
    assert np.array_equal(run(motion, [inst("person", person)], tracks=(uv, state), clip_px=12), person | carried | other | near(floor | ghost, 12))
    assert np.array_equal(run(motion, [inst("person", person)], tracks=(uv, state), clip_px=0), motion)  # off
    assert np.array_equal(run(motion, [inst("person", person)], clip_px=5), motion)  # no tracks: no spill is judged
    # the ghost's tracks turn: more of them off the camera motion than on it, and it stays
    turned = state.copy()
    turned[[3, 4]] = -1
    assert np.array_equal(run(motion, [inst("person", person)], tracks=(uv, turned), clip_px=5), person | carried | ghost | other | near(floor, 5))


def test_the_spill_pixels_are_summed_into_metrics_json():
    run_ = SimpleNamespace(frame_metrics=[{"fusion/spill_px": 120}, {"ape_m": 0.01}, {"fusion/spill_px": 0}, {"fusion/spill_px": 30}])
    assert semslam_metrics(run_) == {"fusion": {"frames": 3, "spill_px": 150}}
    assert semslam_metrics(SimpleNamespace(frame_metrics=[{"ape_m": 0.0}])) is None  # no frame fused per instance


def test_without_instances_or_motion_the_union_as_before():
    motion, seg = box(5, 15, 5, 15), box(20, 30, 40, 50)
    masks = [DynamicMask("lk_vibe", motion), DynamicMask("yolact", seg)]
    assert fuse_instances(masks[:1], [], SHAPE, FusionOptions(), None, {"yolact"}) is None  # no segmenter's mask
    assert fuse_instances(masks[1:], [inst("person", seg)], SHAPE, FusionOptions(), None, {"yolact"}) is None  # no motion mask
    assert np.array_equal(fuse(masks, SHAPE, 0.2), motion | seg)


def _ctx(instances, detectors, fusion=None):
    cfg = RunConfig(fusion=fusion or {})
    run = SimpleNamespace(config=cfg, state={}, components={"detector": detectors})
    return SimpleNamespace(run=run, instances=instances)


class _Segmenter:
    name = "yolact"

    def semslam_segment(self, frame, ctx):  # what makes it a segmenter to the fuser
        return []


def test_the_hook_judges_instances_and_can_be_switched_off():
    chair = box(20, 50, 40, 70)
    speck = box(30, 33, 50, 53)
    elsewhere = box(2, 10, 2, 30)
    frame = SimpleNamespace(shape=SHAPE, depth=None)
    masks = [DynamicMask("lk_vibe", speck | elsewhere), DynamicMask("yolact", np.zeros(SHAPE, bool))]
    out = semslam_fuse_masks(frame=frame, masks=masks, ctx=_ctx([inst("chair", chair)], [object(), _Segmenter()]))
    assert np.array_equal(out, elsewhere)  # the noise on the still chair dropped
    off = semslam_fuse_masks(frame=frame, masks=masks, ctx=_ctx([inst("chair", chair)], [_Segmenter()], {"instances": False}))
    assert np.array_equal(off, speck | elsewhere)  # the plain union
    # a frame without instances: the segmenter is known from the run's components
    alone = semslam_fuse_masks(frame=frame, masks=masks, ctx=_ctx([], [_Segmenter()]))
    assert np.array_equal(alone, speck | elsewhere)
