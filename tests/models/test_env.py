"""WindowEnv: the gymnasium contract, the reward of the paper, the state mask, the cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from gcs_plugin.loop.policy import W_MAX, W_MIN, parse_state_mask
from gcs_plugin.loop.tracker import Tracker
from models.env import LAMBDA_E, LAMBDA_W, LAMBDA_XI, WindowEnv
from models.policy_cache import (
    CacheSpec,
    build_cache,
    build_cache_parallel,
    centred_window,
    extractor_factory,
    load_cache,
    make_localizer_factory,
    make_toy_cache,
    save_cache,
    step_times,
    verify_cache,
)


def _tracker() -> Tracker:
    return Tracker(dt=0.1)


def test_check_env_on_toy_cache() -> None:
    env = WindowEnv(make_toy_cache(0, n_flights=1, n_steps=120), _tracker, episode_steps=50)
    check_env(env, skip_render_check=True)


def test_reward_is_the_papers_and_episode_is_contiguous() -> None:
    cache = make_toy_cache(1, n_flights=1, n_steps=80)
    f = cache.flights[0]
    env = WindowEnv(cache, _tracker, episode_steps=30)
    obs, info = env.reset(seed=0, options={"flight": 0, "start": 10})
    ref = _tracker()
    ks = []
    for i in range(30):
        a = np.array([i / 29, 1.0], np.float32)
        xi_bar_prev = ref.xi_bar
        assert obs[3] == pytest.approx(min(max(xi_bar_prev, 0), 1), abs=1e-6)
        assert obs[0] == pytest.approx(f.Q[10 + i], abs=1e-6)
        obs, r, term, trunc, info = env.step(a)
        W = W_MIN + a[0] * (W_MAX - W_MIN)
        gi = int(np.argmin(np.abs(np.log(cache.grid_W) - np.log(W))))
        p = f.p[10 + i, gi, -1].astype(np.float64)
        tr = ref.step(float(f.t[10 + i]), p, f.cues(10 + i))
        xi = tr.xi if np.isfinite(tr.xi) else 0.0
        E = np.linalg.norm(p - f.truth[10 + i])
        expect = -LAMBDA_E * E - LAMBDA_W * (cache.grid_W[gi] - W_MIN) / (W_MAX - W_MIN) \
            - LAMBDA_XI * (1 - xi)
        assert r == pytest.approx(expect, rel=1e-9, abs=1e-9)
        assert info["W"] == pytest.approx(cache.grid_W[gi])
        ks.append(info["t_k"])
        assert not term
        assert trunc == (i == 29)
    assert np.allclose(np.diff(ks), 0.1)


def test_state_mask_feeds_constant_and_feature_control_off_fixes_alpha() -> None:
    cache = make_toy_cache(2, n_flights=1, n_steps=60)
    env = WindowEnv(cache, _tracker, state_mask=parse_state_mask("D,X"), mask_value=0.25,
                    feature_control=False)
    obs, _ = env.reset(seed=1)
    for _ in range(10):
        assert obs[0] == 0.25 and obs[2] == 0.25
        obs, _, _, _, info = env.step(np.array([0.3, 0.0], np.float32))
        assert info["alpha"] == 1.0
    assert parse_state_mask(None) == (True, True, True, True)
    assert parse_state_mask("q,c") == (True, False, True, False)
    with pytest.raises(ValueError, match="'Z'"):
        parse_state_mask("Q,Z")


def test_linear_interpolation_between_grid_points() -> None:
    cache = make_toy_cache(3, n_flights=1, n_steps=20)
    env = WindowEnv(cache, _tracker, interpolation="linear")
    f = cache.flights[0]
    gW = cache.grid_W
    p, W = env.lookup(f, 5, float(gW[3]), 1.0)
    np.testing.assert_allclose(p, f.p[5, 3, -1], atol=1e-6)
    mid = float(np.sqrt(gW[3] * gW[4]))  # halfway in log W
    p, _ = env.lookup(f, 5, mid, 0.25)  # halfway between alpha 0 and 0.5
    expect = 0.25 * (f.p[5, 3, 0] + f.p[5, 3, 1] + f.p[5, 4, 0] + f.p[5, 4, 1])
    np.testing.assert_allclose(p, expect, atol=1e-5)


def test_cache_round_trip(tmp_path: Path) -> None:
    cache = make_toy_cache(4, n_flights=2, n_steps=30)
    back = load_cache(save_cache(cache, tmp_path / "c.npz"))
    assert [f.name for f in back.flights] == ["toy0", "toy1"]
    np.testing.assert_array_equal(back.flights[1].p, cache.flights[1].p)
    np.testing.assert_array_equal(back.grid_W, cache.grid_W)
    assert back.meta == cache.meta
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_cache(tmp_path / "nope.npz")


def test_windows_and_step_times() -> None:
    audio = np.arange(4 * 48000, dtype=np.float32).reshape(1, -1)
    w = centred_window(audio, 2.0, 0.1, 48000)
    assert w.shape == (1, 4800) and w[0, 0] == 96000 - 2400
    with pytest.raises(ValueError, match="outside the audio"):
        centred_window(audio, 0.5, 2.0, 48000)
    t = step_times(4.0, 10.0)
    assert t[0] == pytest.approx(1.0) and t[-1] == pytest.approx(3.0) and len(t) == 21


def test_bad_actions_are_rejected() -> None:
    env = WindowEnv(make_toy_cache(0, n_flights=1, n_steps=30), _tracker)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.5], np.float32))


@pytest.mark.parametrize("head", ["position", "direction+range"])
def test_batched_torch_cache_equals_the_per_window_model(tmp_path: Path, head: str) -> None:
    import torch

    from adapters.arrays import get_array
    from adapters.session import write_session
    from gcs_plugin.acoustic.aacs import AcousticStateExtractor
    from models.features import FeatureConfig, gcc_half_lags_for
    from models.localizer import LocalizerConfig, MambaLocalizer
    from models.policy_cache import GRID_ALPHA, GRID_W, build_cache_torch
    from models.train_localizer import save_checkpoint
    from sim_harness.world.simulate import SimConfig, simulate_session

    torch.manual_seed(0)
    mics = get_array("mmaud-rig")
    fcfg = (FeatureConfig() if head == "position"
            else FeatureConfig(feature_set="gcc", gcc_half_lags=gcc_half_lags_for(mics, 48000)))
    model = MambaLocalizer(LocalizerConfig(
        n_mics=4, features=fcfg, d_model=16, n_layers=1, mlp_hidden=16, head=head,
        mic_positions=tuple(map(tuple, mics.tolist())) if head != "position" else ())).eval()
    if head != "position":
        nf = model.frontend.n_features
        model.set_normalisation(np.zeros(nf), np.ones(nf), np.zeros(3), np.ones(3), (2.5, 0.4))
    save_checkpoint(tmp_path / "ck.pt", model, {})
    d = tmp_path / "sess"
    write_session(simulate_session(SimConfig(trajectory="mmaud:Mavic3", start_s=20.0,
                                             duration_s=3.0, seed=2)), d)
    cache = build_cache_torch(
        [d], tmp_path / "ck.pt",
        lambda s: AcousticStateExtractor(s.geometry.mic_positions, s.geometry.fs),
        n_check=4, progress=False)
    f = cache.flights[0]
    assert f.p.shape == (f.n_steps, len(GRID_W), len(GRID_ALPHA), 3)
    from adapters.session import read_session

    s = read_session(d)
    with torch.no_grad():
        for k, i, j in [(0, 11, 2), (f.n_steps - 1, 0, 0), (3, 5, 1)]:
            win = centred_window(s.audio, f.t[k], GRID_W[i], s.fs)
            ref = model(torch.from_numpy(np.ascontiguousarray(win))[None],
                        torch.tensor([GRID_ALPHA[j]]))[0].numpy()
            np.testing.assert_allclose(f.p[k, i, j], ref, atol=1e-4)
    assert cache.meta["check_max_diff_m"] < 1e-3
    assert f.Q.min() >= 0 and f.Q.max() <= 1
    if head == "direction+range":  # the range calibration the ONNX graph appends
        from gcs_plugin.acoustic.range_calibration import RangeCalibration

        rc = RangeCalibration(weight=0.5, prior_range_m=12.0)
        cal = build_cache_torch(
            [d], tmp_path / "ck.pt",
            lambda s: AcousticStateExtractor(s.geometry.mic_positions, s.geometry.fs),
            n_check=2, progress=False, range_calibration=rc)
        want = rc.apply(f.p.reshape(-1, 3).astype(np.float64)).reshape(f.p.shape)
        np.testing.assert_allclose(cal.flights[0].p, want, atol=1e-4)
        assert cal.meta["range_calibration"]["weight"] == 0.5


def test_per_window_cache_with_the_classical_localizer_verifies(tmp_path: Path) -> None:
    from adapters.session import write_session
    from sim_harness.world.simulate import SimConfig, simulate_session

    d = tmp_path / "sess"
    write_session(simulate_session(SimConfig(trajectory="mmaud:Phantom4", start_s=30.0,
                                             duration_s=2.6, seed=4)), d)
    loc = make_localizer_factory("classical")
    cache = build_cache([d], loc, extractor_factory, grid_alpha=(1.0,), progress=False)
    f = cache.flights[0]
    assert f.n_steps == 7 and f.p.shape == (7, 12, 1, 3)
    assert verify_cache(cache, loc, n=5) < 1e-5  # the cache stores float32
    env = WindowEnv(cache, _tracker, episode_steps=5)
    check_env(env, skip_render_check=True)


def test_parallel_cache_with_the_reflection_localizer_equals_the_serial_one(
        tmp_path: Path) -> None:
    from adapters.session import write_session
    from sim_harness.world.simulate import SimConfig, simulate_session

    dirs = []
    for i, start in enumerate((30.0, 40.0)):
        d = tmp_path / f"sess{i}"
        write_session(simulate_session(SimConfig(trajectory="mmaud:Phantom4", start_s=start,
                                                 duration_s=2.4, seed=4 + i)), d)
        dirs.append(d)
    loc = make_localizer_factory("classical+refl")
    serial = build_cache(dirs, loc, extractor_factory, grid_alpha=(1.0,), progress=False)
    spec = CacheSpec(localizer="classical+refl", grid_alpha=(1.0,), cache_workers=2)
    par = build_cache_parallel(dirs, spec, {}, progress=False)
    assert [f.name for f in par.flights] == [f.name for f in serial.flights]
    for a, b in zip(par.flights, serial.flights, strict=True):
        np.testing.assert_array_equal(a.p, b.p)
    assert par.meta["workers"] == 2
    assert verify_cache(par, loc, n=3) < 1e-5
    anechoic = tmp_path / "anechoic"
    write_session(simulate_session(SimConfig(scene="anechoic", trajectory="mmaud:Phantom4",
                                             start_s=30.0, duration_s=1.0, seed=1)), anechoic)
    from adapters.session import read_session

    with pytest.raises(ValueError, match="no reflecting plane"):
        loc(read_session(anechoic))


def test_bearing_reward_uses_the_bearing_error_at_the_true_range() -> None:
    from models.env import step_error
    from models.privileged_critic import flight_critic_features

    cache = make_toy_cache(2, n_flights=1, n_steps=40)
    f = cache.flights[0]
    env = WindowEnv(cache, _tracker, episode_steps=20, reward_error="bearing_m")
    ref = _tracker()
    env.reset(seed=0, options={"flight": 0, "start": 5})
    for i in range(20):
        _, r, _, _, info = env.step(np.array([0.3, 1.0], np.float32))
        W = W_MIN + 0.3 * (W_MAX - W_MIN)
        gi = int(np.argmin(np.abs(np.log(cache.grid_W) - np.log(W))))
        p = f.p[5 + i, gi, -1].astype(np.float64)
        g = f.truth[5 + i]
        theta = np.arccos(np.dot(p, g) / (np.linalg.norm(p) * np.linalg.norm(g)))
        tr = ref.step(float(f.t[5 + i]), p, f.cues(5 + i))
        xi = tr.xi if np.isfinite(tr.xi) else 0.0
        expect = -LAMBDA_E * theta * np.linalg.norm(g) \
            - LAMBDA_W * (cache.grid_W[gi] - W_MIN) / (W_MAX - W_MIN) - LAMBDA_XI * (1 - xi)
        assert r == pytest.approx(expect, rel=1e-9, abs=1e-9)
        assert info["E"] == pytest.approx(theta * np.linalg.norm(g), rel=1e-9)
    # a purely radial miss costs nothing in bearing and its full length in E
    g = np.array([10.0, 0.0, 0.0])
    assert step_error(np.array([13.0, 0.0, 0.0]), g, "bearing_m") == pytest.approx(0.0, abs=1e-9)
    assert step_error(np.array([13.0, 0.0, 0.0]), g, "E") == pytest.approx(3.0)
    with pytest.raises(ValueError, match="reward_error"):
        WindowEnv(cache, _tracker, reward_error="range")
    feats = flight_critic_features(f.p, f.truth, f.present, 0.99, "bearing_m")
    G = cache.grid_W.size * cache.grid_alpha.size
    k = 7
    expect_now = np.minimum(step_error(f.p[k].reshape(G, 3).astype(np.float64), f.truth[k],
                                       "bearing_m"), 50.0) / 10.0
    np.testing.assert_allclose(feats[k, :G], expect_now, rtol=1e-5)


def test_flight_name_of_an_array_session_names_its_site(tmp_path: Path) -> None:
    from models.policy_cache import flight_name

    assert flight_name(tmp_path / "siteX" / "arrays" / "b") == "siteX:b"
    assert flight_name(tmp_path / "rooftop_avata_s1") == "rooftop_avata_s1"
