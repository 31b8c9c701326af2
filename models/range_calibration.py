"""The learned localizer's range calibration, appended to its ONNX graph.

The formula and its fit are `gcs_plugin.acoustic.range_calibration` (log r' = w log r +
(1 - w) log r0, direction kept; w fitted on validation). Here it becomes graph
nodes (named `range_calibration/*`; the network's own output is renamed
`position_raw`), so the artifact keeps its ONNX contract (docs/models.md) and every
consumer (plugin, evaluation, the policy's training cache) sees the same
positions. `strip` undoes it, so a calibrated artifact can be re-fitted.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from gcs_plugin.acoustic.range_calibration import (
    R_FLOOR_M,
    WEIGHT_GRID,
    RangeCalibration,
    fit_weight,
    prior_range,
)

__all__ = ["OUTPUT", "PREFIX", "RAW_OUTPUT", "WEIGHT_GRID", "RangeCalibration", "append",
           "fit_weight", "is_calibrated", "prior_range", "strip"]

PREFIX = "range_calibration/"
RAW_OUTPUT = "position_raw"
OUTPUT = "position"


def is_calibrated(model: onnx.ModelProto) -> bool:
    """Whether the graph carries `range_calibration/*` nodes."""
    return any(n.name.startswith(PREFIX) for n in model.graph.node)


def strip(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of the graph without its range calibration (unchanged copy if it has none)."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    if not is_calibrated(out):
        return out
    g = out.graph
    keep = [n for n in g.node if not n.name.startswith(PREFIX)]
    inits = [i for i in g.initializer if not i.name.startswith(PREFIX)]
    del g.node[:]
    g.node.extend(keep)
    del g.initializer[:]
    g.initializer.extend(inits)
    vinfo = [v for v in g.value_info if v.name != RAW_OUTPUT]
    del g.value_info[:]
    g.value_info.extend(vinfo)
    for n in g.node:
        for k, name in enumerate(n.output):
            if name == RAW_OUTPUT:
                n.output[k] = OUTPUT
    return out


def append(model: onnx.ModelProto, cal: RangeCalibration) -> onnx.ModelProto:
    """A copy of the (raw or calibrated) graph with `cal` as its range calibration.

    Raises ValueError if the graph has no single float output named `position`.
    """
    out = strip(model)
    g = out.graph
    if [o.name for o in g.output] != [OUTPUT]:
        raise ValueError(f"graph outputs {[o.name for o in g.output]}, expected [{OUTPUT!r}]")
    producers = [n for n in g.node if OUTPUT in n.output]
    if len(producers) != 1:
        raise ValueError(f"{len(producers)} nodes produce {OUTPUT!r}, expected 1")
    n0 = producers[0]
    n0.output[list(n0.output).index(OUTPUT)] = RAW_OUTPUT

    def const(name: str, value: np.ndarray) -> str:
        full = PREFIX + name
        g.initializer.append(numpy_helper.from_array(np.asarray(value, np.float32), full))
        return full

    axes = PREFIX + "axes"
    g.initializer.append(numpy_helper.from_array(np.array([1], np.int64), axes))
    one_minus_w = const("one_minus_w", np.array(1.0 - cal.weight))
    log_r0 = const("log_r0", np.array(np.log(cal.prior_range_m)))
    floor = const("r2_floor", np.array(R_FLOOR_M ** 2))

    def node(op: str, inputs: list[str], name: str, **attrs: Any) -> str:
        full = PREFIX + name
        g.node.append(helper.make_node(op, inputs, [full], name=full, **attrs))
        return full

    r2 = node("ReduceSumSquare", [RAW_OUTPUT, axes], "r2", keepdims=1)  # (1, 1)
    log_r = node("Mul", [node("Log", [node("Max", [r2, floor], "r2_floored")], "log_r2"),
                         const("half", np.array(0.5))], "log_r")
    scale = node("Exp", [node("Mul", [node("Sub", [log_r0, log_r], "log_ratio"), one_minus_w],
                              "log_scale")], "scale")
    g.node.append(helper.make_node("Mul", [RAW_OUTPUT, scale], [OUTPUT],
                                   name=PREFIX + "position"))
    g.value_info.append(helper.make_tensor_value_info(RAW_OUTPUT, TensorProto.FLOAT, [1, 3]))
    onnx.checker.check_model(out)
    return out
