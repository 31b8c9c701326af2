"""The localizer registry: every localizer name and `make_localizer(name, geometry, ...)`.

The names are described in gcs_plugin.acoustic.localizer's docstring; this module is the one
place that lists them (`LOCALIZER_NAMES`) and builds a localizer from one.
"""

from __future__ import annotations

from typing import Any

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.localizer import ClassicalCalibration, ClassicalLocalizer, Localizer
from gcs_plugin.artifacts import CLASSICAL_JSON, LOCALIZER_ONNX

DEFAULT_CALIBRATION_PATH = CLASSICAL_JSON
"""Transitional alias of gcs_plugin.artifacts.CLASSICAL_JSON while models/ moves to it."""
REFLECTION_LOCALIZER = "classical+refl"
"""The classical localizer with range from the ground reflection (needs a ReflectorSite)."""
LOCALIZER_NAMES = ("classical", REFLECTION_LOCALIZER, "onnx")
"""Every localizer name, in the order help texts list them (module docstring)."""
CLASSICAL_NAMES = ("classical", REFLECTION_LOCALIZER)
"""The names that build a ClassicalLocalizer (they read a classical calibration JSON)."""


def make_localizer(name: str, geometry: ArrayGeometry, **kwargs: Any) -> Localizer:
    """Build a localizer by name.

    Args:
        name: one of LOCALIZER_NAMES.
        geometry: the array.
        kwargs: classical and classical+refl: `calibration_path` (default
            models/artifacts/classical.json, uncalibrated default level if that file is
            missing), `full_scale_pa`, `c`, `r_min`, `r_max`; classical+refl also
            `reflector` (a `ReflectorSite`, required: range from the ground reflection);
            onnx: `model_path` (default models/artifacts/localizer.onnx).

    Raises:
        ValueError: unknown name; classical+refl without a reflector; a reflector for
            classical or onnx (`classical` never uses the reflection, the onnx model
            cannot). FileNotFoundError: a named file is missing.
    """
    reflector = kwargs.pop("reflector", None)
    if name not in LOCALIZER_NAMES:
        raise ValueError(f"unknown localizer {name!r} (choose from "
                         f"{', '.join(LOCALIZER_NAMES)})")
    if name == REFLECTION_LOCALIZER and reflector is None:
        raise ValueError(f"{REFLECTION_LOCALIZER} needs a reflecting plane and an air "
                         "temperature (reflector_z_m + air_temp_c of the array in site.toml, "
                         "the session's meta.toml, or --reflector-z/--air-temp); "
                         "use classical without one")
    if name != REFLECTION_LOCALIZER and reflector is not None:
        raise ValueError(f"the {name} localizer does not use the ground reflection: name "
                         f"{REFLECTION_LOCALIZER} for range from it (reflection ranging runs "
                         "with the classical localizer only)")
    if name in CLASSICAL_NAMES:
        cal_path = kwargs.pop("calibration_path", None)
        kwargs.pop("model_path", None)
        if cal_path is not None:
            cal: ClassicalCalibration | None = ClassicalCalibration.from_json(cal_path)
        elif CLASSICAL_JSON.is_file():
            cal = ClassicalCalibration.from_json(CLASSICAL_JSON)
        else:
            cal = None
        return ClassicalLocalizer(geometry, calibration=cal, reflector=reflector, **kwargs)
    # function-local: onnxruntime loads only when an onnx localizer is asked for (start-up time)
    from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer

    model_path = kwargs.get("model_path") or LOCALIZER_ONNX
    return OnnxLocalizer(model_path, geometry)  # type: ignore[no-any-return]
