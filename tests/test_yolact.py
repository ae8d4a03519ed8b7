"""YOLACT plugin: official checkpoint layout, shapes, Fast NMS, training, shipped model, detector contract."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from semslam.errors import PluginError
from semslam_plugins.yolact.box_utils import decode, encode, fast_nms, greedy_nms, jaccard
from semslam_plugins.yolact.config import make_arch, resnet50, resnet101
from semslam_plugins.yolact.model import Yolact, count_parameters
from semslam_plugins.yolact.render import coco_annotation, write_coco
from semslam_plugins.yolact.weights import WeightsError, infer_arch, load_weights, save_official, save_weights

SHIPPED = Path(__file__).resolve().parents[1] / "plugins" / "yolact" / "weights" / "yolact_effnet_lite0_320.pt"  # the default
#: measured on frames of seeds the shipped model never saw (see plugins/yolact/weights/README.md); floor well below
SHIPPED_PERSON_AP50_FLOOR = 0.6  # measured 0.86 on these frames (9 people) (the small model 0.77; random weights: 0)
SHIPPED_BOX_AP50_FLOOR = 0.35  # all classes; measured 0.63 (the small model 0.75)
SHIPPED_MOVING_IOU_FLOOR = 0.5  # moving mask vs ground-truth people, measured 0.74 (the small model 0.76)


# -- the official layout ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def r50() -> Yolact:
    torch.manual_seed(0)
    m = Yolact(resnet50())
    m.init_weights()
    return m.eval()


def test_resnet50_official_layout_round_trip(r50, tmp_path):
    keys = r50.state_dict()
    # the names and shapes the official yolact_resnet50_54_800000.pth uses
    expected_shapes = {
        "backbone.conv1.weight": (64, 3, 7, 7),
        "backbone.bn1.running_var": (64,),
        "backbone.layers.0.0.downsample.0.weight": (256, 64, 1, 1),
        "backbone.layers.1.0.conv2.weight": (128, 128, 3, 3),  # stride on conv2
        "backbone.layers.2.5.conv3.weight": (1024, 256, 1, 1),
        "backbone.layers.3.2.bn3.weight": (2048,),
        "fpn.lat_layers.0.weight": (256, 2048, 1, 1),  # index 0 is C5
        "fpn.lat_layers.2.weight": (256, 512, 1, 1),
        "fpn.pred_layers.1.weight": (256, 256, 3, 3),
        "fpn.downsample_layers.1.weight": (256, 256, 3, 3),
        "proto_net.0.weight": (256, 256, 3, 3),
        "proto_net.8.weight": (256, 256, 3, 3),
        "proto_net.10.weight": (32, 256, 1, 1),
        "prediction_layers.0.upfeature.0.weight": (256, 256, 3, 3),
        "prediction_layers.0.bbox_layer.weight": (12, 256, 3, 3),
        "prediction_layers.0.conf_layer.weight": (243, 256, 3, 3),
        "prediction_layers.0.mask_layer.weight": (96, 256, 3, 3),
        "semantic_seg_conv.weight": (80, 256, 1, 1),
    }
    for k, shape in expected_shapes.items():
        assert tuple(keys[k].shape) == shape, k
    assert not any(k.startswith("prediction_layers.1") for k in keys)  # one shared head
    assert "backbone.layers.2.6.conv1.weight" not in keys
    path = save_official(r50, tmp_path / "yolact_resnet50_54_800000.pth")
    raw = torch.load(path, weights_only=True)
    assert set(raw) == set(keys)  # a bare state dict, exactly the module's keys
    back = load_weights(path)
    assert back.arch.variant == "resnet50" and back.arch.num_classes == 81 and back.arch.input_size == 550
    assert back.arch.class_names[0] == "person" and len(back.arch.class_names) == 80
    for k, v in back.state_dict().items():
        assert torch.equal(v, keys[k]), k
    # an older checkpoint without num_batches_tracked still loads
    torch.save({k: v for k, v in raw.items() if not k.endswith("num_batches_tracked")}, tmp_path / "old.pth")
    load_weights(tmp_path / "old.pth")


def test_resnet101_keys_infer_the_base_config():
    m = Yolact(resnet101())
    state = m.state_dict()
    assert "backbone.layers.2.22.conv3.weight" in state and "backbone.layers.2.23.conv1.weight" not in state
    arch = infer_arch(state)
    assert arch.variant == "resnet101" and arch.layers == [3, 4, 23, 3] and arch.num_classes == 81
    assert 49e6 < count_parameters(m) < 51e6  # yolact_base has about 50 M parameters


def test_corrupted_state_dict_names_file_and_keys(r50, tmp_path):
    state = {k: v.clone() for k, v in r50.state_dict().items()}
    del state["fpn.pred_layers.2.bias"]
    state["prediction_layers.1.bbox_layer.weight"] = torch.zeros(1)
    state["fpn.pred_layers.0.weight"] = torch.zeros(256, 256, 1, 1)
    path = tmp_path / "broken.pth"
    torch.save(state, path)
    with pytest.raises(WeightsError) as e:
        load_weights(path)
    msg = str(e.value)
    assert str(path) in msg
    assert "missing key(s): fpn.pred_layers.2.bias" in msg
    assert "unexpected key(s): prediction_layers.1.bbox_layer.weight" in msg
    assert "fpn.pred_layers.0.weight (file (256, 256, 1, 1), model (256, 256, 3, 3))" in msg
    torch.save({"a": 1}, tmp_path / "junk.pth")
    with pytest.raises(WeightsError, match="junk.pth"):
        load_weights(tmp_path / "junk.pth")


def test_missing_weights_file_is_a_plugin_error(tmp_path):
    with pytest.raises(PluginError, match=r"nope\.pt does not exist.*semslam yolact train"):
        load_weights(tmp_path / "nope.pt")


# -- shapes and priors ------------------------------------------------------------------------


def test_forward_shapes_at_550(r50):
    with torch.no_grad():
        out = r50(torch.randn(1, 3, 550, 550))
    assert out["loc"].shape == (1, 19248, 4)
    assert out["conf"].shape == (1, 19248, 81)
    assert out["mask"].shape == (1, 19248, 32)
    assert out["proto"].shape == (1, 138, 138, 32)
    assert torch.allclose(out["conf"].sum(-1), torch.ones(1, 19248), atol=1e-4)  # softmax in eval
    assert out["mask"].abs().max() <= 1  # tanh coefficients
    assert out["proto"].min() >= 0  # ReLU prototypes
    pri = out["priors"]
    assert pri.shape == (19248, 4)
    assert torch.equal(pri[:, 2], pri[:, 3])  # the square-anchor quirk
    # first location of P3: centre (0.5/69, 0.5/69), ratios 1, 1/2, 2 with width scale*sqrt(ar)/550
    assert torch.allclose(pri[0], torch.tensor([0.5 / 69, 0.5 / 69, 24 / 550, 24 / 550]))
    assert torch.allclose(pri[1, 2], torch.tensor(24 * 0.5**0.5 / 550))
    assert torch.allclose(pri[3, :2], torch.tensor([1.5 / 69, 0.5 / 69]))  # row-major: next column
    # levels 69, 35, 18, 9, 5 with scales 24..384
    start = 3 * (69 * 69 + 35 * 35 + 18 * 18 + 9 * 9)
    assert torch.allclose(pri[start], torch.tensor([0.1, 0.1, 384 / 550, 384 / 550]))
    assert "segm" not in out


def test_small_variant_is_small():
    m = Yolact(make_arch("small"))
    n = count_parameters(m)
    assert n <= 2.5e6
    m.train()
    out = m(torch.randn(2, 3, 320, 320))
    assert out["segm"].shape == (2, 9, 40, 40) and out["proto"].shape == (2, 80, 80, 32)


def test_small_variant_anchors_fit_standing_people():
    from semslam_plugins.yolact.box_utils import point_form

    arch = make_arch("small", input_size=256)
    m = Yolact(arch)
    pri = m.priors_for([(32, 32), (16, 16), (8, 8), (4, 4), (2, 2)], torch.device("cpu"))
    assert not torch.equal(pri[:, 2], pri[:, 3])  # true heights, not the official square quirk
    square = Yolact(resnet50()).priors_for([(32, 32), (16, 16), (8, 8), (4, 4), (2, 2)], torch.device("cpu"))
    # standing people, 1:3 in the 640x480 frame, at random places and sizes
    rng = np.random.default_rng(0)
    h = rng.uniform(0.2, 0.8, 200)
    w = h * 480 / 640 / 3
    cx, cy = rng.uniform(0.2, 0.8, 200), rng.uniform(0.4, 0.6, 200)
    boxes = torch.tensor(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1), dtype=torch.float32)
    ours = (jaccard(boxes, point_form(pri)).max(1).values >= 0.5).float().mean()
    official = (jaccard(boxes, point_form(square)).max(1).values >= 0.5).float().mean()
    assert ours > 0.7, ours  # most people get real positives, not only the matcher's forced one
    assert official < 0.1, official  # why the small variant changes the anchors


def test_init_from_copies_matching_tensors_and_leaves_new_heads_fresh(tmp_path):
    from semslam_plugins.yolact.train import init_from

    torch.manual_seed(0)
    src = Yolact(make_arch("small", input_size=128))
    src.init_weights()
    with torch.no_grad():
        src.backbone.conv1.weight.add_(1.0)
    path = save_weights(src, tmp_path / "src.pt", half=True)
    dst = Yolact(make_arch("small", ["box", "person"], input_size=128))  # other classes: other conf layer
    dst.init_weights()
    report = init_from(dst, path)
    assert torch.allclose(dst.backbone.conv1.weight, src.backbone.conv1.weight.half().float())
    assert "prediction_layers.0.conf_layer.weight" in report["fresh"]
    assert "prediction_layers.0.bbox_layer.weight" in report["loaded"]
    other = tmp_path / "other.pt"
    torch.save({"x": torch.zeros(3)}, other)
    with pytest.raises(PluginError, match="no tensor matches"):
        init_from(dst, other)


def test_encode_decode_round_trip():
    pri = torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.1, 0.9, 0.05, 0.3]])
    gt = torch.tensor([[0.3, 0.35, 0.62, 0.8], [0.0, 0.7, 0.2, 0.99]])
    assert torch.allclose(decode(encode(gt, pri), pri), gt, atol=1e-6)


# -- Fast NMS ---------------------------------------------------------------------------------


def _boxes(*xywh):
    b = torch.tensor(xywh, dtype=torch.float32)
    return torch.cat([b[:, :2], b[:, :2] + b[:, 2:]], 1)


def test_fast_nms_matches_greedy_on_separated_clusters():
    # three clusters of near-duplicates, plus one isolated box
    boxes = _boxes(
        (0.10, 0.10, 0.20, 0.20), (0.11, 0.10, 0.20, 0.21), (0.09, 0.11, 0.21, 0.19),
        (0.50, 0.50, 0.30, 0.20), (0.52, 0.49, 0.29, 0.21),
        (0.70, 0.05, 0.10, 0.40), (0.71, 0.06, 0.10, 0.38), (0.69, 0.04, 0.11, 0.41),
        (0.30, 0.70, 0.05, 0.05),
    )  # fmt: skip
    scores = torch.tensor([0.9, 0.8, 0.3, 0.75, 0.95, 0.2, 0.6, 0.55, 0.4])
    coeffs = torch.arange(len(boxes), dtype=torch.float32)[:, None]
    kb, kc, cls, sc = fast_nms(boxes, coeffs, scores[None], iou_threshold=0.5)
    ref = greedy_nms(boxes, scores, 0.5)
    assert kc[:, 0].long().tolist() == ref.tolist() == [4, 0, 6, 8]
    assert torch.equal(sc, scores[ref]) and torch.equal(kb, boxes[ref]) and (cls == 0).all()


def test_fast_nms_is_per_class_and_suppresses_chains():
    # A > B > C: IoU(A,B) and IoU(B,C) > 0.5, IoU(A,C) < 0.5.
    boxes = _boxes((0.0, 0.0, 0.30, 0.30), (0.06, 0.0, 0.30, 0.30), (0.12, 0.0, 0.30, 0.30))
    assert jaccard(boxes[:1], boxes[2:])[0, 0] < 0.5 < jaccard(boxes[:1], boxes[1:2])[0, 0]
    scores = torch.tensor([[0.9, 0.8, 0.7], [0.1, 0.2, 0.6]])  # two classes
    coeffs = torch.eye(3)
    _, kc, cls, sc = fast_nms(boxes, coeffs, scores, iou_threshold=0.5)
    kept = sorted(zip(cls.tolist(), kc.argmax(1).tolist()))
    # greedy would keep A and C for class 0; Fast NMS drops C because the (suppressed) B overlaps it
    assert greedy_nms(boxes, scores[0], 0.5).tolist() == [0, 2]
    assert kept == [(0, 0), (1, 2)]
    assert sc.tolist() == sorted(sc.tolist(), reverse=True)
    _, _, _, sc_top = fast_nms(boxes, coeffs, scores, top_k=1, max_detections=1)
    assert sc_top.tolist() == [pytest.approx(0.9)]


# -- training on a tiny hand-made set -------------------------------------------------------------


def _toy_image(rng, w, h):
    img = np.empty((h, w, 3), np.uint8)
    img[:] = rng.integers(40, 200, 3)
    img = np.clip(img.astype(np.int16) + rng.integers(-12, 12, (h, w, 1)), 0, 255).astype(np.uint8)
    objs = []
    for _ in range(int(rng.integers(1, 4))):
        m = np.zeros((h, w), np.uint8)
        if rng.random() < 0.5:  # a "person": head and body
            cx, cy, s = int(rng.integers(20, w - 20)), int(rng.integers(30, h - 30)), int(rng.integers(12, 25))
            cv2.circle(m, (cx, cy - s), int(s * 0.4), 1, -1)
            cv2.rectangle(m, (int(cx - s * 0.4), int(cy - s * 0.6)), (int(cx + s * 0.4), cy + s), 1, -1)
            cid, col = 11, (220, 120, 190)
        else:  # a "box"
            x0, y0 = int(rng.integers(0, w - 30)), int(rng.integers(0, h - 30))
            cv2.rectangle(m, (x0, y0), (x0 + int(rng.integers(12, 30)), y0 + int(rng.integers(12, 30))), 1, -1)
            cid, col = 10, (60, 200, 60)
        for _, om in objs:
            om[m > 0] = 0
        img[m > 0] = col
        objs.append((cid, m))
    return img, [(c, m.astype(bool)) for c, m in objs if m.sum() > 20]


def make_toy_set(out: Path, n: int = 16, seed: int = 0, w: int = 160, h: int = 120) -> Path:
    (out / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    images, anns = [], []
    for i in range(n):
        img, objs = _toy_image(rng, w, h)
        name = f"images/{i:04d}.png"
        cv2.imwrite(str(out / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": name, "width": w, "height": h, "scene": i // 2})
        for cid, m in objs:
            anns.append(coco_annotation(len(anns) + 1, i + 1, cid, m))
    write_coco(out, images, anns)
    return out


def _fixed_set_loss(weights: Path, data: Path) -> float:
    from semslam_plugins.yolact.data import CocoIndex, InstanceDataset, collate
    from semslam_plugins.yolact.loss import YolactLoss
    from semslam_plugins.yolact.train import validation_loss

    model = load_weights(weights)
    ds = InstanceDataset(CocoIndex(data), None, model.arch.input_size, augment=False)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, collate_fn=collate)
    return validation_loss(model, YolactLoss(model.arch.num_classes), loader, torch.device("cpu"))["total"]


def test_short_training_lowers_the_loss_and_resumes(tmp_path):
    from semslam_plugins.yolact.train import TrainOptions, train

    data = make_toy_set(tmp_path / "toy")
    out = tmp_path / "run"
    opts = dict(size=128, batch=4, workers=0, warmup_iters=5, log_every=100, lr=3e-3)
    first = train(data, out, TrainOptions(epochs=1, **opts))
    assert first["epochs"] == 1 and (out / "last.pt").is_file() and (out / "model.pt").is_file()
    loss_1 = _fixed_set_loss(out / "model.pt", data)
    second = train(data, out, TrainOptions(epochs=6, resume=True, **opts))
    assert second["epochs"] == 6 and second["iterations"] > first["iterations"]
    assert len(second["history"]) == 6  # the resumed run continued the first one's history
    loss_6 = _fixed_set_loss(out / "model.pt", data)
    assert loss_6 < 0.8 * loss_1, (loss_1, loss_6)
    lines = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert any("epoch_done" in r for r in lines) and all(np.isfinite(r.get("total", 0)) for r in lines)
    with pytest.raises(PluginError, match="no checkpoint"):
        train(data, tmp_path / "empty", TrainOptions(epochs=1, resume=True, **opts))
    # an exported file keeps the training metadata, naming the file a run started from without its folder
    from typer.testing import CliRunner

    from semslam.apps.cli import app

    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    ckpt["options"]["init"] = str(tmp_path / "somewhere" / "previous.pt")
    torch.save(ckpt, out / "last.pt")
    r = CliRunner().invoke(app, ["yolact", "export", str(out / "last.pt"), str(tmp_path / "shipped.pt"), "--mask-threshold", "0.4"])
    assert r.exit_code == 0, r.output
    meta = load_weights(tmp_path / "shipped.pt").meta
    assert meta["epochs"] == 6 and meta["mask_threshold"] == 0.4 and meta["options"]["init"] == "previous.pt"


def test_bf16_training_lowers_the_loss(tmp_path):
    from semslam_plugins.yolact.train import TrainOptions, train

    data = make_toy_set(tmp_path / "toy")
    out = tmp_path / "run"
    opts = dict(size=128, batch=4, workers=0, warmup_iters=5, log_every=100, lr=3e-3, precision="bf16")
    train(data, out, TrainOptions(epochs=1, **opts))
    loss_1 = _fixed_set_loss(out / "model.pt", data)  # float32, as every validation
    train(data, out, TrainOptions(epochs=6, resume=True, **opts))
    loss_6 = _fixed_set_loss(out / "model.pt", data)
    assert loss_6 < 0.8 * loss_1, (loss_1, loss_6)
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    assert ckpt["options"]["precision"] == "bf16" and all(v.dtype == torch.float32 for v in ckpt["model"].values() if v.is_floating_point())
    with pytest.raises(PluginError, match="fp32 or bf16"):
        train(data, tmp_path / "fp16", TrainOptions(epochs=1, precision="fp16", **{k: v for k, v in opts.items() if k != "precision"}))
    assert not (tmp_path / "fp16").exists()  # refused before anything was written


def test_augmentation_keeps_masks_and_boxes_consistent():
    from semslam_plugins.yolact.data import prepare

    rng = np.random.default_rng(3)
    img, objs = _toy_image(rng, 160, 120)
    masks = np.stack([m.astype(np.uint8) for _, m in objs])
    labels = np.zeros(len(objs), np.int64)
    for k in range(5):
        x, t = prepare(img, masks, labels, 96, np.random.default_rng(k))
        assert x.shape == (3, 96, 96)
        for box, m in zip(t.boxes, t.masks):
            ys, xs = np.nonzero(m.numpy())
            assert np.allclose(box.numpy() * 96, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])


# -- the shipped model and the detector plugin -------------------------------------------------------


VAL_SEEDS = (987_001, 987_002, 987_003)  # never used for training (training seeds start at 1000, < 10_000)


@pytest.fixture(scope="module")
def unseen_frames():
    pytest.importorskip("semslam.sim")
    from semslam.config import SyntheticOptions
    from semslam.sim import SyntheticSequence

    frames = []
    for s in VAL_SEEDS:
        seq = SyntheticSequence(SyntheticOptions(seed=s, frames=60, width=640, height=480, people=2))
        frames += [seq.frame(20), seq.frame(50)]
    return frames


@pytest.fixture(scope="module")
def shipped_detector():
    if not SHIPPED.is_file():
        pytest.fail(f"the shipped model {SHIPPED} is missing")
    from semslam_plugins.yolact import YolactDetector

    det = YolactDetector({"device": "cpu"})  # the detector's defaults
    assert det.weights.resolve() == SHIPPED.resolve()
    return det


def test_every_shipped_weights_file_loads_and_carries_its_record():
    files = sorted(SHIPPED.parent.glob("*.pt"))
    assert SHIPPED in files and len(files) >= 2
    for f in files:
        model = load_weights(f)
        meta = model.meta
        assert model.arch.input_size == meta.get("input_size", meta["options"]["size"]) and model.arch.num_classes == 10, f  # 9 classes and background
        assert meta["options"]["size"] in (256, 320), f  # the training input
        assert meta["validation"]["mask"]["AP50"] > 0.3 and 0 < meta["mask_threshold"] < 1, f
        text = json.dumps(meta)
        assert not any(p in text for p in ("/tmp/", "/work/", "/home/", "/root/")), (f, text)  # no machine's folders


def test_shipped_model_ap_on_unseen_seeds(unseen_frames, shipped_detector, tmp_path):
    from semslam_plugins.yolact.evaluate import evaluate
    from semslam_plugins.yolact.render import frame_instances

    images, anns = [], []
    (tmp_path / "images").mkdir()
    for i, f in enumerate(unseen_frames):
        name = f"images/{i}.png"
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": name, "width": 640, "height": 480})
        for cid, m in frame_instances(f.gt_labels, f.gt_instances):
            anns.append(coco_annotation(len(anns) + 1, i + 1, cid, m))
    write_coco(tmp_path, images, anns)
    m = evaluate(shipped_detector.model, tmp_path, tmp_path / "eval")
    person = m["mask"]["per_class"]["person"]
    assert person["instances"] > 0
    print("shipped model on unseen seeds:", json.dumps({"person": person, "mask_AP50": m["mask"]["AP50"], "box_AP50": m["box"]["AP50"]}))
    assert person["AP50"] >= SHIPPED_PERSON_AP50_FLOOR, m["mask"]["per_class"]
    assert (tmp_path / "eval" / "pr_curve.png").stat().st_size > 1000
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["box"]["AP50"] >= SHIPPED_BOX_AP50_FLOOR


def test_detector_plugin_contract(unseen_frames, shipped_detector):
    from semslam.context import FrameContext
    from semslam.logitems import FrameLog
    from semslam.registry import Registry, get_plugin_manager
    from semslam.types import DynamicMask, Instance

    assert "yolact" in Registry(get_plugin_manager()).names("detector")
    det = shipped_detector
    frame = max(unseen_frames, key=lambda f: int((f.gt_labels == 11).sum()))  # the frame showing most person
    log = FrameLog()
    ctx = FrameContext(run=None, frame=frame, log=log)  # type: ignore[arg-type]
    inst = det.semslam_segment(frame=frame, ctx=ctx)
    assert inst and all(isinstance(i, Instance) for i in inst)
    assert all(i.mask.shape == frame.shape and i.mask.dtype == bool and i.source == "yolact" for i in inst)
    assert any(i.class_name == "person" and i.class_id == 11 for i in inst)
    kinds = {item.kind: item for item in log.items}
    assert kinds["segmentation"].path == "world/camera/image/instances"
    assert set(np.unique(kinds["segmentation"].data["ids"])) - {0} <= set(kinds["segmentation"].data["classes"])
    assert len(kinds["segmentation"].data["classes"]) == len(inst)
    assert kinds["boxes2d"].data["labels"][0].split()[0] in det.class_names
    dm = det.semslam_detect_dynamic(frame=frame, ctx=ctx)
    assert isinstance(dm, DynamicMask) and dm.detector == "yolact" and dm.mask.shape == frame.shape
    moving = [i for i in inst if i.class_name in ("person", "dog")]
    union = np.zeros(frame.shape, bool)
    for i in moving:
        union |= i.mask
    # with the score floor and depth gate off: exactly the moving-class instances
    plain = type(det)({"device": "cpu", "moving_min_score": 0.0, "depth_gate_m": 0.0, "depth_gate_rel": 0.0})
    assert np.array_equal(plain.semslam_detect_dynamic(frame=frame, ctx=ctx).mask, union)
    # by default: the instances scoring at least moving_min_score, each without the pixels far from its median depth
    strong = [i for i in moving if i.score >= det.cfg.moving_min_score]
    assert strong, "no confident person in the test frame"
    assert not (dm.mask & ~union).any()
    for i in moving:
        kept = dm.mask[i.mask].mean()
        if i in strong:
            assert kept > 0.5, (i.score, kept)
        elif not any((j.mask & i.mask).any() for j in strong):
            assert kept == 0.0, (i.score, kept)
    # the people scoring under confirm_below are candidate regions for the fuser, one each, clear of the sure ones
    sure = np.zeros(frame.shape, bool)
    for i in moving:
        if i.score >= det.cfg.confirm_below:
            sure |= det._depth_gate(frame.depth, i.mask)
    assert len(dm.candidates) <= sum(i.score < det.cfg.confirm_below for i in moving)
    assert all(c.shape == frame.shape and c.any() and not (c & ~union).any() and not (c & sure).any() for c in dm.candidates)
    gt_person = frame.gt_labels == 11
    iou = (dm.mask & gt_person).sum() / max((dm.mask | gt_person).sum(), 1)
    print("moving-mask IoU with the ground-truth people:", iou)
    assert iou > SHIPPED_MOVING_IOU_FLOOR, iou
    # nothing moving is in the mask when no moving class is configured
    still = type(det)({"device": "cpu", "moving_classes": []})
    assert not still.semslam_detect_dynamic(frame=frame, ctx=ctx).mask.any()


def test_depth_gate_drops_the_background_a_mask_spills_onto():
    from semslam_plugins.yolact import YolactDetector

    det = YolactDetector({"device": "cpu"})
    depth = np.full((60, 80), 4.0, np.float32)  # a wall at 4 m
    depth[10:50, 30:45] = 2.0  # a person at 2 m
    depth[20:25, 33:36] = 0.0  # no reading
    mask = np.zeros((60, 80), bool)
    mask[8:52, 26:49] = True  # a coarse mask: the person and a rim of wall
    gated = det._depth_gate(depth, mask)
    person = mask & (depth != 4.0)
    assert np.array_equal(gated, person)  # the wall rim goes, the pixels without depth stay
    det_off = YolactDetector({"device": "cpu", "depth_gate_m": 0.0, "depth_gate_rel": 0.0})
    assert np.array_equal(det_off._depth_gate(depth, mask), mask)
    far = np.where(mask, np.float32(2.0), np.float32(2.3))  # background within tolerance of 2 m (0.5 m): kept
    assert np.array_equal(det._depth_gate(far, mask | (far > 0)), mask | (far > 0))


def test_detector_options_are_validated():
    from semslam.errors import ConfigError
    from semslam_plugins.yolact import YolactDetector

    with pytest.raises(ConfigError, match="yolact"):
        YolactDetector({"score_threshold": 2.0})
    with pytest.raises(PluginError, match="missing.pt"):
        YolactDetector({"weights": "missing.pt"})


def test_semslam_weights_file_round_trip_fp16(tmp_path):
    m = Yolact(make_arch("small", input_size=160))
    m.init_weights()
    p = save_weights(m, tmp_path / "s.pt", half=True, inference_only=True, meta={"note": "x"})
    back = load_weights(p)
    assert back.arch.input_size == 160 and not back.arch.semantic_seg and back.meta == {"note": "x"}
    ref = {k: v for k, v in m.state_dict().items() if not k.startswith("semantic_seg_conv")}
    for k, v in back.state_dict().items():
        assert torch.allclose(v.float(), ref[k].float().half().float()), k
    assert p.stat().st_size < 6e6


def test_mask_threshold_travels_with_the_weights(tmp_path):
    from semslam_plugins.yolact.detect import assemble_masks, model_mask_threshold

    torch.manual_seed(0)
    m = Yolact(make_arch("small", input_size=128))
    m.init_weights()
    assert model_mask_threshold(m) == 0.5  # the official value when a file says nothing
    path = save_weights(m, tmp_path / "w.pt", half=True, meta={"mask_threshold": 0.3})
    assert model_mask_threshold(load_weights(path)) == 0.3
    proto = torch.rand(16, 16, 4)
    coef = torch.randn(2, 4)
    boxes = torch.tensor([[0.1, 0.1, 0.9, 0.9], [0.0, 0.0, 0.5, 0.5]])
    low, high = assemble_masks(proto, coef, boxes, 48, 64, 0.3), assemble_masks(proto, coef, boxes, 48, 64, 0.7)
    assert bool((high <= low).all()) and int(low.sum()) > int(high.sum())  # a lower threshold keeps more
    from semslam_plugins.yolact import YolactDetector

    assert YolactDetector({"weights": str(path), "device": "cpu"}).predictor.opts.mask_threshold == 0.3
    assert YolactDetector({"weights": str(path), "device": "cpu", "mask_threshold": 0.6}).predictor.opts.mask_threshold == 0.6


def test_the_input_to_run_at_travels_with_the_weights(tmp_path):
    from typer.testing import CliRunner

    from semslam.apps.cli import app
    from semslam_plugins.yolact import YolactDetector

    torch.manual_seed(0)
    m = Yolact(make_arch("small", input_size=128))
    m.init_weights()
    trained = save_weights(m, tmp_path / "w.pt", half=True, meta={"options": {"size": 128}})
    assert load_weights(trained).arch.input_size == 128  # no record: the training input
    r = CliRunner().invoke(app, ["yolact", "export", str(trained), str(tmp_path / "at160.pt"), "--input-size", "160"])
    assert r.exit_code == 0, r.output
    assert load_weights(tmp_path / "at160.pt").arch.input_size == 160
    assert load_weights(tmp_path / "at160.pt", input_size=192).arch.input_size == 192  # the option wins
    assert YolactDetector({"weights": str(tmp_path / "at160.pt"), "device": "cpu", "worker": False}).predictor.size == 160
    saved = torch.load(tmp_path / "at160.pt", weights_only=False)
    assert saved["arch"]["input_size"] == 128 and saved["meta"]["input_size"] == 160  # the architecture stays the trained one
    r = CliRunner().invoke(app, ["yolact", "export", str(tmp_path / "at160.pt"), str(tmp_path / "again.pt")])  # exported again: kept
    assert r.exit_code == 0 and torch.load(tmp_path / "again.pt", weights_only=False)["arch"]["input_size"] == 128
    assert load_weights(tmp_path / "again.pt").arch.input_size == 160
    r = CliRunner().invoke(app, ["yolact", "info", str(tmp_path / "at160.pt")])
    assert r.exit_code == 0 and "input 160x160 (trained at 128)" in r.output, r.output


def test_mask_threshold_options_are_checked_before_any_file_is_read(tmp_path):
    from typer.testing import CliRunner

    from semslam.apps.cli import app

    for cmd in (["eval", str(tmp_path / "no-such.pt"), str(tmp_path)], ["export", str(tmp_path / "no-such.pt"), str(tmp_path / "out.pt")]):
        r = CliRunner().invoke(app, ["yolact", *cmd, "--mask-threshold", "1.5"])
        assert r.exit_code == 2 and "between 0 and 1" in r.output, r.output
        assert "does not exist" not in r.output  # refused before the weights file was looked at
    assert not (tmp_path / "out.pt").exists()


# -- official inference: preprocessing, legacy keys, integer boxes -------------------------------


def _bilinear_half_pixel(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Bilinear resize with half-pixel centres (source coordinates below 0 clamped to 0), written
    out in numpy: the sampling ``interpolate(..., "bilinear", align_corners=False)`` defines."""

    def taps(n_in: int, n_out: int):
        src = np.maximum((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, (src - i0)[:, None]

    x = img.astype(np.float64)
    r0, r1, wr = taps(x.shape[0], out_h)
    rows = x[r0] * (1 - wr[:, :, None]) + x[r1] * wr[:, :, None]
    c0, c1, wc = taps(x.shape[1], out_w)
    return rows[:, c0] * (1 - wc[None]) + rows[:, c1] * wc[None]


@pytest.mark.parametrize("size", [320, 550])
def test_preprocessing_is_the_official_float_bilinear_resize(seven_scenes, size):
    import torch.nn.functional as F

    from semslam_plugins.yolact.config import PIXEL_MEAN_RGB, PIXEL_STD_RGB
    from semslam_plugins.yolact.detect import preprocess

    name = sorted((seven_scenes / "rgb").iterdir())[10]  # a real Kinect frame, 640x480
    rgb = cv2.cvtColor(cv2.imread(str(name)), cv2.COLOR_BGR2RGB)
    got = preprocess(rgb, size)
    assert got.shape == (3, size, size) and got.dtype == torch.float32
    mean, std = np.asarray(PIXEL_MEAN_RGB), np.asarray(PIXEL_STD_RGB)
    # the official FastBaseTransform's steps: float pixels, interpolate, normalise
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float()
    want = (F.interpolate(x, (size, size), mode="bilinear", align_corners=False)[0] - torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)) / torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
    assert torch.allclose(got, want, atol=1e-5, rtol=0)
    # and the sampling itself, written out independently
    ref = (_bilinear_half_pixel(rgb, size, size) - mean) / std
    assert np.abs(got.permute(1, 2, 0).numpy() - ref).max() < 1e-3
    # the 8-bit OpenCV resize (kept as an option) is another input: INTER_AREA when shrinking, rounded
    assert (preprocess(rgb, size, "cv2") - got).abs().max() > 5e-3  # at least the 8-bit rounding
    with pytest.raises(ValueError, match="official"):
        preprocess(rgb, size, "bicubic")


def test_official_loader_drops_legacy_downsample_and_layer_keys(r50, tmp_path):
    state = dict(r50.state_dict())
    legacy = {
        **state,
        "fpn.downsample_layers.2.weight": torch.zeros(256, 256, 3, 3),  # a v1.0 file's third downsample layer
        "fpn.downsample_layers.2.bias": torch.zeros(256),
        "backbone.layer1.0.conv1.weight": torch.zeros(1),  # a pre-1.0 duplicate of backbone.layers
    }
    torch.save(legacy, tmp_path / "legacy.pth")
    back = load_weights(tmp_path / "legacy.pth")
    for k, v in back.state_dict().items():
        assert torch.equal(v, state[k]), k
    torch.save({**state, "fpn.bogus.weight": torch.zeros(1)}, tmp_path / "bogus.pth")  # anything else is still refused
    with pytest.raises(WeightsError, match="unexpected"):
        load_weights(tmp_path / "bogus.pth")


def test_boxes_are_integers_as_the_official_output(unseen_frames, shipped_detector):
    from semslam_plugins.yolact.detect import DetectOptions, Predictor

    frame = unseen_frames[0]
    model = shipped_detector.model
    ints = Predictor(model, DetectOptions(score_threshold=0.15))(frame.rgb)
    floats = Predictor(model, DetectOptions(score_threshold=0.15, float_boxes=True))(frame.rgb)
    assert len(ints) > 0 and len(ints) == len(floats)
    assert ints.boxes.dtype == np.int64 and floats.boxes.dtype == np.float32
    assert np.array_equal(ints.boxes, np.trunc(floats.boxes).astype(np.int64))
    assert (ints.boxes[:, 2] <= 640).all() and (ints.boxes[:, 3] <= 480).all() and (ints.boxes >= 0).all()


# -- fast inference: folded batch norms, channels-last, masks upsampled inside their boxes ---------


def _calibrated_statistics(model: Yolact, size: int, seed: int = 0) -> None:
    """Give every batch norm the statistics of a random batch and an affine away from the
    identity, so that folding is no no-op and the activations stay of order one."""
    g = torch.Generator().manual_seed(seed)
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in norms:
        m.momentum = None  # running statistics = the mean over the batches seen
        m.weight.data.copy_(torch.rand(m.num_features, generator=g) * 0.6 + 0.7)
        m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.2)
    model.train()
    with torch.no_grad():
        model(torch.randn(4, 3, size, size, generator=g))
    model.eval()


@pytest.mark.parametrize("variant", ["small", "effnet_lite0", "resnet50"])
def test_the_inference_network_folds_every_batch_norm_and_computes_the_same_function(variant):
    from semslam_plugins.yolact.model import inference_network

    torch.manual_seed(0)
    model = Yolact(make_arch(variant, input_size=128))
    model.init_weights()
    _calibrated_statistics(model, 128)
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    net = inference_network(model)
    assert n_bn > 10 and not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules()) == n_bn  # the model is left as it is
    x = torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        want, got = model(x), net(x.contiguous(memory_format=torch.channels_last))
    assert torch.equal(got["priors"], want["priors"])
    for k in ("loc", "conf", "mask", "proto"):  # float rounding only (it adds up over ResNet-50's 53 layers)
        assert float((got[k] - want[k]).abs().max()) <= 1e-3 * max(float(want[k].abs().max()), 1.0), k


def test_windowed_mask_assembly_is_the_full_upsampling():
    import torch.nn.functional as F

    from semslam_plugins.yolact.box_utils import crop
    from semslam_plugins.yolact.detect import assemble_masks

    g = torch.Generator().manual_seed(1)
    # 6x / 8x up, a non-integer ratio, a proto grid larger than the output, boxes past the borders
    for h, w, out_h, out_w in [(80, 80, 480, 640), (13, 17, 48, 64), (69, 69, 480, 640), (80, 80, 33, 41)]:
        for _ in range(5):
            proto = torch.relu(torch.randn(h, w, 32, generator=g))
            coef = torch.randn(6, 32, generator=g) * 0.3
            lo = torch.rand(6, 2, generator=g) * 1.2 - 0.1
            boxes = torch.cat([lo, lo + torch.rand(6, 2, generator=g) * 0.6], 1)
            soft = F.interpolate(crop(torch.sigmoid(proto @ coef.t()), boxes).permute(2, 0, 1)[None], (out_h, out_w), mode="bilinear", align_corners=False)[0]
            for t in (0.3, 0.5):
                full = assemble_masks(proto, coef, boxes, out_h, out_w, t)
                win = assemble_masks(proto, coef, boxes, out_h, out_w, t, windowed=True)
                assert full.any() and torch.equal(full, soft > t)
                differ = win != full  # only where the upsampled value is the threshold to float rounding
                assert int(differ.sum()) <= 2 and bool(((soft[differ] - t).abs() < 1e-5).all()), (h, w, out_h, out_w, t)


def test_fast_inference_gives_the_official_detections_on_real_frames(unseen_frames, shipped_detector):
    from semslam_plugins.yolact.detect import DetectOptions, Predictor

    model = shipped_detector.model
    official = Predictor(model, DetectOptions(score_threshold=0.15, fast=False))
    fast = Predictor(model, DetectOptions(score_threshold=0.15))
    assert fast.net is not model and official.net is model
    n = 0
    for frame in unseen_frames[:3]:
        a, b = official(frame.rgb), fast(frame.rgb)
        assert len(a) == len(b) and np.array_equal(a.classes, b.classes)
        assert np.abs(a.scores - b.scores).max(initial=0) < 1e-4 and np.abs(a.boxes - b.boxes).max(initial=0) <= 1
        assert (a.masks != b.masks).mean() < 1e-4 if len(a) else True
        n += len(a)
    assert n > 0
    from semslam_plugins.yolact import YolactDetector

    plain = YolactDetector({"device": "cpu", "fast": False})  # the detector's option
    assert plain.predictor.net is plain.model and shipped_detector.predictor.net is not shipped_detector.model


def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / max(float((a | b).sum()), 1.0)


def test_bf16_inference_finds_the_float32_detections(unseen_frames, shipped_detector, seven_scenes):
    from semslam_plugins.yolact.detect import DetectOptions, Predictor

    model = shipped_detector.model
    f32 = Predictor(model, DetectOptions(score_threshold=0.15))
    bf16 = Predictor(model, DetectOptions(score_threshold=0.15, precision="bf16"))
    assert bf16.precision == "bf16" and all(p.dtype == torch.bfloat16 for p in bf16.net.parameters())
    assert all(p.dtype == torch.float32 for p in model.parameters())  # the model is left as it is
    real = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in sorted((seven_scenes / "rgb").iterdir())[:60:30]]
    ious = []
    for rgb in [f.rgb for f in unseen_frames[:4]] + real:
        a, b = f32(rgb), bf16(rgb)
        assert b.masks.dtype == bool and b.scores.dtype == np.float32 and b.boxes.dtype == np.int64
        for k in np.flatnonzero(a.scores >= 0.4):  # every confident float32 detection, found again
            same = [j for j in range(len(b)) if b.classes[j] == a.classes[k]]
            best = max(same, key=lambda j: _mask_iou(a.masks[k], b.masks[j]), default=None)
            assert best is not None, (k, a.scores[k])
            ious.append(_mask_iou(a.masks[k], b.masks[best]))
            assert ious[-1] > 0.8 and abs(float(b.scores[best]) - float(a.scores[k])) < 0.06, (k, a.scores[k], b.scores[best], ious[-1])
    # measured: 0.84-1.0, mean 0.98, on synthetic, 7-Scenes and Bonn frames
    assert len(ious) >= 5 and np.mean(ious) > 0.95, ious


def test_precision_options(monkeypatch):
    from semslam.errors import ConfigError
    from semslam_plugins.yolact import YolactDetector, detect

    assert detect.resolve_precision("auto", "cuda") == "fp16"
    assert detect.resolve_precision("fp32", "cpu") == "fp32" and detect.resolve_precision("bf16", "cpu") == "bf16"
    monkeypatch.setattr(detect, "native_bf16_cpu", lambda: False)
    assert detect.resolve_precision("auto", "cpu") == "fp32"  # emulated bf16 is slower than fp32
    monkeypatch.setattr(detect, "native_bf16_cpu", lambda: True)
    assert detect.resolve_precision("auto", "cpu") == "bf16"
    with pytest.raises(ValueError, match="CUDA only"):
        detect.resolve_precision("fp16", "cpu")
    with pytest.raises(ValueError, match="fp8"):
        detect.resolve_precision("fp8", "cpu")
    with pytest.raises(ConfigError, match="precision"):
        YolactDetector({"precision": "fp8"})
    with pytest.raises(PluginError, match="yolact: precision fp16 runs on CUDA only"):
        YolactDetector({"device": "cpu", "precision": "fp16", "weights": "never-read.pt"})  # refused before the weights are looked for
    det = YolactDetector({"device": "cpu", "precision": "bf16", "worker": False})
    assert det.predictor.precision == "bf16"
    assert det.semslam_metrics(None)["yolact"]["precision"] == "bf16"


def test_eval_on_the_training_split_takes_exactly_its_images(tmp_path):
    from typer.testing import CliRunner

    from semslam.apps.cli import app
    from semslam_plugins.yolact.data import CocoIndex, split_indices

    data = make_toy_set(tmp_path / "toy", n=24)  # 12 scenes of two images
    torch.manual_seed(0)
    m = Yolact(make_arch("small", class_names=["box", "person"], input_size=128))
    m.init_weights()
    weights = save_weights(m, tmp_path / "w.pt")
    train_idx, val_idx = split_indices(CocoIndex(data).records, 0.15, 0)
    assert val_idx and train_idx
    for split, want in (("val", len(val_idx)), ("train", len(train_idx)), ("all", 24)):
        r = CliRunner().invoke(app, ["yolact", "eval", str(weights), str(data), "--split", split, "--out", str(tmp_path / split)])
        assert r.exit_code == 0, r.output
        assert json.loads((tmp_path / split / "metrics.json").read_text())["images"] == want
    r = CliRunner().invoke(app, ["yolact", "eval", str(weights), str(data), "--split", "test"])
    assert r.exit_code == 2 and "expected all, val or train" in r.output
    assert json.loads((tmp_path / "all" / "metrics.json").read_text())["input_size"] == 128  # the file's own
    r = CliRunner().invoke(app, ["yolact", "eval", str(weights), str(data), "--input-size", "160", "--out", str(tmp_path / "160")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "160" / "metrics.json").read_text())["input_size"] == 160
