"""Detectors: YOLOX decode, letterbox, NMS, ONNX loading (tiny models built here), replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from optincam.io.tables import Detections
from optincam.vision.detectors import (
    SavedDetections,
    WholeBodyDetector,
    YoloxDetector,
    batched_nms,
    box_iou,
    decode_yolox,
    letterbox,
    load_detector,
    nms,
    unletterbox_boxes,
    yolox_grids,
)

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
YOLOX = SHARED / "models" / "yolox_nano.onnx"
PETS = SHARED / "data" / "pets2009_s2l1"


# ------------------------------------------------------------------ tiny ONNX models


def _const_model(path: Path, input_name: str, input_shape: list, value: np.ndarray,
                 output_name: str = "output", output_shape: list | None = None) -> Path:
    """A model whose output is ``value + 0 * mean(input)`` (it reads the image, so a
    wrongly shaped input fails, but the output is a known constant)."""
    const = numpy_helper.from_array(value.astype(np.float32), "const")
    zero = numpy_helper.from_array(np.array(0.0, np.float32), "zero")
    nodes = [
        helper.make_node("ReduceMean", [input_name], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Add", ["const", "z"], [output_name]),
    ]
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, input_shape)],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT,
                                       output_shape or list(value.shape))],
        initializer=[const, zero])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _raw_yolox(input_hw: tuple[int, int], num_classes: int = 2) -> np.ndarray:
    grid, _ = yolox_grids(input_hw)
    raw = np.zeros((len(grid), 5 + num_classes))
    raw[:, 2:4] = np.log(1.0)
    return raw


def _row(input_hw: tuple[int, int], stride: int, cx: int, cy: int) -> int:
    """Output row of the anchor point (cx, cy) at ``stride``."""
    hi, wi = input_hw
    offset = 0
    for s in (8, 16, 32):
        if s == stride:
            return offset + cy * (wi // s) + cx
        offset += (hi // s) * (wi // s)
    raise ValueError(stride)


# ------------------------------------------------------------------ geometry


def test_box_iou_values() -> None:
    a = np.array([[0, 0, 10, 10], [0, 0, 0, 0]])
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]])
    iou = box_iou(a, b)
    np.testing.assert_allclose(iou[0], [1.0, 50 / 150, 0.0])
    np.testing.assert_allclose(iou[1], [0, 0, 0])


def test_nms_removes_duplicates_keeps_distinct() -> None:
    boxes = np.array([[0, 0, 10, 20], [1, 0, 11, 20], [50, 50, 60, 70], [0.5, 0.5, 10, 20]])
    scores = np.array([0.6, 0.9, 0.5, 0.7])
    keep = nms(boxes, scores, 0.5)
    assert keep.tolist() == [1, 2]
    # Different classes never suppress each other.
    keep2 = batched_nms(boxes, scores, np.array([0, 1, 0, 0]), 0.5)
    assert sorted(keep2.tolist()) == [1, 2, 3]  # 3 (0.7) still suppresses 0 (0.6)


def test_letterbox_places_image_top_left_and_inverse_maps_boxes() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (576, 768, 3), dtype=np.uint8)
    out, r = letterbox(img, (416, 416))
    assert out.shape == (416, 416, 3)
    assert r == pytest.approx(416 / 768)
    # Bottom padding (rows below 576 * r = 312) is 114.
    assert (out[313:] == 114).all()
    boxes = np.array([[100.0, 50.0, 160.0, 230.0], [700.0, 500.0, 768.0, 576.0]])
    back = unletterbox_boxes(boxes * r, r, (768, 576))
    np.testing.assert_allclose(back, boxes, atol=1e-9)
    # Clipping to the image.
    clipped = unletterbox_boxes(np.array([[-5.0, -5.0, 500.0, 500.0]]), r, (768, 576))
    np.testing.assert_allclose(clipped, [[0, 0, 768, 576]])


def test_decode_yolox_synthetic_output() -> None:
    hw = (416, 416)
    raw = _raw_yolox(hw)
    i = _row(hw, 16, 5, 7)
    raw[i, :5] = [0.5, 0.25, np.log(2.0), np.log(4.0), 0.9]
    raw[i, 5] = 0.8  # person
    # A near duplicate from the stride-8 grid, lower score: NMS must drop it.
    j = _row(hw, 8, 11, 14)
    raw[j, :5] = [0.0, 0.5, np.log(4.0), np.log(8.0), 0.8]
    raw[j, 5] = 0.7
    # A confident class-1 object: not a person.
    k = _row(hw, 32, 3, 3)
    raw[k, :5] = [0.5, 0.5, 0.0, 0.0, 0.95]
    raw[k, 6] = 0.95
    boxes, scores = decode_yolox(raw[None], hw, class_id=0, score_threshold=0.3, nms_iou=0.45)
    assert boxes.shape == (1, 4)
    cx, cy = (5 + 0.5) * 16, (7 + 0.25) * 16
    np.testing.assert_allclose(boxes[0], [cx - 16, cy - 32, cx + 16, cy + 32])
    assert scores[0] == pytest.approx(0.72)
    # Without NMS both person boxes survive.
    boxes2, _ = decode_yolox(raw, hw, 0, 0.3, nms_iou=1.0)
    assert len(boxes2) == 2
    with pytest.raises(ValueError, match="does not fit"):
        decode_yolox(raw[:-1], hw)


# ------------------------------------------------------------------ ONNX detectors


def test_yolox_detector_end_to_end_on_tiny_model(tmp_path: Path) -> None:
    hw = (64, 96)
    raw = _raw_yolox(hw)
    i = _row(hw, 8, 4, 3)
    raw[i, :6] = [0.5, 0.5, np.log(1.5), np.log(3.0), 0.9, 0.9]
    path = _const_model(tmp_path / "yolox_tiny.onnx", "images", [1, 3, 64, 96], raw[None])
    det = YoloxDetector(path, input_size=hw, score_threshold=0.5)
    img = np.zeros((128, 192, 3), np.uint8)  # ratio 0.5: boxes double
    out = det.detect(img, frame=12)
    assert isinstance(out, Detections) and len(out) == 1
    assert out.frame.tolist() == [12] and out.class_name.tolist() == ["person"]
    cx, cy = 4.5 * 8, 3.5 * 8
    np.testing.assert_allclose(out.xyxy[0], np.array([cx - 6, cy - 12, cx + 6, cy + 12]) * 2)
    assert out.score[0] == pytest.approx(0.81, abs=1e-6)
    assert isinstance(load_detector(path, input_size=hw), YoloxDetector)


def test_missing_and_corrupt_models_raise_clear_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.onnx"
    with pytest.raises(FileNotFoundError, match="nope.onnx"):
        YoloxDetector(missing)
    with pytest.raises(FileNotFoundError, match="nope.onnx"):
        load_detector(missing)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00\x01 this is not a protobuf \xff" * 10)
    with pytest.raises(ValueError, match="bad.onnx.*not a valid ONNX model"):
        WholeBodyDetector(bad, input_size=(32, 32))
    with pytest.raises(ValueError, match="bad.onnx"):
        load_detector(bad)
    odd = _const_model(tmp_path / "odd.onnx", "images", [1, 3, 32, 32], np.zeros((1, 4)))
    with pytest.raises(ValueError, match="not a raw YOLOX head"):
        YoloxDetector(odd, input_size=(32, 32))
    with pytest.raises(ValueError, match="unsupported detector output shape"):
        load_detector(odd)


def test_wholebody_detector_maps_classes_and_scales_boxes(tmp_path: Path) -> None:
    rows = np.array([
        [0, 0, 0.90, 10, 5, 30, 45],   # body
        [0, 7, 0.80, 15, 5, 25, 15],   # head
        [0, 23, 0.95, 12, 20, 16, 24],  # hand: not wanted
        [0, 0, 0.10, 40, 5, 60, 45],   # weak body: filtered
    ], float)
    path = _const_model(tmp_path / "wb.onnx", "input_bgr", [1, 3, 48, 64], rows,
                        output_name="batchno_classid_score_x1y1x2y2")
    det = load_detector(path)
    assert isinstance(det, WholeBodyDetector)
    assert det.input_size == (48, 64)
    img = np.zeros((96, 128, 3), np.uint8)  # twice the input size
    out = det.detect(img, frame=3)
    assert out.class_name.tolist() == ["person", "head"]
    np.testing.assert_allclose(out.xyxy, rows[:2, 3:] * 2)
    np.testing.assert_allclose(out.score, [0.9, 0.8], atol=1e-6)
    # Head class configurable: treating class 23 as the head.
    det2 = WholeBodyDetector(path, head_class_id=23)
    assert det2.detect(img).class_name.tolist() == ["person", "head"]
    np.testing.assert_allclose(det2.detect(img).xyxy[1], rows[2, 3:] * 2)
    det3 = WholeBodyDetector(path, head_class_id=None)
    assert det3.detect(img).class_name.tolist() == ["person"]


def test_wholebody_symbolic_input_needs_size(tmp_path: Path) -> None:
    path = _const_model(tmp_path / "wbdyn.onnx", "input_bgr", [1, 3, "H", "W"],
                        np.zeros((0, 7)), output_shape=["N", 7])
    with pytest.raises(ValueError, match="input_size"):
        WholeBodyDetector(path)
    det = WholeBodyDetector(path, input_size=(32, 48))
    assert len(det.detect(np.zeros((64, 96, 3), np.uint8))) == 0


def test_saved_detections_replays_by_frame() -> None:
    d = Detections(frame=[2, 0, 2, 5], class_name=["person", "person", "head", "person"],
                   xyxy=np.arange(16, dtype=float).reshape(4, 4) + [0, 0, 10, 10],
                   score=[0.5, 0.6, 0.7, 0.8])
    s = SavedDetections(d)
    assert not s.needs_image
    f2 = s.detect(None, 2)
    assert f2.frame.tolist() == [2, 2] and sorted(f2.class_name.tolist()) == ["head", "person"]
    assert len(s.detect(None, 1)) == 0
    assert s.detect(None, 5).score.tolist() == [0.8]


# ------------------------------------------------------------------ the real model


needs_yolox = pytest.mark.skipif(not YOLOX.is_file(),
                                 reason=f"YOLOX-Nano model not found at {YOLOX}")


@needs_yolox
def test_yolox_input_size_rewrite() -> None:
    det = YoloxDetector(YOLOX, input_size=(320, 480))
    raw, ratio = det.infer_raw(np.full((576, 768, 3), 90, np.uint8))
    assert raw.shape == ((40 * 60 + 20 * 30 + 10 * 15), 85)
    assert ratio == pytest.approx(min(320 / 576, 480 / 768))


@needs_yolox
@pytest.mark.skipif(not (PETS / "View_001.avi").is_file(),
                    reason=f"PETS 2009 video not found at {PETS}")
def test_yolox_finds_people_on_real_pets_frame() -> None:
    import cv2

    cap = cv2.VideoCapture(str(PETS / "View_001.avi"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 700)
    ok, img = cap.read()
    cap.release()
    assert ok
    det = load_detector("yolox_nano") if (SHARED / "models").is_dir() else YoloxDetector(YOLOX)
    out = det.detect(img, frame=700)
    people = out.select(out.score >= 0.5)
    assert len(people) >= 5
    gt = np.loadtxt(PETS / "gt.txt", delimiter=",")
    g = gt[(gt[:, 0] == 701) & (gt[:, 6] == 1)]
    gxyxy = np.column_stack([g[:, 2] - 1, g[:, 3] - 1, g[:, 2] - 1 + g[:, 4],
                             g[:, 3] - 1 + g[:, 5]])
    assert int((box_iou(people.xyxy, gxyxy).max(1) >= 0.5).sum()) >= 5
