"""An int8 copy of an exported MotionNet for serving many sessions on a CPU.

Every matrix product with a constant weight of at least `MIN_WEIGHTS` values (the experts'
three layers: 94 % of the multiply-adds) becomes ONNX Runtime's `DynamicQuantizeMatMul`: int8
weights with one scale per output column, uint8 activations. Activations are quantized per row:
each row is first scaled to max |a| = 1 and the product scaled back, so a session's precision
does not depend on what else is in the batch (with one range for the whole batch, one session's
large input would coarsen every other's). The sidecar is copied with a `quantization` record;
the quantized model must still pass `touchwalker-server eval` (docs/performance.md has its
figures).

    python -m touchwalker_train.quantize ../motionnet.onnx ../motionnet-int8.onnx
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

from . import contract

# Weights smaller than this stay float (the GRUs' small products gain nothing from int8).
MIN_WEIGHTS = 64 * 1024
METHOD = ("int8 weights per output column, uint8 activations per row (rows scaled to max |a| = 1), "
          "ONNX Runtime DynamicQuantizeMatMul")


def quantize_graph(model: onnx.ModelProto) -> int:
    """Rewrites `model` in place; the number of matrix products replaced."""
    weights = {i.name: i for i in model.graph.initializer}
    nodes, replaced = [], 0
    for node in model.graph.node:
        weight = weights.get(node.input[1]) if node.op_type == "MatMul" else None
        if weight is None or int(np.prod(weight.dims)) < MIN_WEIGHTS:
            nodes.append(node)
            continue
        w = numpy_helper.to_array(weight).astype(np.float32)
        scale = np.abs(w).max(axis=0) / 127.0
        scale[scale == 0] = 1.0
        q = np.clip(np.round(w / scale), -127, 127).astype(np.int8)
        model.graph.initializer.remove(weight)
        name, a, p = weight.name, node.input[0], node.name or f"matmul{replaced}"
        model.graph.initializer.extend([numpy_helper.from_array(q, f"{name}_int8"),
                                        numpy_helper.from_array(scale.astype(np.float32), f"{name}_scale")])
        nodes += [
            helper.make_node("Abs", [a], [f"{p}_abs"]),
            helper.make_node("ReduceMax", [f"{p}_abs"], [f"{p}_rowmax"], axes=[1], keepdims=1),
            helper.make_node("Max", [f"{p}_rowmax", "quantize_eps"], [f"{p}_rowscale"]),
            helper.make_node("Div", [a, f"{p}_rowscale"], [f"{p}_unit"]),
            helper.make_node("DynamicQuantizeMatMul", [f"{p}_unit", f"{name}_int8", f"{name}_scale"],
                             [f"{p}_unit_y"], domain="com.microsoft"),
            helper.make_node("Mul", [f"{p}_unit_y", f"{p}_rowscale"], list(node.output)),
        ]
        replaced += 1
    if replaced:
        model.graph.initializer.append(numpy_helper.from_array(np.array(1e-12, np.float32), "quantize_eps"))
        del model.graph.node[:]
        model.graph.node.extend(nodes)
        if not any(o.domain == "com.microsoft" for o in model.opset_import):
            model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    return replaced


def check_rows(model: onnx.ModelProto, rows: int, seed: int = 0) -> np.ndarray:
    """Inputs drawn around the graph's own normalisation (`x_mean`, `x_std`)."""
    weights = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer if i.name in ("x_mean", "x_std")}
    if len(weights) != 2:
        raise SystemExit("quantize: the graph has no x_mean/x_std initializers; is it a MotionNet export?")
    noise = np.random.default_rng(seed).standard_normal((rows, weights["x_mean"].size)).astype(np.float32)
    return (weights["x_mean"] + weights["x_std"] * noise).astype(np.float32)


def compare(float_path: Path, quantized_path: Path, x: np.ndarray) -> tuple[float, float]:
    """Largest and mean absolute output difference between the two graphs on `x`."""
    import onnxruntime

    def run(path: Path) -> np.ndarray:
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return session.run(["y"], {"x": x})[0]

    difference = np.abs(run(float_path) - run(quantized_path))
    return float(difference.max()), float(difference.mean())


def quantize(src: Path, dst: Path, rows: int = 256) -> dict:
    """Writes the int8 graph to `dst` and its sidecar beside it; returns the quantization record."""
    if src.resolve() == dst.resolve():
        raise SystemExit("quantize: the output must not overwrite the float model")
    sidecar_path = src.with_suffix(".json")
    if not sidecar_path.is_file():
        raise SystemExit(f"quantize: no sidecar {sidecar_path} beside the model")
    sidecar = json.loads(sidecar_path.read_text())
    contract.check_format(sidecar, contract.SIDECAR_FORMAT, contract.SIDECAR_FORMAT_VERSION, str(sidecar_path))
    if sidecar.get("quantization"):
        raise SystemExit(f"quantize: {src} is already quantized")
    model = onnx.load(str(src))
    replaced = quantize_graph(model)
    if replaced == 0:
        raise SystemExit(f"quantize: {src} has no matrix product with {MIN_WEIGHTS} or more weights")
    onnx.checker.check_model(model)
    onnx.save(model, str(dst))
    largest, mean = compare(src, dst, check_rows(model, rows))
    record = {
        "method": METHOD,
        "from_onnx_sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
        "matmuls": replaced,
        "max_abs_vs_float": largest,
        "mean_abs_vs_float": mean,
    }
    sidecar["quantization"] = record
    # The float model's runtime figures do not carry over: `eval --record` measures this one.
    sidecar["metrics"].pop("autoregressive", None)
    sidecar["metrics"].pop("teacher_forced_runtime", None)
    contract.write_sidecar(dst.with_suffix(".json"), sidecar)
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", type=Path, help="the float ONNX model (its sidecar beside it)")
    parser.add_argument("out", type=Path, help="where the int8 model goes (its sidecar beside it)")
    parser.add_argument("--rows", type=int, default=256, help="random rows the two graphs are compared on")
    args = parser.parse_args()
    record = quantize(args.model, args.out, args.rows)
    print(f"wrote {args.out} ({record['matmuls']} products int8; vs float on {args.rows} rows: "
          f"max |dy| {record['max_abs_vs_float']:.4f}, mean {record['mean_abs_vs_float']:.5f})")
    print(f"next: touchwalker-server eval --model {args.out} --bvh DATA --record")


if __name__ == "__main__":
    main()
