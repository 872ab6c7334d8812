"""The int8 copy of the shipped model: it runs in onnxruntime, stays close to the float graph,
and quantizes each row on its own (a row computes the same bits alone as in any batch)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import onnxruntime
import pytest

from trainer_paths import REPO
from touchwalker_train import quantize

SHIPPED = REPO / "models" / "motionnet.onnx"


@pytest.fixture(scope="module")
def int8(tmp_path_factory):
    folder = tmp_path_factory.mktemp("int8")
    src = folder / "motionnet.onnx"
    shutil.copy(SHIPPED, src)
    shutil.copy(SHIPPED.with_suffix(".json"), src.with_suffix(".json"))
    dst = folder / "motionnet-int8.onnx"
    record = quantize.quantize(src, dst, rows=64)
    return src, dst, record


def run(path, x):
    return onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(["y"], {"x": x})[0]


def test_the_experts_products_are_int8_and_the_sidecar_says_so(int8):
    src, dst, record = int8
    assert record["matmuls"] == 3
    for path in (dst, REPO / "models" / "motionnet-int8.onnx"):
        ops = [n.op_type for n in __import__("onnx").load(str(path)).graph.node]
        assert ops.count("MatMulIntegerToFloat") == 3 and "DynamicQuantizeMatMul" not in ops, path
    sidecar = json.loads(dst.with_suffix(".json").read_text())
    assert sidecar["quantization"] == record
    assert "autoregressive" not in sidecar["metrics"], "the float model's eval figures must not carry over"
    assert dst.stat().st_size < 0.4 * src.stat().st_size


def test_outputs_stay_close_to_the_float_graph(int8):
    src, dst, record = int8
    x = quantize.check_rows(__import__("onnx").load(str(src)), 32, seed=5)
    difference = np.abs(run(src, x) - run(dst, x))
    assert difference.mean() < 0.01 and record["mean_abs_vs_float"] < 0.01
    assert difference.max() < 0.2


def test_the_blend_and_the_folded_shapes_compute_what_the_plain_int8_graph_does(int8, tmp_path, monkeypatch):
    import onnx

    src, dst, _ = int8
    plain = onnx.load(str(src))
    monkeypatch.setattr(quantize, "_mixture_after", lambda *_: None)
    quantize.quantize_graph(plain)
    path = tmp_path / "plain.onnx"
    onnx.save(plain, str(path))
    fused = onnx.load(str(dst)).graph.node
    assert len(fused) < 0.6 * len(onnx.load(str(src)).graph.node), "the shape arithmetic is left"
    assert not any(n.op_type == "ReduceSum" for n in fused), "the export's blend is left"
    for batch in (1, 5, 40):
        x = quantize.check_rows(plain, batch, seed=batch)
        np.testing.assert_allclose(run(dst, x), run(path, x), rtol=0, atol=1e-4)


@pytest.mark.parametrize("which", ["fresh", "shipped"])
def test_a_row_computes_the_same_bits_whatever_else_is_in_its_batch(int8, which):
    """A session's output must not depend on who else is in the tick's batch: each row alone,
    then beside few, many, quiet (inputs at the normalisation's mean) and loud other rows."""
    import onnx

    src, dst, _ = int8
    path = dst if which == "fresh" else REPO / "models" / "motionnet-int8.onnx"
    graph = onnx.load(str(src))
    rows = quantize.check_rows(graph, 4, seed=9)
    others = quantize.check_rows(graph, 64, seed=10)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    alone = np.concatenate([session.run(["y"], {"x": rows[i:i + 1]})[0] for i in range(len(rows))])
    batches = {"one other": others[:1], "three others": others[:3], "64 others": others,
               "quiet others": np.repeat(others.mean(axis=0, keepdims=True), 3, axis=0),
               "loud others": others[:3] * 50.0}
    for name, rest in batches.items():
        for first in (True, False):
            together = np.concatenate([rows, rest] if first else [rest, rows]).astype(np.float32)
            y = session.run(["y"], {"x": together})[0]
            mine = y[:len(rows)] if first else y[len(rest):]
            assert np.array_equal(mine, alone), (
                f"{path.name}, {name} {'after' if first else 'before'} them: the rows differ from their "
                f"batch-of-one outputs by up to {float(np.abs(mine - alone).max())}")


def test_a_quantized_model_is_not_quantized_again_and_the_float_one_is_not_overwritten(int8):
    src, dst, _ = int8
    with pytest.raises(SystemExit, match="already quantized"):
        quantize.quantize(dst, dst.with_name("twice.onnx"))
    with pytest.raises(SystemExit, match="overwrite"):
        quantize.quantize(src, src)


def test_no_pair_of_products_can_saturate_int16_on_processors_without_vnni(int8):
    """Without VNNI, ONNX Runtime adds two uint8 x int8 products in 16 bits (`vpmaddubsw`): the
    weights of a fresh quantization and of the shipped model stay small enough that no pair
    overflows, so the model computes the same on every x86 processor."""
    import onnx
    from onnx import numpy_helper

    _, dst, _ = int8
    for path in (dst, REPO / "models" / "motionnet-int8.onnx"):
        weights = [numpy_helper.to_array(i) for i in onnx.load(str(path)).graph.initializer
                   if i.data_type == onnx.TensorProto.INT8]
        assert len(weights) == 3, path
        largest = max(int(np.abs(w.astype(np.int32)).max()) for w in weights)
        assert 2 * 255 * largest <= 32767, f"{path.name}: weights up to {largest} can saturate"
