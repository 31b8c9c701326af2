"""Spectrogram of a session with its drone profile's blade-pass harmonics annotated.

    python -m sim_harness.eval.spectrogram SESSION --out docs/img/spectrogram_rooftop.png

Top: spectrogram of one microphone (dB SPL per bin, from full_scale_pa) up to
`--fmax`, with dashed lines at the profile's hover blade-pass harmonics scaled
by the session's mean rotor speed factor (the lines drift around them with
thrust and Doppler), and the motor-whine order in a second panel (2-8 kHz).
Bottom: the drone's range from truth.csv. A text box lists the drone profile.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.signal import spectrogram  # noqa: E402

from adapters.session import read_session  # noqa: E402
from sim_harness.world.sources import P_REF  # noqa: E402


def plot_spectrogram(session_dir: Path, out: Path, mic: int = 0, fmax: float = 2500.0) -> Path:
    """Draw the figure for session_dir into out (PNG). Returns out.

    Raises:
        SessionError (session unreadable), ValueError (mic out of range).
    """
    s = read_session(session_dir)
    if not 0 <= mic < s.geometry.n_mics:
        raise ValueError(f"mic {mic} out of range 0..{s.geometry.n_mics - 1}")
    x = s.audio[mic].astype(np.float64) * s.full_scale_pa
    f, t, sxx = spectrogram(x, fs=s.fs, window="hann", nperseg=8192, noverlap=6144,
                            scaling="spectrum")
    db = 10 * np.log10(sxx / P_REF**2 + 1e-12)
    prof = s.scene.get("drone_profile", {})
    speed = float(s.scene.get("mean_speed_factor", 1.0))
    fig = plt.figure(figsize=(13, 8.5))
    gs = fig.add_gridspec(3, 3, height_ratios=[3, 1.4, 1], width_ratios=[8, 0.25, 2.9],
                          wspace=0.12)
    ax = fig.add_subplot(gs[0, 0])
    ax2 = fig.add_subplot(gs[1, 0], sharex=ax)
    ax3 = fig.add_subplot(gs[2, 0], sharex=ax)
    cax = fig.add_subplot(gs[0:2, 1])
    vmax = float(np.percentile(db, 99.9))
    for a, (lo, hi) in ((ax, (0.0, fmax)), (ax2, (2000.0, 8000.0))):
        band = (f >= lo) & (f <= hi)
        im = a.pcolormesh(t, f[band], db[band], shading="nearest", cmap="magma",
                          vmin=vmax - 60, vmax=vmax)
        a.set_ylabel("Hz")
    fig.colorbar(im, cax=cax, label="dB SPL per bin")
    ax.set_xlim(0.0, s.duration_s)
    if prof:
        bpf = float(prof["hover_bpf_hz"]) * speed
        for h in range(1, int(prof["n_harmonics"]) + 1):
            if h * bpf < fmax:
                ax.axhline(h * bpf, color="cyan", lw=0.6, ls="--", alpha=0.7)
                ax.text(0.3, h * bpf + 0.008 * fmax, f"{h}xBPF", color="k", fontsize=6,
                        bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 0.5})
        whine = float(prof["whine_order"]) * bpf / float(prof["n_blades"])
        ax2.axhline(whine, color="lime", lw=0.8, ls="--")
        ax2.text(0.3, whine + 150, "motor whine (order x shaft rate)", color="k", fontsize=6,
                 bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 0.5})
    ax.set_title(f"{session_dir.name}: mic {mic}, scene {s.scene.get('name')}, "
                 f"drone {s.scene.get('drone')}, {s.scene.get('trajectory')} "
                 f"from {s.scene.get('start_s', 0)} s, seed {s.scene.get('seed')}", fontsize=9)
    ax2.set_title("motor whine band", fontsize=8)
    if s.truth is not None:
        r = np.linalg.norm(s.truth.pos - s.geometry.mic_positions[mic], axis=1)
        ax3.plot(s.truth.t, np.where(s.truth.present, r, np.nan), color="k")
    ax3.set_ylabel("range, m")
    ax3.set_xlabel("session time, s")
    axt = fig.add_subplot(gs[:, 2])
    axt.axis("off")
    lines = [f"drone profile: {prof.get('name', '-')}"]
    for key in ("n_rotors", "n_blades", "hover_bpf_hz", "n_harmonics", "harmonic_decay_db",
                "detune_pct", "fm_pct", "am_depth", "whine_order", "whine_db", "broadband_db",
                "source_level_db", "level_jitter_db"):
        if key in prof:
            lines.append(f"{key} = {prof[key]}")
    lines += ["", f"this session: level {s.scene.get('source_level_db', '-')} dB SPL @1 m",
              f"mean rotor speed factor {speed:.3f}",
              f"dashed: h x BPF x {speed:.3f}", "", f"full_scale_pa = {s.full_scale_pa}"]
    axt.text(0.32, 1.0, "\n".join(lines), va="top", family="monospace", fontsize=8,
             transform=axt.transAxes)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_harness.eval.spectrogram",
                                description="spectrogram of a session, BPF harmonics annotated")
    p.add_argument("session", type=Path, help="session directory")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--mic", type=int, default=0)
    p.add_argument("--fmax", type=float, default=2500.0, help="top of the main panel, Hz")
    args = p.parse_args(argv)
    try:
        plot_spectrogram(args.session, args.out, args.mic, args.fmax)
    except (ValueError, OSError) as exc:
        print(f"spectrogram: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # SessionError: one line, exit 2
        if type(exc).__name__ == "SessionError":
            print(f"spectrogram: error: {exc}", file=sys.stderr)
            return 2
        raise
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
