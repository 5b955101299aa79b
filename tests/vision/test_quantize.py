"""Int8 quantisation of the YOLOX detector (``optincam.vision.quantize``).

The real-model tests quantise ``yolox_nano.onnx`` (static with 4 calibration frames from the
first half of PETS09-S2L1, dynamic without calibration) and compare the boxes with fp32's on
frames of the second half.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from optincam.cli.main import main as cli_main
from optincam.geometry.boxes import box_iou
from optincam.vision.detectors import YoloxDetector, load_detector
from optincam.vision.quantize import (
    output_tail_nodes,
    quantize_detector,
    sample_video_frames,
)
from optincam.vision.tracking import PersonTrackerConfig

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
YOLOX = SHARED / "models" / "yolox_nano.onnx"
PETS = SHARED / "data" / "pets2009_s2l1"
VIDEO = PETS / "View_001.avi"

needs_yolox = pytest.mark.skipif(not YOLOX.is_file(),
                                 reason=f"YOLOX-Nano model not found at {YOLOX}")
needs_pets = pytest.mark.skipif(not VIDEO.is_file(),
                                reason=f"PETS 2009 video not found at {VIDEO}")

#: Frames 0-396 calibrate, frames from 397 on are compared (half of the 795 frames).
SPLIT = 397

#: fp32 boxes compared: those scoring at least the person tracker's threshold (the boxes that
#: drive tracking). Below it, int8 loses more: of fp32's boxes scoring 0.5-0.6 on PETS about a
#: third are missing (benchmarks/detector_int8.py).
CONFIDENT = PersonTrackerConfig.score_threshold


def _matched_share(ref_xyxy: np.ndarray, xyxy: np.ndarray, iou: float = 0.5) -> float:
    """Share of the reference boxes overlapping some box of ``xyxy`` at ``iou``."""
    if len(ref_xyxy) == 0:
        return 1.0
    if len(xyxy) == 0:
        return 0.0
    return float((box_iou(ref_xyxy, xyxy).max(1) >= iou).mean())


def _agreement(fp32: YoloxDetector, other: YoloxDetector, frames: list[np.ndarray]
               ) -> tuple[float, int]:
    """Share of fp32's confident boxes (score >= ``CONFIDENT``) that ``other`` finds (any
    box it returns), over all frames; and their number."""
    ref, found = 0, 0.0
    for img in frames:
        a, b = fp32.detect(img), other.detect(img)
        conf = a.xyxy[a.score >= CONFIDENT]
        ref += len(conf)
        found += _matched_share(conf, b.xyxy) * len(conf)
    return found / max(ref, 1), ref


@pytest.fixture(scope="module")
def pets_frames() -> dict[str, list[np.ndarray]]:
    if not (VIDEO.is_file() and YOLOX.is_file()):
        pytest.skip(f"needs {VIDEO} and {YOLOX}")
    return {"calib": sample_video_frames(VIDEO, 4, 0, SPLIT),
            "eval": sample_video_frames(VIDEO, 6, SPLIT, 795)}


@pytest.fixture(scope="module")
def static_model(tmp_path_factory: pytest.TempPathFactory,
                 pets_frames: dict[str, list[np.ndarray]]) -> Path:
    out = tmp_path_factory.mktemp("int8") / "yolox_nano_int8.onnx"
    return quantize_detector(YOLOX, out, pets_frames["calib"], method="static")


# ------------------------------------------------------------------ the real model


@needs_yolox
@needs_pets
def test_static_int8_loads_runs_and_matches_fp32(static_model: Path,
                                                 pets_frames: dict[str, list[np.ndarray]]
                                                 ) -> None:
    assert static_model.is_file()
    assert [p.name for p in static_model.parent.iterdir()] == [static_model.name]  # no temp
    model = onnx.load(str(static_model))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    int8_weights = [i for i in model.graph.initializer if i.data_type == TensorProto.INT8]
    assert len(int8_weights) >= 100  # the 113 convolutions' weights
    # the output tail stays float: the output's producer is the float Transpose
    producer = {o: n for n in model.graph.node for o in n.output}
    assert producer[model.graph.output[0].name].op_type == "Transpose"
    assert static_model.stat().st_size < 0.5 * YOLOX.stat().st_size

    det = load_detector(static_model)
    assert isinstance(det, YoloxDetector)
    fp32 = YoloxDetector(YOLOX)
    share, n = _agreement(fp32, det, pets_frames["eval"])
    assert n >= 20  # the frames have people
    assert share >= 0.9
    # and it finds no crowd of extra confident boxes
    extra = [int((det.detect(img).score >= CONFIDENT).sum()) for img in pets_frames["eval"]]
    assert sum(extra) <= 1.2 * n


@needs_yolox
@needs_pets
def test_static_int8_takes_another_input_size(static_model: Path) -> None:
    det = YoloxDetector(static_model, input_size=(320, 480))
    raw, _ = det.infer_raw(np.full((576, 768, 3), 90, np.uint8))
    assert raw.shape == ((40 * 60 + 20 * 30 + 10 * 15), 85)
    assert np.isfinite(raw).all()


@needs_yolox
@needs_pets
def test_dynamic_int8_keeps_depthwise_float_and_matches_fp32(
        tmp_path: Path, pets_frames: dict[str, list[np.ndarray]]) -> None:
    out = quantize_detector(YOLOX, tmp_path / "dyn.onnx", method="dynamic")
    model = onnx.load(str(out))
    ops = [n.op_type for n in model.graph.node]
    assert "ConvInteger" in ops
    grouped = [n for n in model.graph.node
               if any(a.name == "group" and a.i > 1 for a in n.attribute)]
    assert grouped and all(n.op_type == "Conv" for n in grouped)
    share, n = _agreement(YoloxDetector(YOLOX), load_detector(out), pets_frames["eval"][:2])
    assert n >= 5 and share >= 0.9


@needs_yolox
@needs_pets
def test_static_int8_with_float_convolutions_still_matches(
        tmp_path: Path, pets_frames: dict[str, list[np.ndarray]]) -> None:
    # depthwise convolutions kept float: onnxruntime's WeightBiasQuantization optimiser
    # would re-quantise them per tensor on loading (detectors.DISABLED_OPTIMIZERS)
    src = onnx.load(str(YOLOX))
    grouped = [n.name for n in src.graph.node if n.op_type == "Conv"
               and any(a.name == "group" and a.i > 1 for a in n.attribute)]
    out = quantize_detector(YOLOX, tmp_path / "dwf.onnx", pets_frames["calib"][:2],
                            exclude_nodes=grouped)
    model = onnx.load(str(out))
    inits = {i.name: i for i in model.graph.initializer}
    kept = [n for n in model.graph.node if n.name in set(grouped)]
    assert len(kept) == len(grouped) and all(n.op_type == "Conv" for n in kept)
    assert all(inits[n.input[1]].data_type == TensorProto.FLOAT for n in kept)
    share, n = _agreement(YoloxDetector(YOLOX), load_detector(out), pets_frames["eval"][:3])
    assert n >= 10 and share >= 0.9


@needs_yolox
def test_cli_quantize_detector(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sub" / "q.onnx"
    rc = cli_main(["quantize-detector", "--out", str(out), "--model", str(YOLOX),
                   "--method", "dynamic"])
    assert rc == 0 and out.is_file()
    assert "dynamic" in capsys.readouterr().out
    assert isinstance(load_detector(out), YoloxDetector)
    rc = cli_main(["quantize-detector", "--out", str(tmp_path / "s.onnx"), "--model",
                   str(YOLOX)])
    assert rc == 2
    assert "--calibration-video" in capsys.readouterr().err
    assert not (tmp_path / "s.onnx").exists()


@needs_pets
def test_sample_video_frames_spans_the_range() -> None:
    from optincam.masking.masker import decoded_frames

    got = sample_video_frames(VIDEO, 3, 10, 31)
    first = list(decoded_frames(VIDEO, 31))
    assert len(got) == 3
    for img, i in zip(got, (10, 20, 30), strict=True):
        np.testing.assert_array_equal(img, first[i])
    with pytest.raises(ValueError, match="no frame"):
        sample_video_frames(VIDEO, 3, 900)


# ------------------------------------------------------------------ errors, tiny models


def _flatten_model(path: Path) -> Path:
    """A model whose output [1, 3072] is no YOLOX head."""
    node = helper.make_node("Flatten", ["images"], ["output"], axis=1)
    graph = helper.make_graph(
        [node], "flat", [helper.make_tensor_value_info("images", TensorProto.FLOAT,
                                                       [1, 3, 32, 32])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 3072])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]),
              str(path))
    return path


def test_quantize_errors(tmp_path: Path) -> None:
    img = np.zeros((64, 64, 3), np.uint8)
    src = _flatten_model(tmp_path / "flat.onnx")
    with pytest.raises(ValueError, match="method"):
        quantize_detector(src, tmp_path / "o.onnx", [img], method="fp16")
    with pytest.raises(ValueError, match="calibration_images"):
        quantize_detector(src, tmp_path / "o.onnx", None, method="static")
    with pytest.raises(ValueError, match="calibration image 0"):
        quantize_detector(src, tmp_path / "o.onnx", [np.zeros((4, 4))])
    with pytest.raises(ValueError, match="calibration must be"):
        quantize_detector(src, tmp_path / "o.onnx", [img], calibration="kl")
    with pytest.raises(FileNotFoundError):
        quantize_detector(tmp_path / "missing.onnx", tmp_path / "o.onnx", [img])
    with pytest.raises(ValueError, match="flat.onnx.*not a raw YOLOX head"):
        quantize_detector(src, tmp_path / "o.onnx", method="dynamic")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flat.onnx"]  # nothing left


def test_output_tail_nodes_stop_at_convolutions() -> None:
    w = numpy_helper.from_array(np.ones((2, 3, 1, 1), np.float32), "w")
    shape = numpy_helper.from_array(np.array([1, 4, -1], np.int64), "shape")
    nodes = [helper.make_node("Conv", ["x", "w"], ["c1"], name="conv_reg"),
             helper.make_node("Conv", ["x", "w"], ["c2"], name="conv_obj"),
             helper.make_node("Sigmoid", ["c2"], ["s2"], name="sig"),
             helper.make_node("Concat", ["c1", "s2"], ["cat"], axis=1, name="cat"),
             helper.make_node("Reshape", ["cat", "shape"], ["r"], name="reshape"),
             helper.make_node("Transpose", ["r"], ["y"], perm=[0, 2, 1], name="tr")]
    graph = helper.make_graph(
        nodes, "tail", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 16, 4])], [w, shape])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    assert sorted(output_tail_nodes(model)) == ["cat", "reshape", "sig", "tr"]
