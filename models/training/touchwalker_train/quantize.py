"""An int8 copy of an exported MotionNet for serving many sessions on a CPU.

Every matrix product with a constant weight of at least `MIN_WEIGHTS` values (the experts'
three layers: 94 % of the multiply-adds) becomes ONNX Runtime's `MatMulIntegerToFloat`: int8
weights with one scale per output column, uint8 activations. The weights use seven bits
(`WEIGHT_LEVELS`): on x86 processors without VNNI, ONNX Runtime multiplies uint8 by int8 with
`vpmaddubsw`, which adds each pair of products in 16 bits and saturates at 32,767; with weights
up to 127 and activations around their zero point of 128 the pairs overflow, and the same model
walked differently on an AVX2 machine than on an AVX-512 VNNI one. With weights up to 63 no pair
can overflow (2 x 255 x 63 = 32,130), so every x86 processor computes the same products.
Activations are quantized per row, so a row's result does not depend on the other rows of its
batch: each row is first scaled to max |a| = 1 and the product scaled back, and the unit row is
quantized with one fixed scale and zero point written into the graph (`ACTIVATION_LEVELS`,
`QuantizeLinear`). (ONNX Runtime's `DynamicQuantizeMatMul` takes its range from the whole batch
instead, so a session's poses would change with whoever else is in the tick's batch.) The
integer products are exact: a row computes the same bits alone as in any batch (a test checks
it). The sidecar is copied with a `quantization` record; the quantized model must still pass
`touchwalker-server eval` (docs/evaluation.md has its figures).

Two rewrites then make the graph cheaper to run without changing what it computes (outputs
within 1e-5 of the plain int8 graph): each mixture layer blends its experts with one batched
product, the row's scale folded into the gates and the experts' biases into one product of the
gates (`_blend_experts`); and the shape arithmetic the export wrote out (each GRU step slicing its
gates by sizes computed from the batch's shape) becomes constants (`fold_shape_arithmetic`),
halving the graph's nodes.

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
# The largest quantized weight: two uint8 x int8 products stay inside int16 (module doc).
WEIGHT_LEVELS = 63
# A unit row (max |a| = 1) is quantized as round(a x 127) + 128: uint8 1..255, whatever the batch.
ACTIVATION_LEVELS = 127
ACTIVATION_ZERO_POINT = 128
METHOD = ("int8 weights (7 bits, |q| <= 63: no int16 saturation without VNNI) per output column, "
          "uint8 activations per row (rows scaled to max |a| = 1, then one fixed scale 1/127 and zero point 128: "
          "no row depends on the others in its batch), "
          "ONNX Runtime QuantizeLinear + MatMulIntegerToFloat; experts blended by one batched product, "
          "shape arithmetic folded")


def quantize_graph(model: onnx.ModelProto) -> int:
    """Rewrites `model` in place; the number of matrix products replaced. A product that feeds a
    mixture layer (`_mixture_after`) is quantized and blended in one go (`_blend_experts`)."""
    weights = {i.name: i for i in model.graph.initializer}
    consumers = _consumers(model.graph)
    producers = {o: n for n in model.graph.node for o in n.output}
    nodes, replaced, fused, blends = [], 0, set(), {}
    for node in model.graph.node:
        if id(node) in fused:
            nodes += blends.pop(id(node), [])  # where the export's blend ended: its gate exists
            continue
        weight = weights.get(node.input[1]) if node.op_type == "MatMul" else None
        if weight is None or int(np.prod(weight.dims)) < MIN_WEIGHTS:
            nodes.append(node)
            continue
        w = numpy_helper.to_array(weight).astype(np.float32)
        scale = np.abs(w).max(axis=0) / WEIGHT_LEVELS
        scale[scale == 0] = 1.0
        q = np.clip(np.round(w / scale), -WEIGHT_LEVELS, WEIGHT_LEVELS).astype(np.int8)
        model.graph.initializer.remove(weight)
        name, a, p = weight.name, node.input[0], node.name or f"matmul{replaced}"
        model.graph.initializer.extend([numpy_helper.from_array(q, f"{name}_int8"),
                                        numpy_helper.from_array(scale.astype(np.float32), f"{name}_scale")])
        nodes += [
            helper.make_node("Abs", [a], [f"{p}_abs"]),
            helper.make_node("ReduceMax", [f"{p}_abs"], [f"{p}_rowmax"], axes=[1], keepdims=1),
            helper.make_node("Max", [f"{p}_rowmax", "quantize_eps"], [f"{p}_rowscale"]),
            helper.make_node("Div", [a, f"{p}_rowscale"], [f"{p}_unit"]),
            helper.make_node("QuantizeLinear", [f"{p}_unit", "unit_scale", "unit_zero_point"], [f"{p}_unit_q"]),
            helper.make_node("MatMulIntegerToFloat",
                             [f"{p}_unit_q", f"{name}_int8", "unit_scale", f"{name}_scale", "unit_zero_point"],
                             [f"{p}_unit_y"], domain="com.microsoft"),
        ]
        mixture = _mixture_after(node, consumers, producers, weights)
        if mixture is None:
            nodes.append(helper.make_node("Mul", [f"{p}_unit_y", f"{p}_rowscale"], list(node.output)))
        else:
            blends[id(mixture.nodes[-1])] = _blend_experts(p, mixture, model.graph.initializer)
            fused.update(id(n) for n in mixture.nodes)
        replaced += 1
    if replaced:
        model.graph.initializer.extend([
            numpy_helper.from_array(np.array(1e-12, np.float32), "quantize_eps"),
            numpy_helper.from_array(np.array(1.0 / ACTIVATION_LEVELS, np.float32), "unit_scale"),
            numpy_helper.from_array(np.array(ACTIVATION_ZERO_POINT, np.uint8), "unit_zero_point"),
        ])
        del model.graph.node[:]
        model.graph.node.extend(nodes)
        _drop_unused(model.graph)
        if not any(o.domain == "com.microsoft" for o in model.opset_import):
            model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    return replaced


def _consumers(graph: onnx.GraphProto) -> dict[str, list[onnx.NodeProto]]:
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    return consumers


class _Mixture:
    """A mixture layer as the export writes it after the experts' product `y`:
    `ReduceSum(Unsqueeze(gate, -1) * (Reshape(y, [B, K, out]) + bias), axis 1)`."""

    def __init__(self, nodes: list[onnx.NodeProto], gate: str, bias: str, experts: int, outputs: int):
        self.nodes, self.gate, self.bias, self.experts, self.outputs = nodes, gate, bias, experts, outputs

    @property
    def output(self) -> str:
        return self.nodes[-1].output[0]


def _mixture_after(matmul: onnx.NodeProto, consumers: dict, producers: dict, weights: dict) -> _Mixture | None:
    def only(name: str, op_type: str):
        found = consumers.get(name, [])
        return found[0] if len(found) == 1 and found[0].op_type == op_type else None

    reshape = only(matmul.output[0], "Reshape")
    add = reshape and only(reshape.output[0], "Add")
    mul = add and only(add.output[0], "Mul")
    total = mul and only(mul.output[0], "ReduceSum")
    bias = add and weights.get(add.input[1])
    if not (total and bias is not None and len(bias.dims) == 2):
        return None
    unsqueeze = producers.get(mul.input[0])
    if unsqueeze is None or unsqueeze.op_type != "Unsqueeze":
        return None
    experts, outputs = (int(d) for d in bias.dims)
    return _Mixture([reshape, add, mul, total], unsqueeze.input[0], bias.name, experts, outputs)


def _blend_experts(p: str, mixture: _Mixture, initializer) -> list[onnx.NodeProto]:
    """The layer from the experts' int8 product `{p}_unit_y` ([B, K·out], each row still divided
    by its `{p}_rowscale`): `(gate · rowscale) @ y` per row as one batched product, plus
    `gate @ bias`. The same sums as the export's, in another order."""
    k, out = mixture.experts, mixture.outputs
    initializer.extend([numpy_helper.from_array(np.array([-1, k, out], np.int64), f"{p}_experts_shape"),
                        numpy_helper.from_array(np.array([-1, 1, k], np.int64), f"{p}_gate_shape"),
                        numpy_helper.from_array(np.array([-1, out], np.int64), f"{p}_out_shape")])
    return [
        helper.make_node("Reshape", [f"{p}_unit_y", f"{p}_experts_shape"], [f"{p}_experts"]),
        helper.make_node("Mul", [mixture.gate, f"{p}_rowscale"], [f"{p}_scaled_gate"]),
        helper.make_node("Reshape", [f"{p}_scaled_gate", f"{p}_gate_shape"], [f"{p}_gate_row"]),
        helper.make_node("MatMul", [f"{p}_gate_row", f"{p}_experts"], [f"{p}_blend_row"]),
        helper.make_node("Reshape", [f"{p}_blend_row", f"{p}_out_shape"], [f"{p}_blend"]),
        helper.make_node("Gemm", [mixture.gate, mixture.bias, f"{p}_blend"], [mixture.output]),
    ]


def _drop_unused(graph: onnx.GraphProto) -> None:
    """Removes the nodes and initializers no graph output depends on."""
    needed, kept = {o.name for o in graph.output}, []
    for node in reversed(graph.node):
        if any(o in needed for o in node.output):
            kept.append(node)
            needed.update(node.input)
    del graph.node[:]
    graph.node.extend(reversed(kept))
    for tensor in [t for t in graph.initializer if t.name not in needed]:
        graph.initializer.remove(tensor)


def fold_shape_arithmetic(model: onnx.ModelProto) -> int:
    """Replaces every value computed from tensor shapes alone that is the same at any batch size
    (the GRU steps' slice bounds, computed from `Shape` at run time) with a constant; returns how
    many nodes that removed. The values are read off onnxruntime at two batch sizes."""
    import onnxruntime

    graph = model.graph
    constant = {t.name for t in graph.initializer}
    from_shapes: set[str] = set()
    for node in graph.node:
        if node.op_type == "Constant":
            constant.update(node.output)
        elif node.op_type == "Shape" or (any(i in from_shapes for i in node.input)
                                         and all(i in from_shapes or i in constant or not i for i in node.input)):
            from_shapes.update(node.output)
    types = {v.name: v.type.tensor_type.elem_type for v in onnx.shape_inference.infer_shapes(model).graph.value_info}
    names = sorted(n for n in from_shapes if n in types)
    if not names:
        return 0
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    probe.graph.output.extend(helper.make_tensor_value_info(n, types[n], None) for n in names)
    options = onnxruntime.SessionOptions()
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = onnxruntime.InferenceSession(probe.SerializeToString(), options, providers=["CPUExecutionProvider"])
    rows = check_rows(model, 3)
    small, large = (dict(zip(names, session.run(names, {"x": rows[:b]}))) for b in (1, 3))
    fixed = {n for n in names if small[n].shape == large[n].shape and np.array_equal(small[n], large[n])}
    before, nodes = len(graph.node), []
    for node in graph.node:
        if node.op_type != "Constant" and all(o in fixed for o in node.output):
            graph.initializer.extend(numpy_helper.from_array(small[o], o) for o in node.output)
        else:
            nodes.append(node)
    del graph.node[:]
    graph.node.extend(nodes)
    _drop_unused(graph)
    return before - len(graph.node)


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
    fold_shape_arithmetic(model)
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
    nodes = [len(onnx.load(str(path)).graph.node) for path in (args.model, args.out)]
    print(f"wrote {args.out} ({record['matmuls']} products int8, {nodes[1]} nodes from {nodes[0]}; "
          f"vs float on {args.rows} rows: "
          f"max |dy| {record['max_abs_vs_float']:.4f}, mean {record['mean_abs_vs_float']:.5f})")
    print(f"next: touchwalker-server eval --model {args.out} --bvh DATA --record")


if __name__ == "__main__":
    main()
