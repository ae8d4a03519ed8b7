"""``benchmarks/bench_yolact.py --real``: static structure judged with the ground-truth poses."""

from __future__ import annotations

from semslam.config import SyntheticOptions
from semslam.sim import SyntheticSequence
from tests._bench import bench


def test_static_pixels_keep_the_room_and_drop_the_walkers():
    """On a synthetic sequence (true poses, true dynamic masks) the pixels called static are the room's,
    and the walkers' pixels, where their place was seen, are not."""
    b = bench("bench_yolact")
    seq = SyntheticSequence(SyntheticOptions(seed=3, frames=31, width=160, height=120, people=2))
    frames = [seq.frame(i) for i in range(31)]
    checked = 0
    for i in (10, 15, 20):
        static, known = b.static_pixels(frames, i, gap=10)
        dyn = frames[i].gt_dynamic
        assert not (static & ~known).any()
        room = known & ~dyn
        assert static[room].mean() > 0.95  # the room, seen again in both neighbours, agrees
        if (known & dyn).sum() > 50:
            assert static[known & dyn].mean() < 0.5  # a walker moved away from where it stood
            checked += 1
    assert checked, "no walker in view"
