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
import sys, time, numpy as np
from adapters.session import read_session
from gcs_plugin.localizer import ClassicalLocalizer, ClassicalCalibration, DEFAULT_CALIBRATION_PATH
sess = read_session(sys.argv[1])
W = float(sys.argv[2]) if len(sys.argv) > 2 else 1.0
mode = sys.argv[3] if len(sys.argv) > 3 else "est"
fs = sess.fs; mics = sess.geometry.mic_positions; c = 343.0; g = -1.5; rho = 0.8
cl = ClassicalLocalizer(sess.geometry, ClassicalCalibration.from_json(DEFAULT_CALIBRATION_PATH), full_scale_pa=sess.full_scale_pa)
nf = 4096; hopf = 2048
win = np.hanning(nf).astype(np.float32)
fr = np.fft.rfftfreq(nf, 1 / fs)
band = (fr > float(__import__("os").environ.get("FLO", 300))) & (fr < float(__import__("os").environ.get("FHI", 8000)))
om = 2 * np.pi * fr[band]
img_mics = mics.copy(); img_mics[:, 2] = 2 * g - mics[:, 2]
ranges = np.geomspace(2, 120, 400)
els = np.radians(np.arange(-2.0, 2.01, 0.25)) if mode == "est" else np.array([0.0])
n = int(W * fs)
res = []
rng = np.random.default_rng(0)
ts = np.arange(2.0, sess.duration_s - 2, 3.0)
t0 = time.time()
for t in ts:
    if not sess.truth.present_at(t):
        continue
    a = int(t * fs) - n // 2
    x = sess.audio[:, a:a + n].astype(np.float64)
    gt = sess.truth.position_at(t)
    p_cl = cl.localize(x, 1.0)
    u = p_cl / np.linalg.norm(p_cl) if mode == "est" else gt / np.linalg.norm(gt)
    # cross-spectral matrix
    frames = np.lib.stride_tricks.sliding_window_view(x, nf, axis=1)[:, ::hopf]  # M, F, nf
    X = np.fft.rfft(frames * win, axis=-1)[..., band]  # M, F, K
    R = np.einsum('mfk,nfk->kmn', X, X.conj()) / X.shape[1]  # K, M, M
    R = R / np.trace(R, axis1=1, axis2=2).real[:, None, None]
    az = np.arctan2(u[1], u[0]); el0 = np.arcsin(u[2])
    best = (-1, None)
    for de in els:
        el = el0 + de
        uu = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        P = ranges[:, None] * uu[None]  # R,3
        d = np.linalg.norm(P[:, None] - mics[None], axis=2)  # R,M
        Pi = P.copy(); Pi[:, 2] = 2 * g - Pi[:, 2]
        di = np.linalg.norm(Pi[:, None] - mics[None], axis=2)
        A = np.exp(-1j * om[None, :, None] * d[:, None] / c) / d[:, None] + rho * np.exp(-1j * om[None, :, None] * di[:, None] / c) / di[:, None]  # R,K,M
        A = A / np.linalg.norm(A, axis=2, keepdims=True)
        pw = np.einsum('rkm,kmn,rkn->r', A.conj(), R, A).real.sum(axis=0) if False else np.einsum('rkm,kmn,rkn->rk', A.conj(), R, A).real.sum(1)
        i = int(np.argmax(pw))
        if pw[i] > best[0]:
            best = (pw[i], ranges[i] * uu)
    p = best[1]
    res.append((t, np.linalg.norm(gt), np.linalg.norm(p), np.linalg.norm(p_cl), np.linalg.norm(p - gt), np.linalg.norm(p_cl - gt)))
res = np.array(res)
print(f"{sys.argv[1].split('/')[-1][:30]} W={W} mode={mode} n={len(res)} t={time.time()-t0:.1f}s")
print(" r_gt  r_mfp  r_cl  E_mfp  E_cl")
for r in res[::max(1, len(res)//12)]:
    print(" %5.1f %5.1f %5.1f %5.2f %5.2f" % tuple(r[1:]))
print("mean E_mfp %.2f  E_cl %.2f  median |r_mfp/r_gt-1| %.3f" % (res[:, 4].mean(), res[:, 5].mean(), np.median(np.abs(res[:, 2] / res[:, 1] - 1))))
