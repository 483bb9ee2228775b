"""The policy as an ONNX model (`lqrl export --format onnx`), for onnxruntime and the other
ONNX engines an embedded target runs.

One input `x` [N, 3] (z, v_r, v_e) and one output `u` [N] (m/s^2), float64 throughout, the
graph the form of `lqrl.export.form` written in standard operators (opset 17: Div, Tanh,
MatMul, Add, Cos, Mul, Clip, Squeeze), IR version 8 so that onnxruntime 1.17 and newer load
it. Needs the `onnx` package (the `export` extra).
"""

from __future__ import annotations

import numpy as np

from lqrl.errors import InputError
from lqrl.export.form import MLPForm, PolicyForm, QuantumForm

__all__ = ["OPSET", "to_onnx"]

OPSET = 17
IR_VERSION = 8


def to_onnx(form: PolicyForm, source: str = "") -> bytes:
    """The serialised ONNX model of a policy form (module docstring); `source` goes into its
    doc string."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise InputError(
            "export --format onnx needs the onnx package: pip install 'lqrl[export]'"
        ) from None
    constants: list = []
    nodes: list = []

    def const(name: str, value: object) -> str:
        constants.append(numpy_helper.from_array(np.asarray(value, dtype=np.float64), name))
        return name

    def op(kind: str, inputs: list[str], output: str) -> str:
        nodes.append(helper.make_node(kind, inputs, [output]))
        return output

    h = op("Div", ["x", const("input_scale", form.input_scale)], "normalised")
    if isinstance(form, QuantumForm):
        t = op("Tanh", [h], "t")
        angles = op("MatMul", [t, const("frequencies", form.frequencies)], "angles")
        waves = op("Cos", [op("Add", [angles, const("phases", form.phases)], "shifted")], "waves")
        amplitudes = np.asarray(form.amplitudes)[:, None]
        q = op("MatMul", [waves, const("amplitudes", amplitudes)], "q")
        pre = op("Add", [op("Mul", [q, const("s", form.s)], "sq"), const("b", form.b)], "pre")
    else:
        assert isinstance(form, MLPForm)
        for k, (w, c) in enumerate(zip(form.weights, form.biases, strict=True)):
            product = op("MatMul", [h, const(f"w{k}", np.asarray(w).T)], f"product{k}")
            h = op("Add", [product, const(f"c{k}", c)], f"affine{k}")
            if k < len(form.weights) - 1:
                h = op("Tanh", [h], f"hidden{k}")
        pre = h
    head = form.head
    half_span = 0.5 * (head.u_max - head.u_min)
    squashed = op("Tanh", [pre], "squashed")
    reach = op("Mul", [squashed, const("reach", (1.0 + head.overshoot) * half_span)], "reach_t")
    raw = op("Add", [reach, const("offset", head.u_min + half_span)], "raw")
    limits = [const("u_min", head.u_min), const("u_max", head.u_max)]
    clipped = op("Clip", [raw, *limits], "clipped")
    op("Squeeze", [clipped, "axis"], "u")
    constants.append(numpy_helper.from_array(np.asarray([1], dtype=np.int64), "axis"))
    graph = helper.make_graph(
        nodes,
        f"lqrl_{form.kind}_policy",
        [helper.make_tensor_value_info("x", TensorProto.DOUBLE, [None, 3])],
        [helper.make_tensor_value_info("u", TensorProto.DOUBLE, [None])],
        initializer=constants,
        doc_string="u [m/s^2] of x = (z [m], v_r [m/s], v_e [m/s]); the safety shield is not "
        "part of this model" + (f"; exported from {source}" if source else ""),
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        ir_version=IR_VERSION,
        producer_name="lqrl",
    )
    onnx.checker.check_model(model)
    return model.SerializeToString()
