"""Experiment (not part of the package): range from the roof reflection by matched-field search.

For 1 s windows every 3 s of one session, a Bartlett matched-field processor over
range (400 log-spaced values, 2-120 m) along a direction (the true one with `gt`,
the classical plane-wave one with `est`, then also +-2 deg of elevation) with the
direct path + the roof image (rooftop scene: plane 1.5 m below the array,
coefficient 0.8) as steering vectors, on the whitened cross-spectral matrix in a
band (FLO..FHI Hz, default 300-8000). Prints E and the median relative range error
against the classical localizer's. Result (2026-12-14, one Avata rooftop-test
session, `gt`): median |r/r_true - 1| = 0.37, mean E 8.45 m vs 5.27 m classical;
not a usable range cue.

    .venv/bin/python docs/experiments/mfp_ranging.py \
        data_cache/rooftop-test/rooftop_avata_mmaud-Avata_t0_s200_93dee8fd1e 1.0 gt
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from adapters.session import read_session
from gcs_plugin.acoustic.localizer import ClassicalCalibration, ClassicalLocalizer
from gcs_plugin.artifacts import CLASSICAL_JSON

C = 343.0  # m/s
GROUND_Z = -1.5  # m, the rooftop scene's reflecting plane in the array frame
RHO = 0.8  # the rooftop scene's reflection coefficient
NFFT, HOP = 4096, 2048
RANGES = np.geomspace(2, 120, 400)  # m


def whitened_csm(x: np.ndarray, band: np.ndarray) -> np.ndarray:
    """(M, N) window -> (K, M, M) cross-spectral matrix per band bin, trace-normalised."""
    frames = np.lib.stride_tricks.sliding_window_view(x, NFFT, axis=1)[:, ::HOP]  # M, F, NFFT
    X = np.fft.rfft(frames * np.hanning(NFFT), axis=-1)[..., band]  # M, F, K
    R = np.einsum("mfk,nfk->kmn", X, X.conj()) / X.shape[1]
    return R / np.trace(R, axis1=1, axis2=2).real[:, None, None]


def best_position(R: np.ndarray, om: np.ndarray, mics: np.ndarray, u: np.ndarray,
                  els: np.ndarray) -> np.ndarray:
    """Bartlett matched-field maximum over RANGES along u (elevation offsets els, rad)."""
    az, el0 = np.arctan2(u[1], u[0]), np.arcsin(u[2])
    best_pw, best_p = -1.0, u
    for de in els:
        el = el0 + de
        uu = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        P = RANGES[:, None] * uu[None]  # R, 3
        img = P.copy()
        img[:, 2] = 2 * GROUND_Z - img[:, 2]
        d = np.linalg.norm(P[:, None] - mics[None], axis=2)[:, None]  # R, 1, M
        di = np.linalg.norm(img[:, None] - mics[None], axis=2)[:, None]
        w = om[None, :, None]
        A = np.exp(-1j * w * d / C) / d + RHO * np.exp(-1j * w * di / C) / di  # R, K, M
        A = A / np.linalg.norm(A, axis=2, keepdims=True)
        pw = np.einsum("rkm,kmn,rkn->rk", A.conj(), R, A).real.sum(1)
        i = int(np.argmax(pw))
        if pw[i] > best_pw:
            best_pw, best_p = float(pw[i]), RANGES[i] * uu
    return best_p


def main(argv: list[str]) -> None:
    sess = read_session(argv[1])
    W = float(argv[2]) if len(argv) > 2 else 1.0
    mode = argv[3] if len(argv) > 3 else "est"
    fs, mics = sess.fs, sess.geometry.mic_positions
    cl = ClassicalLocalizer(sess.geometry, ClassicalCalibration.from_json(CLASSICAL_JSON),
                            full_scale_pa=sess.full_scale_pa)
    fr = np.fft.rfftfreq(NFFT, 1 / fs)
    band = (fr > float(os.environ.get("FLO", 300))) & (fr < float(os.environ.get("FHI", 8000)))
    om = 2 * np.pi * fr[band]
    els = np.radians(np.arange(-2.0, 2.01, 0.25)) if mode == "est" else np.array([0.0])
    n = int(W * fs)
    rows = []
    t0 = time.time()
    for t in np.arange(2.0, sess.duration_s - 2, 3.0):
        if not sess.truth.present_at(t):
            continue
        a = int(t * fs) - n // 2
        x = sess.audio[:, a:a + n].astype(np.float64)
        gt = sess.truth.position_at(t)
        p_cl = cl.localize(x, 1.0)
        u = p_cl / np.linalg.norm(p_cl) if mode == "est" else gt / np.linalg.norm(gt)
        p = best_position(whitened_csm(x, band), om, mics, u, els)
        rows.append((np.linalg.norm(gt), np.linalg.norm(p), np.linalg.norm(p_cl),
                     np.linalg.norm(p - gt), np.linalg.norm(p_cl - gt)))
    res = np.array(rows)
    print(f"{argv[1].split('/')[-1][:30]} W={W} mode={mode} n={len(res)} "
          f"t={time.time() - t0:.1f}s")
    print(" r_gt  r_mfp  r_cl  E_mfp  E_cl")
    for r in res[::max(1, len(res) // 12)]:
        print(" " + " ".join(f"{v:5.2f}" for v in r))
    rel = np.median(np.abs(res[:, 1] / res[:, 0] - 1))
    print(f"mean E_mfp {res[:, 3].mean():.2f}  E_cl {res[:, 4].mean():.2f}  "
          f"median |r_mfp/r_gt-1| {rel:.3f}")


if __name__ == "__main__":
    main(sys.argv)
