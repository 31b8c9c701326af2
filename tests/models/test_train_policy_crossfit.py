"""Cross-fitting folds of the PPO training cache (models.policy_cache.cross_fit_folds)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from models.policy_cache import CacheSpec, build_cross_fit_cache, cross_fit_folds


def _ck(tmp_path: Path, name: str, bench: str) -> str:
    p = tmp_path / f"{name}.pt"
    torch.save({"args": {"train_benchmark": bench}}, p)
    return str(p)


def test_folds_name_the_held_out_drone(tmp_path: Path) -> None:
    cks = [_ck(tmp_path, d, f"rooftop-train-no-{d}") for d in ("mavic2", "mavic3")]
    cks.append(_ck(tmp_path, "p4", "rooftop-train-lodo"))  # the same sessions as -no-phantom4
    assert cross_fit_folds(",".join(cks)) == {"mavic2": cks[0], "mavic3": cks[1],
                                             "phantom4": cks[2]}


@pytest.mark.parametrize("bench", ["rooftop-train", "rooftop-train-aug",
                                   "rooftop-train-only-mavic2"])
def test_folds_refuse_a_localizer_that_heard_every_drone_or_other_data(tmp_path: Path,
                                                                       bench: str) -> None:
    with pytest.raises(ValueError, match="not rooftop-train without exactly one drone"):
        cross_fit_folds(_ck(tmp_path, "x", bench))


def test_folds_refuse_duplicates_and_missing_files(tmp_path: Path) -> None:
    a = _ck(tmp_path, "a", "rooftop-train-no-mavic2")
    b = _ck(tmp_path, "b", "rooftop-train-no-mavic2")
    with pytest.raises(ValueError, match="two cross-fit checkpoints hold out mavic2"):
        cross_fit_folds(f"{a},{b}")
    with pytest.raises(ValueError, match="does not exist"):
        cross_fit_folds(str(tmp_path / "nope.pt"))


def test_cross_fit_cache_needs_a_fold_for_every_drone(tmp_path: Path) -> None:
    a = _ck(tmp_path, "a", "rooftop-train-no-mavic2")
    spec = CacheSpec(cross_fit=a, data_dir=str(tmp_path / "data"))
    with pytest.raises(ValueError,
                       match=r"no cross-fit checkpoint holds out \['mavic3', 'phantom4'\]"):
        build_cross_fit_cache(spec, progress=False)
    with pytest.raises(ValueError, match="full training benchmarks"):
        build_cross_fit_cache(dataclasses.replace(spec, benchmark="rooftop-val"), progress=False)


def test_cross_fit_calibration_switch_names_its_cache() -> None:
    import argparse

    from models.cli_train import add_policy_arguments, policy_args_from_namespace

    parser = argparse.ArgumentParser()
    add_policy_arguments(parser)
    on = policy_args_from_namespace(parser.parse_args(["--cross-fit", "a.pt,b.pt,c.pt"]))
    off = policy_args_from_namespace(parser.parse_args(["--cross-fit", "a.pt,b.pt,c.pt",
                                                 "--cross-fit-no-calibration"]))
    assert on.cross_fit_calibration and not off.cross_fit_calibration
    assert on.cache_path().name == "cache_rooftop-train_onnx_crossfit.npz"
    assert off.cache_path().name == "cache_rooftop-train_onnx_crossfit_nocal.npz"
