"""Walked distance in hindsight: every step's length from the smoothed step constant.

A step's length is K·A^(1/4) (Weinberg, FUSION.md), and the filter's K (K - dK) is only learnt
from the fixes. In real time a step walked in a style the badge has not been corrected in yet is
counted with the previous style's K until the next fix (240 s later on a sparse schedule), so
the real-time step constant cannot reach a 3 % distance on walks that change style between
sparse fixes (docs/fusion.md, "Walked distance"). A user asking how far a wearer walked asks
about the past, so the answer can use the fixes after each step: the RTS-smoothed dK^s of the
step's own point (``fusion.smoother``: x^s and P^s of every point, from all fixes of the
stretch) is the K that those fixes reveal for the step's style. The style-change noise is
added before a segment's first step and a remembered style's dK is that step's update
(``fusion._kernel.track_step_style``, ``recall_style``), so the smoothed dK of each step's own
point is the K of the style it was walked in.

The replay also places each segment's turn where protocol v1's +-15 deg closing rule left it
(``FilterConfig.segment_turn_place``): spread evenly over a segment that closed in the first
step of a turn, the turn shifts the dead-reckoned path towards the new leg and the fixes learn K
short (about -1 % on every scenario and style, noise-free walks included; docs/fusion.md).

Its step-style handling is wider than the real-time filter's (``hindsight_config``): a more
sensitive detector, dK opened at a change by up to 0.2 instead of 0.07 and a reference that
follows 200 steps. The opening is the prior of a new style's K, centred on the style just
left's, and where the sparse fixes after a change say little about K a narrow one kept the
smoothed K near the previous style's (fleet `nominal` "long": mean -2.61 %); the reference is
the key under which the style memory stores a style's K, and a fast one let a segment holding
a change move it, so that a return recalled the wrong style's K.

The length of the smoothed polyline is not this figure: the smoother rounds the corners of a
dead-reckoned path between sparse fixes, which shortens it (fleet walks on a 20 m aisle grid:
up to 5 % RMS per style). Pure computation: no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from fusion.config import FilterConfig
from fusion.geodesy import LocalFrame
from fusion.smoother import SmoothedTrack, smooth_outliers
from fusion.uplink import Uplink

FloatArray = npt.NDArray[np.float64]

__all__ = ["HINDSIGHT_STYLE_K_GAIN", "HINDSIGHT_STYLE_MAX_K_SIGMA", "HINDSIGHT_STYLE_MIN_STEPS",
           "HINDSIGHT_STYLE_REFERENCE_STEPS", "HINDSIGHT_STYLE_THRESHOLD", "StepLengths",
           "hindsight_config", "smoothed_step_lengths", "walked_distance"]

#: The step-style detector of the distance replay: more sensitive than the real-time one (4 %,
#: 4 steps). The simulator's medium and long styles differ by 6.5 % in A^(1/4), and a segment
#: that holds both styles moves the real-time reference half way, so the change can pass as two
#: sub-threshold steps and one K is learnt for both styles (fleet `nominal` medium 4.2 % RMS).
#: In real time a false change is paid for (dK opened, the position drifts until the next fix);
#: in hindsight the fixes after it close dK again, and 8 steps keep noisy short segments out.
#: Measured (bench/accuracy.py, 20 seeds): fleet `nominal` medium 4.23 -> 2.39 %, `low` long
#: 4.30 -> 3.64 %, thesis and shift unchanged to 0.01 %.
HINDSIGHT_STYLE_THRESHOLD = 0.03
HINDSIGHT_STYLE_MIN_STEPS = 8

#: The dK opening at a style change in the distance replay: sigma = min(gain * K * relative
#: change, cap), 8 and 0.2 instead of the real-time 2 and 0.07, i.e. 0.12-0.2 for any change
#: the detector takes (3 % or more). The opening is the prior of the new style's K, centred on
#: the K of the style just left; the styles' K differ by up to ~0.11 (0.45 to 0.56), so the
#: real-time 0.07 is 1-1.6 sigma, and where the sparse fixes tell little about K (fleet
#: `nominal` seed 4: two fixes in an 820-s visit of "long") the smoothed K stays near the
#: previous style's: long, the largest K, came out low (mean -2.61 %). In real time a wide
#: opening costs positions until the next fix; this replay's positions are not served.
#: Measured (bench/accuracy.py, 20 seeds, fleet `nominal` long): 3.46 -> 2.41 %, with the slower
#: reference below 2.20 %.
HINDSIGHT_STYLE_K_GAIN = 8.0
HINDSIGHT_STYLE_MAX_K_SIGMA = 0.2
#: The reference A^(1/4) follows about this many steps (20 in real time). The reference is also
#: the key under which the style memory stores the K of the style being left; following 20
#: steps it is set by the last segments before the change, which a segment holding both styles
#: (or a few steps of the new one, too few to count as a change) has already moved towards the
#: new style, and a later return to the new style then recalls the old style's K under that key
#: (noise-free fleet seed 4: medium's K stored at 1.455 against its 1.408, recalled for a
#: return to long at 1.459: that visit -8 %). Over 200 steps a change of style still resets it
#: (the detector compares each segment with it), so only the key gets steadier.
#: Measured (20 seeds, with the opening above): fleet `nominal` long 2.41 -> 2.20 %, `low`
#: long 2.00 -> 1.75 %.
HINDSIGHT_STYLE_REFERENCE_STEPS = 200.0

# A step ends exactly on a point's time; the point is found by a sorted search on times that
# went through the same float arithmetic, so a tolerance far below a step (0.1 s resolution).
_TIME_TOLERANCE_S = 1e-6


@dataclass(frozen=True, slots=True)
class StepLengths:
    """One entry per step, in uplink order (badge time; an uplink's whole-second t0 may start up
    to the continuity tolerance before the previous one ended): the step's end (``time_s``; step i of a segment
    of n steps and duration D starting at t_s ends at t_s + i·D/n), the step constant it is
    counted with, its length ``step_constant * A^(1/4)`` in metres, that length's sigma from
    the smoothed variance of dK (``sigma(K^s) * A^(1/4)``) and the visit of a step style it
    belongs to (the filter's count of style changes: one K per visit, see ``walked_sigma_m``)."""

    time_s: FloatArray
    step_constant: FloatArray
    length_m: FloatArray
    length_sigma_m: FloatArray
    visit: FloatArray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def walked_m(self, start_s: float | None = None, end_s: float | None = None) -> float:
        """Sum of the lengths of the steps ending in (start_s, end_s] (None: open): a step that
        ends at ``start_s`` was walked before it, and a range read from a checkpoint (the state
        after the newest uplink that ended at or before ``start_s``) replays none of the steps
        that end by then, so consecutive ranges count every step once."""
        return float(self.length_m[self._mask(start_s, end_s)].sum())

    def walked_sigma_m(self, start_s: float | None = None, end_s: float | None = None) -> float:
        """Standard deviation of ``walked_m`` from the smoothed uncertainty of K alone.

        Within one visit of a step style the steps share one K (its dK moves only by the
        per-step random walk), so their length errors add linearly; between visits the style
        change opens dK again and the visits' K errors are taken as independent (added in
        quadrature). The step-count and per-step scatter terms are left out: they average over
        hundreds of steps (1-3 % per step), while a K error does not.
        """
        mask = self._mask(start_s, end_s)
        if not mask.any():
            return 0.0
        visits = self.visit[mask]
        sigmas = self.length_sigma_m[mask]
        _, inverse = np.unique(visits, return_inverse=True)
        per_visit = np.bincount(inverse, weights=sigmas)
        return float(np.sqrt(np.sum(np.square(per_visit))))

    def _mask(self, start_s: float | None, end_s: float | None) -> npt.NDArray[np.bool_]:
        mask = np.ones(len(self), dtype=bool)
        if start_s is not None:
            mask &= self.time_s > start_s
        if end_s is not None:
            mask &= self.time_s <= end_s
        return mask

    def count(self, start_s: float | None = None, end_s: float | None = None) -> int:
        """Steps ending in (start_s, end_s]."""
        return int(self._mask(start_s, end_s).sum())


def _steps(uplinks: Sequence[Uplink]) -> tuple[FloatArray, FloatArray, npt.NDArray[np.intp]]:
    """(end time, A^(1/4), uplink index) of every step, as the filter expands them."""
    times: list[float] = []
    amp4: list[float] = []
    owner: list[int] = []
    for u, uplink in enumerate(uplinks):
        start = float(uplink.t0)
        for seg in uplink.segments:
            if seg.steps:
                a4 = seg.amplitude_ms2**0.25 if seg.amplitude_ms2 > 0.0 else 0.0
                dt = seg.duration_s / seg.steps
                times.extend(start + (i + 1) * dt for i in range(seg.steps))
                amp4.extend([a4] * seg.steps)
                owner.extend([u] * seg.steps)
            start += seg.duration_s
    return (np.asarray(times, dtype=np.float64), np.asarray(amp4, dtype=np.float64),
            np.asarray(owner, dtype=np.intp))


def smoothed_step_lengths(uplinks: Sequence[Uplink], track: SmoothedTrack) -> StepLengths:
    """Every step of ``uplinks`` (those given to ``smooth_outliers``, which returned ``track``)
    with the smoothed step constant K - dK^s of its own point.

    The replay writes one point per step (at its end), plus one per standing segment and per
    applied fix; each step is matched to the last point of its own uplink at or before its end
    (a fix applied at a step's end shares its smoothed state: the interval has no noise). Steps
    of an uplink with no point (walked before the first fix initialised the filter) take the
    first point after them, the nearest K the fixes tell. No point at all: every length NaN.
    """
    times, amp4, owner = _steps(uplinks)
    n_points = len(track.points)
    if times.size == 0 or n_points == 0:
        k = np.full(times.size, np.nan)
        return StepLengths(times, k, k * amp4, k.copy(), k.copy())
    counts = np.asarray(track.points_per_uplink, dtype=np.intp)
    if counts.shape[0] != len(uplinks):
        raise ValueError("track does not belong to these uplinks (points_per_uplink length)")
    first = np.concatenate(([0], np.cumsum(counts)[:-1]))
    lo = first[owner]
    hi = lo + counts[owner] - 1
    index = np.searchsorted(track.points.time_s, times + _TIME_TOLERANCE_S, side="right") - 1
    index = np.where(counts[owner] > 0, np.clip(index, lo, np.maximum(hi, lo)), lo)
    index = np.minimum(index, n_points - 1)
    k = track.step_constant[index]
    sigma = track.step_constant_sigma[index]
    visit = track.style_changes[index]
    return StepLengths(times, k, k * amp4, sigma * amp4, visit)


def hindsight_config(config: FilterConfig | None = None) -> FilterConfig:
    """``config`` with the distance replay's step-style handling (``HINDSIGHT_STYLE_*``: a more
    sensitive detector, a wider dK opening at a change and a slower reference) and each
    segment's turn where protocol v1's +-15 deg closing rule puts it
    (``FilterConfig.segment_turn_place``): spread evenly over a segment closed in mid-turn, the
    turn bends its dead-reckoned path early, which puts the track ahead along the new leg and
    the fixes then learn K short (noise-free walks: -1.0 % on thesis, docs/fusion.md). The
    style settings only make sense in hindsight: a false or wide opening costs positions until
    the next fix in real time, while here the fixes after it close dK again."""
    return replace(config or FilterConfig(), style_change_threshold=HINDSIGHT_STYLE_THRESHOLD,
                   style_change_min_steps=HINDSIGHT_STYLE_MIN_STEPS,
                   style_change_k_gain=HINDSIGHT_STYLE_K_GAIN,
                   style_change_max_k_sigma=HINDSIGHT_STYLE_MAX_K_SIGMA,
                   style_reference_steps=HINDSIGHT_STYLE_REFERENCE_STEPS, segment_turn_place=True)


def walked_distance(
    state: bytes | None, uplinks: Sequence[Uplink], frame: LocalFrame,
    config: FilterConfig | None = None,
) -> StepLengths:
    """Every step of ``uplinks`` with its hindsight length: replay from checkpoint ``state``
    (None = fresh filter) with the distance replay's style detector (``hindsight_config``),
    RTS-smooth with the hindsight outlier decisions (``fusion.smoother.smooth_outliers``) and
    give each step the smoothed K of its own point (``smoothed_step_lengths``). The positions
    of this replay are not the smoothed track's (``smooth`` uses ``config`` as it is)."""
    track = smooth_outliers(state, uplinks, frame, hindsight_config(config))
    return smoothed_step_lengths(uplinks, track)
