"""The localizer registry: every localizer name, `LocalizerSpec` and `make_localizer`.

The names are described in gcs_plugin.acoustic.localizer's docstring; this module is the one
place that lists them (`LOCALIZER_NAMES`), the one place that turns a choice from the command
line or from site.toml into a `LocalizerSpec` (`LocalizerSpec.parse`), and the registry
(`LOCALIZER_BUILDERS`, name -> builder) that `make_localizer(spec, geometry)` builds from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.localizer import ClassicalCalibration, ClassicalLocalizer, Localizer
from gcs_plugin.acoustic.reflection_ranging import ReflectorSite
from gcs_plugin.artifacts import CLASSICAL_JSON, LOCALIZER_ONNX

REFLECTION_LOCALIZER = "classical+refl"
"""The classical localizer with range from the ground reflection (needs a ReflectorSite)."""
LOCALIZER_NAMES = ("classical", REFLECTION_LOCALIZER, "onnx")
"""Every localizer name, in the order help texts list them (module docstring)."""
CLASSICAL_NAMES = ("classical", REFLECTION_LOCALIZER)
"""The names that build a ClassicalLocalizer (they read a classical calibration JSON)."""


@dataclass(frozen=True)
class LocalizerSpec:
    """Which localizer a loop runs, with the files and the site knowledge it needs.

    Attributes:
        kind: one of LOCALIZER_NAMES.
        model_path: the file the kind reads: the classical calibration JSON for `classical`
            and `classical+refl` (None: models/artifacts/classical.json, or the uncalibrated
            default level when that file is missing), the ONNX graph for `onnx` (None:
            models/artifacts/localizer.onnx).
        reflector: the reflecting plane and speed of sound; required by `classical+refl`,
            None for the others (they never use the reflection).

    Raises:
        ValueError: an unknown kind, `classical+refl` without a reflector, a reflector with
            another kind.
    """

    kind: str = "classical"
    model_path: Path | None = None
    reflector: ReflectorSite | None = None

    def __post_init__(self) -> None:
        if self.kind not in LOCALIZER_NAMES:
            raise ValueError(f"unknown localizer {self.kind!r} (choose from "
                             f"{', '.join(LOCALIZER_NAMES)})")
        if self.kind == REFLECTION_LOCALIZER and self.reflector is None:
            raise ValueError(f"{REFLECTION_LOCALIZER} needs a reflecting plane and an air "
                             "temperature (reflector_z_m + air_temp_c of the array in site.toml, "
                             "the session's meta.toml, or --reflector-z/--air-temp); "
                             "use classical without one")
        if self.kind != REFLECTION_LOCALIZER and self.reflector is not None:
            raise ValueError(f"the {self.kind} localizer does not use the ground reflection: "
                             f"name {REFLECTION_LOCALIZER} for range from it (reflection "
                             "ranging runs with the classical localizer only)")
        if self.model_path is not None:
            object.__setattr__(self, "model_path", Path(self.model_path))

    @staticmethod
    def check_choice(kind: str, reflector: ReflectorSite | None = None) -> None:
        """What parse checks before it needs the site's plane: ValueError for an unknown
        kind, or for an explicit reflector with a kind that never uses it."""
        if kind not in LOCALIZER_NAMES:
            raise ValueError(f"unknown localizer {kind!r} (choose from "
                             f"{', '.join(LOCALIZER_NAMES)})")
        if reflector is not None and kind != REFLECTION_LOCALIZER:
            raise ValueError(f"a reflecting plane (--reflector-z/--air-temp) is for "
                             f"{REFLECTION_LOCALIZER} only; {kind!r} never uses the "
                             "reflection")

    @classmethod
    def parse(cls, kind: str, model_path: str | Path | None = None, *,
              reflector: ReflectorSite | None = None,
              site_reflector: ReflectorSite | None = None) -> LocalizerSpec:
        """The one reading of a localizer choice (`--localizer`/`--model`/`--calibration`/
        `--reflector-z --air-temp` of a command, `[models] localizer`/`localizer_path` of
        site.toml).

        Args:
            kind: the localizer name.
            model_path: the file for that kind (LocalizerSpec.model_path), or None.
            reflector: a reflecting plane named explicitly for this run (a command's
                --reflector-z/--air-temp): only `classical+refl` takes one.
            site_reflector: the plane the site records (the array's reflector_z_m +
                air_temp_c in site.toml, a session's meta.toml): used by `classical+refl`
                when `reflector` is None, ignored by the other kinds.

        Raises:
            ValueError: as LocalizerSpec, naming the choice.
        """
        cls.check_choice(kind, reflector)
        chosen = (reflector or site_reflector) if kind == REFLECTION_LOCALIZER else None
        return cls(kind=kind, model_path=None if model_path is None else Path(model_path),
                   reflector=chosen)


def _classical(spec: LocalizerSpec, geometry: ArrayGeometry, **options: Any) -> Localizer:
    if spec.model_path is not None:
        cal: ClassicalCalibration | None = ClassicalCalibration.from_json(spec.model_path)
    elif CLASSICAL_JSON.is_file():
        cal = ClassicalCalibration.from_json(CLASSICAL_JSON)
    else:
        cal = None
    return ClassicalLocalizer(geometry, calibration=cal, reflector=spec.reflector, **options)


def _onnx(spec: LocalizerSpec, geometry: ArrayGeometry, **options: Any) -> Localizer:
    # function-local (start-up time): the onnx module pulls in the session set-up; runs with a
    # classical localizer never load it
    from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer

    return OnnxLocalizer(spec.model_path or LOCALIZER_ONNX, geometry, **options)


LOCALIZER_BUILDERS: dict[str, Callable[..., Localizer]] = {
    "classical": _classical,
    REFLECTION_LOCALIZER: _classical,
    "onnx": _onnx,
}
"""name -> builder `(spec, geometry, **options) -> Localizer`, one per LOCALIZER_NAMES."""


def make_localizer(spec: LocalizerSpec | str, geometry: ArrayGeometry,
                   **options: Any) -> Localizer:
    """Build the localizer a spec names.

    Args:
        spec: a LocalizerSpec (a bare name is LocalizerSpec(name): default files, no
            reflector).
        geometry: the array.
        options: constructor options of the kind: classical and classical+refl
            `full_scale_pa`, `c`, `r_min`, `r_max`, ... (ClassicalLocalizer); onnx
            `intra_op_threads` (OnnxLocalizer).

    Raises:
        ValueError: as LocalizerSpec (an unknown name, a reflector missing or not wanted),
            or a constructor's. FileNotFoundError: a named file is missing.
    """
    if isinstance(spec, str):
        spec = LocalizerSpec(spec)
    return LOCALIZER_BUILDERS[spec.kind](spec, geometry, **options)
