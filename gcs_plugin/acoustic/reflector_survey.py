"""Find the reflecting plane below an array from a recording: no truth needed.

Range from the ground reflection (`gcs_plugin.acoustic.reflection_ranging`) is only as good as the
plane height and the speed of sound it is given: on rooftop-test a plane 0.1 m off made
it worse than the level range alone (docs/core.md). The right plane is the one that
explains the direct x image cross terms of the recording best: for each window the search
over range and elevation finds some fix whatever plane it is given, but only the true
plane (and c) lines all 12 cross terms up, so the mean over windows of the best score
peaks sharply there (simulated rooftop, 1.5 m: the score at +-5 cm is a third of the
peak's).

Procedure (`survey_reflector`): windows of `window_s` every `hop_s`; per window the
classical direction (`ClassicalLocalizer.direction`) and the PHAT correlations once; then
the mean over windows of the best cross-term score for every plane height on a grid, and
again on a fine grid around the best. `contrast` = the best mean score over the median of
the coarse curve, `agreement` = the fraction of windows whose own best height is the same
(within a step): with no drone or only far ones the windows disagree (MIN_AGREEMENT).

The air temperature is an input, not an output: the delays scale with h / c, so height and
speed of sound trade off almost exactly (surveyed at 20 degC instead of the true 30, a
rooftop-val session gave -1.48 m instead of -1.50 m) and a joint fit wanders. Survey with
the temperature the plugin will range with; the pair is then consistent.

Glossary: M mics, K windows, Z heights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.acoustic.reflection_ranging import ReflectionRanger, ReflectorSite, speed_of_sound

MIN_AGREEMENT = 0.5
"""Below it the survey reports that it found no reflecting plane (docs/core.md, "Surveying
the plane", has the simulated checks it was set on)."""


@dataclass(frozen=True)
class SurveyResult:
    """What the survey found.

    Attributes:
        plane_z_m: the plane's height in the array frame, m (negative: below the array).
        temp_c: the air temperature the survey assumed, degC.
        speed_of_sound_m_s: c at temp_c.
        contrast: best mean score / median of the coarse height curve.
        agreement: fraction of windows whose own best coarse height is within one step of
            the overall best.
        heights_m: (Z,) coarse height grid (plane_z_m values), m.
        height_scores: (Z,) mean best score per coarse height.
        n_windows: K windows used.
    """

    plane_z_m: float
    temp_c: float
    speed_of_sound_m_s: float
    contrast: float
    agreement: float
    heights_m: np.ndarray
    height_scores: np.ndarray
    n_windows: int

    @property
    def found(self) -> bool:
        """Whether the windows agree on a plane (agreement >= MIN_AGREEMENT). It cannot
        tell a real plane from a structure of the drone's own sound that every window
        shares (docs/core.md): the operator knows whether a hard surface is there."""
        return self.agreement >= MIN_AGREEMENT

    def site(self) -> ReflectorSite:
        """The `ReflectorSite` to range with."""
        return ReflectorSite(self.plane_z_m, self.speed_of_sound_m_s)


def survey_reflector(audio: np.ndarray, geometry: ArrayGeometry, *,
                     temp_c: float, height_range_m: tuple[float, float] = (0.3, 5.0),
                     height_step_m: float = 0.05, window_s: float = 0.5, hop_s: float = 2.0,
                     max_windows: int = 40, progress: bool = False) -> SurveyResult:
    """Survey the reflecting plane below an array from its audio (M, N) (module docstring).

    Args:
        audio: (M, N) samples of a stretch with a drone heard (the more of it the better).
        geometry: the array.
        temp_c: the air temperature, degC (module docstring).
        height_range_m: (lo, hi) heights of the array above the plane searched, m.
        height_step_m: coarse height step, m (then refined to a fifth of it).
        window_s, hop_s: window length and spacing, s. max_windows: at most this many
            windows, evenly spread over the audio.
        progress: a tqdm bar over the heights on stderr.

    Raises:
        ValueError: audio of the wrong shape, too short for one window, or bad grids.
    """
    x = np.asarray(audio)
    if x.ndim != 2 or x.shape[0] != geometry.n_mics:
        raise ValueError(f"audio must have shape (M={geometry.n_mics}, N), got {x.shape}")
    lo, hi = height_range_m
    if not (0 < lo < hi and height_step_m > 0 and window_s > 0 and hop_s > 0
            and max_windows >= 1):
        raise ValueError(f"bad survey grid: heights {height_range_m} step {height_step_m}, "
                         f"window {window_s} s, hop {hop_s} s, max_windows {max_windows}")
    n = int(round(window_s * geometry.fs))
    starts = np.arange(0, x.shape[1] - n + 1, max(1, int(round(hop_s * geometry.fs))))
    if len(starts) == 0:
        raise ValueError(f"audio of {x.shape[1] / geometry.fs:.2f} s is shorter than one "
                         f"window of {window_s} s")
    if len(starts) > max_windows:
        starts = starts[np.linspace(0, len(starts) - 1, max_windows).round().astype(int)]
    c0 = speed_of_sound(temp_c)
    loc = ClassicalLocalizer(geometry, c=c0)
    # the correlations and the candidate grid do not depend on the plane: once per window
    probe = ReflectionRanger(geometry.mic_positions, geometry.fs, ReflectorSite(-1.0, c0))
    wins = [np.asarray(x[:, a:a + n], dtype=np.float32) for a in starts]
    ccs = [probe.correlations(w) for w in wins]
    cands = [probe.candidates(loc.direction(w)) for w in wins]

    def window_scores(z: float) -> np.ndarray:
        """(K,) best cross-term score of each window with the plane at z."""
        r = ReflectionRanger(geometry.mic_positions, geometry.fs, ReflectorSite(z, c0))
        return np.array([r.scores(cc, P).max() for cc, P in zip(ccs, cands, strict=True)])

    heights = -np.arange(lo, hi + 1e-9, height_step_m)
    per = np.array([window_scores(float(z))
                    for z in tqdm(heights, desc="survey heights", disable=not progress)])  # Z, K
    h_scores = per.mean(axis=1)
    k = int(np.argmax(h_scores))
    z_best = float(heights[k])
    votes = np.abs(heights[np.argmax(per, axis=0)] - z_best) <= height_step_m + 1e-9
    agreement = float(votes.mean())
    contrast = float(h_scores[k] / max(float(np.median(h_scores)), 1e-12))
    fine = z_best + np.arange(-1.0, 1.0 + 1e-9, 0.2) * height_step_m
    fine = fine[fine < 0]
    f_scores = [float(window_scores(float(z)).mean()) for z in fine]
    z_best = round(float(fine[int(np.argmax(f_scores))]), 6)
    return SurveyResult(plane_z_m=z_best, temp_c=temp_c, speed_of_sound_m_s=c0,
                        contrast=contrast, agreement=agreement, heights_m=heights,
                        height_scores=h_scores, n_windows=len(wins))
