"""A per-pixel running-mean background model (``subtractor="running"``), cheaper than MOG2.

Per pixel the model holds the mean colour ``mu`` (float32, per channel) and the mean
absolute deviation ``spread`` (float32) of the largest channel difference
``s = max_c |frame_c - mu_c|``, both exponential running means with rate
``alpha = 1 / history`` (``1 / n`` at the ``n``-th frame while that is larger: the plain
average of the frames so far, so that the model settles within a few frames).  A pixel is foreground when

    s > max(deviations * spread, noise_floor)

(for Gaussian noise of sd ``sigma`` per channel, ``spread`` is about ``1.4 sigma``).
Foreground pixels are learned at ``foreground_rate / history`` (the spread not at all), so
a vehicle that waits is taken into the background slowly instead of within ``history``
frames; the background learns at ``alpha``.  Known weakness: a vehicle standing in the
first frames is taken into the mean, and where it stood it leaves a ghost that, being
foreground, fades at the slow rate (MOG2's mixture forgets it sooner).

With ``shadows`` a foreground pixel darker than the mean by a brightness ratio ``r`` in ``[shadow_ratio, 1)`` (channel sums) whose
colour is that of the mean scaled by ``r`` (every channel within the pixel's threshold)
is marked shadow (127), as MOG2 marks it; foreground is 255, background 0.

The per-frame test is in 8-bit (one absolute difference, the channel maximum, one
comparison against a threshold image); the float model, its 8-bit copy and the
threshold image are learned every ``update_every``-th frame (2; the rate compounded over
the frames between; every frame over the first 16).  MOG2 with three mixtures costs
4.3 ms a 640x480 frame on one core; with this model the whole ingest runs 1.7-1.8x as
many frames a second (``bench/video.py --variant running='{"subtractor": "running"}'``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["RunningBackground"]


class RunningBackground:
    """Running mean and spread per pixel; :meth:`apply` returns MOG2's mask convention."""

    def __init__(self, history: int = 500, deviations: float = 4.0, noise_floor: float = 15.0,
                 foreground_rate: float = 0.1, shadows: bool = True, shadow_ratio: float = 0.5,
                 initial_spread: float = 4.0, update_every: int = 2):
        # lazy: OpenCV is heavy and only needed for video
        import cv2

        self.cv2 = cv2
        self.history = max(1, int(history))
        self.k = float(deviations)
        self.floor = float(noise_floor)
        self.fg_rate = float(foreground_rate)
        self.shadows = bool(shadows)
        self.shadow_ratio = float(shadow_ratio)
        self.spread0 = float(initial_spread)
        self.every = max(1, int(update_every))
        self.n = 0
        self.mu: np.ndarray | None = None

    def _start(self, img: np.ndarray) -> np.ndarray:
        self.mu = img.astype(np.float32)
        self.bg8 = img.copy()
        h, w = img.shape[:2]
        self.spread = np.full((h, w), self.spread0, np.float32)
        self.thr = np.empty((h, w), np.uint8)
        self._threshold()
        self.n = 1
        self.chan = [np.empty((h, w), np.uint8) for _ in range(img.shape[2])]
        self.s = np.empty((h, w), np.uint8)
        return np.zeros((h, w), np.uint8)

    def _threshold(self) -> None:
        cv2 = self.cv2
        cv2.convertScaleAbs(self.spread, self.thr, alpha=self.k)
        cv2.max(self.thr, self.floor, self.thr)

    def apply(self, img: np.ndarray) -> np.ndarray:
        """Foreground mask of ``img`` (uint8, (h, w, 3) BGR, the same size every call), and learn it."""
        cv2 = self.cv2
        if self.mu is None:
            return self._start(img)
        cv2.split(cv2.absdiff(img, self.bg8), self.chan)
        s = cv2.max(self.chan[0], self.chan[1], self.s)
        for c in self.chan[2:]:
            cv2.max(s, c, s)
        fg = cv2.compare(s, self.thr, cv2.CMP_GT)
        self.n += 1
        learn = self.n % self.every == 0 or self.n <= self.every * 8
        bx, by, bw, bh = cv2.boundingRect(fg)
        if not learn:
            if self.shadows and bw:
                box = (slice(by, by + bh), slice(bx, bx + bw))
                self._mark_shadows(img, fg[box], (bx, by), self.mu[box])
            return fg
        # the rate of one frame compounded over the frames since the last update
        k = 1 if self.n <= self.every * 8 else self.every
        a_bg = max(1.0 / self.history, 1.0 / self.n)
        alpha, a_fg = 1.0 - (1.0 - a_bg) ** k, 1.0 - (1.0 - self.fg_rate / self.history) ** k
        if not bw:
            cv2.accumulateWeighted(img, self.mu, alpha)
            cv2.accumulateWeighted(s, self.spread, alpha)
        else:
            box = (slice(by, by + bh), slice(bx, bx + bw))
            fb = fg[box]
            free = cv2.bitwise_not(fg)
            kept = self.mu[box].copy()  # foreground: put back, then learned at a_fg
            cv2.accumulateWeighted(s, self.spread, alpha, mask=free)
            if self.shadows:
                self._mark_shadows(img, fb, (bx, by), kept)
            cv2.accumulateWeighted(img, self.mu, alpha)
            cv2.copyTo(kept, fb, self.mu[box])
            if a_fg > 0:
                cv2.accumulateWeighted(img[box], self.mu[box], a_fg, mask=fb)
        cv2.convertScaleAbs(self.mu, self.bg8)
        self._threshold()
        return fg

    def _mark_shadows(self, img, fb, origin, mu_box) -> None:
        """Foreground pixels of ``fb`` (the foreground in a box of the frame from
        ``origin``) that are the mean colour ``mu_box`` darkened: set to 127."""
        pts = self.cv2.findNonZero(fb)
        if pts is None:
            return
        pts = pts.reshape(-1, 2)
        u, v = pts[:, 0], pts[:, 1]
        x0, y0 = origin
        x = img[v + y0, u + x0].astype(np.float32)
        m = mu_box[v, u]
        r = x.sum(axis=1) / np.maximum(m.sum(axis=1), 1.0)
        m *= r[:, None]
        m -= x
        np.abs(m, out=m)
        sh = (r >= self.shadow_ratio) & (r < 1.0) & (m.max(axis=1) <= self.thr[v + y0, u + x0])
        fb[v[sh], u[sh]] = 127
