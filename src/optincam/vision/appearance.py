"""Clothes colour from the video: body histograms and the appearance check.

Where a recording has a video, the colour of a tracked person's clothes says whether two
stretches of track are the same person, which the boxes alone often cannot: at a cut
(:mod:`~optincam.vision.linking` re-links fragments across it) and inside a track, where
the tracker may have moved from one person to another who was beside them. The *check*
here masks a revealed row whose look departs from that of the track's revealed rows: the
person shown must look like the person the track was identified as.

The histogram of a box is HSV (``hist_bins`` bins) over its body region: the middle half
of the box's width from 20% to 90% of its height (the clothes, not the head, the floor or
the background beside a narrow person), leaving out the pixels of any nearer box (one
whose bottom edge is lower in the image: it stands in front). Two histograms are compared
by their Bhattacharyya distance: 0 the same, 1 disjoint.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from optincam.io.tables import Identities, Tracklets

__all__ = ["AppearanceConfig", "appearance_check", "bhattacharyya", "body_histograms",
           "row_histograms"]

#: ``mask_reason`` of rows masked by :func:`appearance_check`.
APPEARANCE_REASON = "appearance_changed"


@dataclass(frozen=True)
class AppearanceConfig:
    """Appearance from the video: in the person tracker, fragment linking and the
    appearance check.

    Attributes:
        track: Offline runs of recordings with a video give the (Kalman) person tracker
            each detection's body histogram, which joins its association cost
            (``KalmanTrackerParams.appearance_weight``). Off: on the held-out simulator
            scenes it added almost no offline recall (0.6725 -> 0.6762), at 30 fps one
            23-person scene then revealed a bystander (4.5% of that case's boxes), and on
            the real PETS video one layout lost recall (docs/RESULTS.md at 39cc3c2, session 10).
        track_online: The same for online runs (causal: frame ``f``'s association sees
            only frame ``f``'s image). On: online recall rose on the held-out scenes, at
            30 fps and on PETS, with misidentification within 2% pooled in every case.
        link: Offline runs of recordings with a video re-link the tracker's fragments
            (:func:`~optincam.vision.linking.link_fragments`).
        link_online: Online runs do the causal form
            (:func:`~optincam.vision.linking.link_fragments_online`). On since session 10:
            with the tracker's own looks (``track``) its links added online recall on the
            simulator's development scenes without more misidentification (without
            ``track`` it had added little recall and more scenes above 2% misidentified,
            session 9; docs/RESULTS.md at 39cc3c2).
        check: Mask revealed rows whose look departs from their track's
            (:func:`appearance_check`), offline and online, where there is a video.
        check_threshold: Largest Bhattacharyya distance between a row's (windowed) look
            and its track's reference before the row is masked.
        check_window_rows: The row's look is the mean histogram of its own row and up to
            this many rows of its track before it (and, offline, after it).
        max_gap_s: Linking: longest time from a fragment's last row to its successor's
            first.
        end_rows: Linking: rows at each end of a fragment for its look and motion state.
        gate_chi2: Linking: largest squared Mahalanobis distance of the motion term (the
            tracker's ``gate_chi2``, 99% for 3 degrees of freedom).
        appearance_weight: Linking: weight of the Bhattacharyya distance in the link cost
            (the motion term is a chi-square: 20 makes the typical gap between one
            person's and two people's clothes at a cut, medians about 0.23 against 0.57
            on the real PETS video, ``benchmarks/linking.py``, worth some 7 units).
        margin: Linking: least amount every other candidate of either fragment must cost
            more (the tracker's ``contest_margin``).
        whole_every: Linking: every this many rows of a fragment (with its end rows) make
            its whole look, which must match too.
        hist_bins: HSV histogram bins (hue, saturation, value).
        min_pixels: Fewest unoccluded body pixels for a row's histogram.
    """

    track: bool = False
    track_online: bool = True
    link: bool = True
    link_online: bool = True
    check: bool = True
    check_threshold: float = 0.6
    check_window_rows: int = 5
    max_gap_s: float = 1.5
    end_rows: int = 7
    gate_chi2: float = 11.3
    appearance_weight: float = 20.0
    margin: float = 4.0
    whole_every: int = 5
    hist_bins: tuple[int, int, int] = (8, 4, 4)
    min_pixels: int = 20

    def __post_init__(self) -> None:
        for name in ("max_gap_s", "gate_chi2", "appearance_weight", "check_threshold"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"AppearanceConfig.{name} must be finite and >= 0, got {v}")
        if not (math.isfinite(float(self.margin)) and float(self.margin) > 0):
            # 0 would let a tie link one fragment to two
            raise ValueError(f"AppearanceConfig.margin must be finite and > 0, got "
                             f"{self.margin}")
        for name in ("end_rows", "whole_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"AppearanceConfig.{name} must be >= 1, got "
                                 f"{getattr(self, name)}")
        if int(self.check_window_rows) < 0:
            raise ValueError(f"AppearanceConfig.check_window_rows must be >= 0, got "
                             f"{self.check_window_rows}")
        if len(self.hist_bins) != 3 or min(int(b) for b in self.hist_bins) < 1:
            raise ValueError(f"AppearanceConfig.hist_bins must be 3 positive counts, got "
                             f"{self.hist_bins}")


def bhattacharyya(p: np.ndarray, q: np.ndarray) -> float | np.ndarray:
    """Bhattacharyya distance of histograms that sum to 1, along the last axis (0 same,
    1 disjoint; NaN where either has a NaN).

    Args:
        p: (..., D) histograms.
        q: (..., D) histograms (broadcast against ``p``).

    Returns:
        A float for two single histograms, else an array of the broadcast leading shape.
    """
    bc = np.sqrt(np.maximum(np.asarray(p, float), 0) * np.maximum(np.asarray(q, float), 0))
    d = np.sqrt(np.maximum(0.0, 1.0 - bc.sum(-1)))  # NaN stays NaN through maximum
    return float(d) if d.ndim == 0 else d


def body_histograms(image: np.ndarray, xyxy: np.ndarray,
                    config: AppearanceConfig = AppearanceConfig()) -> np.ndarray:
    """HSV colour histograms of the body regions of the boxes of one frame.

    Args:
        image: (H, W, 3) BGR uint8 frame.
        xyxy: (N, 4) all person boxes of the frame, pixels.
        config: Bins and the least pixel count.

    Returns:
        (N, prod(hist_bins)) histograms summing to 1; NaN rows for a box that is not
        finite, whose region is under 2 pixels wide or high inside the image, or that
        keeps fewer than ``min_pixels`` pixels of its own.
    """
    import cv2

    b = np.asarray(xyxy, float).reshape(-1, 4)
    bins = [int(x) for x in config.hist_bins]
    out = np.full((len(b), int(np.prod(bins))), np.nan, np.float32)
    if len(b) == 0:
        return out
    h_img, w_img = image.shape[:2]
    finite = np.isfinite(b).all(1)
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    with np.errstate(invalid="ignore"):
        x0 = np.nan_to_num(np.clip(np.floor(b[:, 0] + 0.25 * w), 0, w_img)).astype(int)
        x1 = np.nan_to_num(np.clip(np.ceil(b[:, 2] - 0.25 * w), 0, w_img)).astype(int)
        y0 = np.nan_to_num(np.clip(np.floor(b[:, 1] + 0.2 * h), 0, h_img)).astype(int)
        y1 = np.nan_to_num(np.clip(np.ceil(b[:, 1] + 0.9 * h), 0, h_img)).astype(int)
    for i in range(len(b)):
        if x1[i] - x0[i] < 2 or y1[i] - y0[i] < 2 or not finite[i]:
            continue
        mask = np.full((y1[i] - y0[i], x1[i] - x0[i]), 255, np.uint8)
        for j in np.flatnonzero(finite & (b[:, 3] > b[i, 3])):  # nearer people occlude
            xa = int(max(x0[i], math.floor(b[j, 0]))) - x0[i]
            xb = int(min(x1[i], math.ceil(b[j, 2]))) - x0[i]
            ya = int(max(y0[i], math.floor(b[j, 1]))) - y0[i]
            yb = int(min(y1[i], math.ceil(b[j, 3]))) - y0[i]
            if xb > xa and yb > ya:
                mask[ya:yb, xa:xb] = 0
        if int(np.count_nonzero(mask)) < config.min_pixels:
            continue
        hsv = cv2.cvtColor(np.ascontiguousarray(image[y0[i]:y1[i], x0[i]:x1[i]]),
                           cv2.COLOR_BGR2HSV)
        hist = cv2.calcHist([hsv], [0, 1, 2], mask, bins,
                            [0, 180, 0, 256, 0, 256]).ravel()
        out[i] = hist / max(float(hist.sum()), 1e-12)
    return out


def row_histograms(tracklets: Tracklets, images: Iterable[tuple[int, np.ndarray]],
                   config: AppearanceConfig = AppearanceConfig()) -> np.ndarray:
    """Body histograms of every tracklet row (:func:`body_histograms` per frame).

    Args:
        tracklets: Tracked people.
        images: ``(frame, BGR image)`` pairs, any order.
        config: Bins, least pixel count.

    Returns:
        (N, D) histograms, NaN rows where no image came or none was usable.
    """
    order = np.argsort(tracklets.frame, kind="stable")
    f_sorted = tracklets.frame[order]
    hist = np.full((len(tracklets), int(np.prod(config.hist_bins))), np.nan, np.float32)
    for f, img in images:
        lo, hi = np.searchsorted(f_sorted, [int(f), int(f) + 1])
        if hi > lo:
            sel = order[lo:hi]
            hist[sel] = body_histograms(img, tracklets.xyxy[sel], config)
    return hist


def appearance_check(identities: Identities, tracklets: Tracklets, hist: np.ndarray,
                     config: AppearanceConfig = AppearanceConfig(),
                     causal: bool = False) -> Identities:
    """Mask revealed rows whose look departs from their track's.

    Per track, a revealed row's look (the mean histogram of its row and the
    ``check_window_rows`` rows of the track before it and, unless ``causal``, after it)
    is compared with the track's reference: the mean histogram of its revealed rows
    that, on their own, lie within ``check_threshold`` of the mean of all of them (the
    plain mean where none does; ``causal``: of those before it that passed the check, on
    their own as well as in their window). Beyond ``check_threshold`` the row is masked
    (``mask_reason`` ``appearance_changed``). Rows without a histogram are left as they
    are unless their window has one; nothing masked is revealed.

    Args:
        identities: The matcher's decisions, one row per tracklet row.
        tracklets: The tracklets they were made from (same rows, same order).
        hist: (N, D) row histograms (:func:`row_histograms`).
        config: Threshold and window.
        causal: Online: look only at rows up to each row (every decision stays made from
            data up to its frame).

    Returns:
        The identities with those rows masked.
    """
    if len(identities) != len(tracklets) or not (
            np.array_equal(identities.frame, tracklets.frame)
            and np.array_equal(identities.track_id, tracklets.track_id)):
        raise ValueError("identities and tracklets must have the same rows in the same order")
    rev = identities.revealed
    if not rev.any():
        return identities
    w = int(config.check_window_rows)
    ok = np.isfinite(hist).all(1)
    masked = np.zeros(len(identities), bool)
    order = np.lexsort((tracklets.t_s, tracklets.track_id))
    tid_sorted = tracklets.track_id[order]
    bounds = np.flatnonzero(np.diff(tid_sorted)) + 1
    for rows in np.split(order, bounds):
        r_rev = rev[rows]
        if not r_rev.any():
            continue
        good = ok[rows]
        h = np.where(good[:, None], hist[rows], 0.0).astype(float)
        c = np.vstack([np.zeros(h.shape[1]), np.cumsum(h, 0)])
        n = np.concatenate([[0], np.cumsum(good)])
        m = len(rows)
        idx = np.arange(m)
        lo = np.clip(idx - w, 0, m)
        hi = idx + 1 if causal else np.clip(idx + w + 1, 0, m)
        look = (c[hi] - c[lo]) / np.maximum(n[hi] - n[lo], 1)[:, None]
        seen = n[hi] - n[lo] > 0
        thr = float(config.check_threshold)
        if causal:
            # the reference grows with the rows kept so far, in time order
            ref_sum, ref_n = np.zeros(h.shape[1]), 0
            for i in np.flatnonzero(r_rev):
                if ref_n and seen[i] and bhattacharyya(look[i], ref_sum / ref_n) > thr:
                    masked[rows[i]] = True
                elif good[i] and (ref_n == 0 or bhattacharyya(h[i], ref_sum / ref_n) <= thr):
                    ref_sum += h[i]  # only rows that look like it on their own
                    ref_n += 1
            continue
        ref_ok = r_rev & good
        if not ref_ok.any():
            continue
        ref = h[ref_ok].mean(0)
        # the rows that look like the mean on their own make the reference (a minority
        # of another person's rows would draw the mean towards them)
        like = ref_ok & (bhattacharyya(h, ref) <= thr)
        if like.any():
            ref = h[like].mean(0)
        masked[rows[r_rev & seen & (bhattacharyya(look, ref) > thr)]] = True
    if not masked.any():
        return identities
    tag = identities.tag_id.copy()
    tag[masked] = ""
    conf = np.where(masked, 0.0, identities.confidence)
    extra = dict(identities.extra)
    if "mask_reason" in extra:
        reason = np.asarray(extra["mask_reason"], dtype=object).copy()
        reason[masked] = APPEARANCE_REASON
        extra["mask_reason"] = reason
    return replace(identities, tag_id=tag, confidence=conf, extra=extra)
