"""sim_harness.eval.window_tradeoff: bearing errors, flight kinds, Q bins, the per-step table
of a real simulated site session and its figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_harness.eval.window_tradeoff import (
    FAST_MIN_SPEED,
    FLIGHT_KINDS,
    HOVER_MAX_SPEED,
    MANOEUVRE_MIN_ACCEL,
    StepErrors,
    array_step_errors,
    bearing_errors,
    flight_kind,
    fused_by_kind,
    kinds_of_track,
    main,
    plot_tradeoff,
    q_bins,
    tradeoff_table,
)
from sim_harness.world.layouts import get_layout
from sim_harness.world.simulate import SimConfig
from sim_harness.world.site_sim import write_simulated_site

SHORT = SimConfig(scene="rooftop", drone="avata", trajectory="mmaud:Avata", start_s=60.0,
                  duration_s=5.0, seed=7)


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_simulated_site(SHORT, get_layout("triangle-3"),
                                tmp_path_factory.mktemp("site") / "tri3")


def test_bearing_error_is_the_angle_and_its_arc_at_the_true_range() -> None:
    truth = np.array([[10.0, 0.0, 0.0], [0.0, 20.0, 0.0], [3.0, 4.0, 0.0]])
    # 5 deg off in azimuth at any estimated range; exactly on; the origin (no direction)
    a = np.radians(5.0)
    p = np.array([[3.0 * np.cos(a), 3.0 * np.sin(a), 0.0], [0.0, 50.0, 0.0], [0.0, 0.0, 0.0]])
    deg, m = bearing_errors(p, truth)
    np.testing.assert_allclose(deg, [5.0, 0.0, 90.0], atol=1e-9)
    np.testing.assert_allclose(m, [10.0 * a, 0.0, 5.0 * np.pi / 2], atol=1e-9)


def test_flight_kinds_follow_the_documented_thresholds() -> None:
    eps = 1e-6
    speed = np.array([HOVER_MAX_SPEED - eps, HOVER_MAX_SPEED, FAST_MIN_SPEED - eps,
                      FAST_MIN_SPEED, 0.5, HOVER_MAX_SPEED - eps])
    accel = np.array([0.0, 0.0, 0.0, 0.0, MANOEUVRE_MIN_ACCEL, 5.0])
    kinds = [FLIGHT_KINDS[k] for k in flight_kind(speed, accel)]
    # a hovering drone shaking in place is still a hover
    assert kinds == ["hover", "cruise", "cruise", "fast pass", "manoeuvre", "hover"]


def test_q_bins_cover_zero_to_one() -> None:
    np.testing.assert_array_equal(q_bins(np.array([0.0, 0.49, 0.5, 0.99, 1.0]),
                                         (0.0, 0.5, 1.0)), [0, 0, 1, 1, 1])


def test_array_step_errors_of_a_simulated_site(site: Path, tmp_path: Path) -> None:
    arrays = sorted((site / "arrays").iterdir())
    err = array_step_errors(arrays[0], "classical", stride=5, grid_W=(0.1, 0.5, 1.0))
    assert err.n_steps >= 2
    assert err.err_deg.shape == (err.n_steps, 3) and err.err_m.shape == (err.n_steps, 3)
    assert np.all(np.isfinite(err.err_m)) and np.all(err.err_deg >= 0)
    assert np.all((err.Q >= 0) & (err.Q <= 1))
    assert str(err.session[0]) == f"{site.name}:{arrays[0].name}"
    # the classical bearing at a 1 s window is good to a few degrees on this clean flight
    assert np.median(err.err_deg[:, -1]) < 10.0
    back = StepErrors.load(err.save(tmp_path / "e.npz"))
    np.testing.assert_array_equal(back.err_m, err.err_m)
    both = StepErrors.concat([err, back])
    assert both.n_steps == 2 * err.n_steps
    table = tradeoff_table(both, "W (s)")
    assert "| all | " + str(both.n_steps) in table
    png = plot_tradeoff({"short": both}, tmp_path / "f.png")
    assert png.stat().st_size > 1000


def test_main_refuses_a_single_array_benchmark(capsys: pytest.CaptureFixture[str],
                                               tmp_path: Path) -> None:
    assert main(["--benchmark", "rooftop-test", "--out", str(tmp_path)]) == 2
    assert "not a site benchmark" in capsys.readouterr().err


def test_kinds_of_track_from_the_truth_of_fused_scans() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    still = np.zeros((t.size, 3))
    fast = np.stack([2.0 * t, 0 * t, 0 * t], axis=1)  # 2 m/s straight: a fast pass
    assert set(kinds_of_track(t, still)[10:-10]) == {FLIGHT_KINDS.index("hover")}
    assert set(kinds_of_track(t, fast)[10:-10]) == {FLIGHT_KINDS.index("fast pass")}
    circle = np.stack([5 * np.cos(0.2 * t), 5 * np.sin(0.2 * t), 0 * t], axis=1)  # 1 m/s,
    # 0.2 m/s^2: cruise
    assert set(kinds_of_track(t, circle)[10:-10]) == {FLIGHT_KINDS.index("cruise")}


def test_fused_by_kind_refuses_a_directory_without_metrics(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="metrics.json"):
        fused_by_kind(tmp_path)
