"""`ducf export --onnx OUT.onnx --model MODEL.ducf`: a model file's policy as an ONNX graph.

The graph is the forward pass of `common.policy.NumpyPolicy`, built node by node with the `onnx`
package's helper API (no torch: the vehicle image has none) from the very constants NumpyPolicy
computes with (`common.policy.inference_constants`, the input scaling folded into the first layer):

    state [n, 24] → Gemm(W1/s, b1) → LayerNormalization → Relu → Gemm(W2, b2) → LayerNormalization → Relu
                  → Gemm(w3, b3) → Tanh → Mul(3) → acceleration [n, 1]

so any ONNX runtime drives a vehicle like DUCF's own interactor (a test holds onnxruntime's actions
within 1e-5 of NumpyPolicy's on 10,000 states). The state layout (`common.state_layout`: its name and
the name of each of the 24 input columns), model version and hidden width go into the graph's metadata. Opset 17 (the first with LayerNormalization) by default.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import numpy as np
import onnx
import typer
from onnx import TensorProto, helper, numpy_helper

from common.policy import LAYER_NORM_EPS, checked_arrays, inference_constants
from common.state_layout import ACTION_SCALE, FEATURE_SCALE, LAYOUTS, STATE_DIM, feature_names
from common.runtime import fail

log = logging.getLogger("ducf.export")
OPSET = 17  # LayerNormalization is an ONNX operator from opset 17 on
INPUT, OUTPUT = "state", "acceleration"


def policy_graph(arrays: dict[str, np.ndarray], opset: int = OPSET, metadata: dict[str, str] | None = None) -> onnx.ModelProto:
    """The ONNX model of the policy with weights `arrays` (names and shapes of common.policy.expected_shapes).

    A pure function: the same arrays give the same bytes. Input ``state`` float32 [n, 24] (n dynamic),
    output ``acceleration`` float32 [n, 1] in [−3, 3] m/s²."""
    if opset < OPSET:
        raise ValueError(f"opset {opset} has no LayerNormalization; use {OPSET} or later")
    c = inference_constants(arrays)
    hidden = c["b1"].size
    init = {
        "W1": c["w1"], "B1": c["b1"], "G1": c["g1"], "BE1": c["be1"],
        "W2": c["w2"], "B2": c["b2"], "G2": c["g2"], "BE2": c["be2"],
        "W3": c["w3"].reshape(hidden, 1), "B3": np.asarray([c["b3"]], dtype=np.float32),
        "ACTION_SCALE": np.asarray([ACTION_SCALE], dtype=np.float32),
    }
    nodes = [
        helper.make_node("Gemm", [INPUT, "W1", "B1"], ["h1"], name="fc1_with_input_scaling"),
        helper.make_node("LayerNormalization", ["h1", "G1", "BE1"], ["n1"], name="norm1", axis=-1, epsilon=LAYER_NORM_EPS),
        helper.make_node("Relu", ["n1"], ["r1"], name="relu1"),
        helper.make_node("Gemm", ["r1", "W2", "B2"], ["h2"], name="fc2"),
        helper.make_node("LayerNormalization", ["h2", "G2", "BE2"], ["n2"], name="norm2", axis=-1, epsilon=LAYER_NORM_EPS),
        helper.make_node("Relu", ["n2"], ["r2"], name="relu2"),
        helper.make_node("Gemm", ["r2", "W3", "B3"], ["logit"], name="out"),
        helper.make_node("Tanh", ["logit"], ["t"], name="tanh"),
        helper.make_node("Mul", ["t", "ACTION_SCALE"], [OUTPUT], name="scale_to_acceleration"),
    ]
    graph = helper.make_graph(
        nodes, "ducf_policy",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["n", STATE_DIM])],
        [helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, ["n", 1])],
        initializer=[numpy_helper.from_array(np.ascontiguousarray(v, dtype=np.float32), name) for name, v in init.items()],
    )
    model = helper.make_model(graph, producer_name="ducf", opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = min(model.ir_version, 9)  # readable by onnxruntime releases from 1.16 on
    meta = {"hidden": str(hidden), "feature_scale": " ".join(f"{v:g}" for v in FEATURE_SCALE),
            "input_scaling": "folded into fc1 (W1 / feature_scale)", **(metadata or {})}
    if meta.get("state_features") in LAYOUTS:  # what each input column is, for any runtime's user
        meta["state_feature_names"] = " ".join(feature_names(meta["state_features"]))
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    return model


def model_file_arrays(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(arrays, metadata) of a model file; the hidden width is read from its fc1.bias. ValueError if unusable."""
    from common.model_file import global_version_of, read_model_message

    try:
        msg = read_model_message(path)
        bias = msg.weights.tensors.get("fc1.bias")
        if bias is None or len(bias.shape) != 1:
            raise ValueError("it has no fc1.bias vector")
        arrays = checked_arrays(msg.weights, bias.shape[0])
    except (OSError, ValueError) as exc:
        raise ValueError(f"--model {path}: {exc}") from None
    meta = {"state_features": msg.state_features, "global_version": str(global_version_of(msg)), "source": Path(path).name}
    return arrays, meta


def export_onnx(model: Path, out: Path, opset: int = OPSET) -> Path:
    """Write the ONNX graph of a model file's policy to `out` (its folder made if needed)."""
    arrays, meta = model_file_arrays(model)
    proto = policy_graph(arrays, opset, meta)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(proto, str(out))
    log.info("exported %s to %s (%d bytes)", model, out, out.stat().st_size)
    return out


def export(
    onnx_path: Annotated[Path, typer.Option("--onnx", help="the ONNX file to write (e.g. policy.onnx)")],
    model: Annotated[Path, typer.Option(help="a model file (e.g. runs/up/global_model.ducf)")],
    opset: Annotated[int, typer.Option(help=f"ONNX opset (≥ {OPSET}, which has LayerNormalization)")] = OPSET,
) -> None:
    """Write a model file's policy (input scaling included) as an ONNX graph: input `state` [n, 24], output `acceleration` [n, 1]."""
    try:
        out = export_onnx(model, onnx_path, opset)
    except ValueError as exc:
        fail(str(exc))
    typer.echo(f"{out}: {out.stat().st_size} bytes, opset {opset}, input {INPUT!r} [n, {STATE_DIM}], output {OUTPUT!r} [n, 1]")
