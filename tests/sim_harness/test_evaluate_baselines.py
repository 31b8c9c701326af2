"""The constant predictor's training truth equals what the simulator writes, without audio."""

from __future__ import annotations

import numpy as np
import pytest

from sim_harness.eval.baselines import config_truth, constant_prediction, mean_training_position
from sim_harness.world.benchmarks import get_benchmark
from sim_harness.world.simulate import SimConfig, simulate_session


@pytest.mark.parametrize("cfg", [
    SimConfig(scene="anechoic", drone="avata", trajectory="mmaud:Avata", start_s=12.0,
              duration_s=2.0, seed=3, absent=((0.5, 0.9),)),
    SimConfig(scene="carpark", drone="m300", trajectory="mmaud:M300", start_s=5.0,
              duration_s=1.5, seed=4, range_scale=3.5),
    SimConfig(scene="anechoic", drone="mavic2", trajectory="synthetic:pass", duration_s=1.5,
              seed=7),
])
def test_config_truth_equals_simulated_truth(cfg: SimConfig) -> None:
    sim = simulate_session(cfg).truth
    mine = config_truth(cfg)
    assert sim is not None
    np.testing.assert_array_equal(mine.t, sim.t)
    np.testing.assert_allclose(mine.pos, sim.pos, atol=1e-9)
    np.testing.assert_array_equal(mine.present, sim.present)


def test_mean_training_position_is_the_mean_of_present_training_rows() -> None:
    p = mean_training_position()
    assert p.shape == (3,)
    rows = np.concatenate([config_truth(c).pos for c in get_benchmark("rooftop-train")])
    np.testing.assert_allclose(p, rows.mean(axis=0))  # no absent rows in rooftop-train
    assert np.all(p >= rows.min(axis=0)) and np.all(p <= rows.max(axis=0))
    assert not np.allclose(p, mean_training_position("rooftop-test"))


def test_constant_prediction_shape_and_bad_input() -> None:
    out = constant_prediction(np.arange(5) / 10, np.array([1.0, 2.0, 3.0]))
    assert out.shape == (5, 3) and np.all(out == [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="3 finite"):
        constant_prediction(np.arange(5), np.array([1.0, np.nan, 3.0]))
    with pytest.raises(ValueError, match="no drone"):
        config_truth(SimConfig(trajectory="none", duration_s=1.0))
