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
frames; the background learns at ``alpha``.

**Start-up.**  The model starts as the first frame, so a vehicle in it is taken for road,
and where it stood it would leave a ghost that, being foreground, fades only at the slow
rate.  The first ``bootstrap`` (64) frames are therefore sampled sparsely: up to
``samples`` (15) of them, every frame at first, every second one once 15 are held (every
other one dropped), then every fourth, so that the sample spans every frame so far.  At
each sample from the fifth on, a foreground pixel is a ghost pixel where the per-channel
median of its samples is agreed with by at least half of them (within the pixel's
threshold) and the model is not; the ghost pixels of a blob (8-connected, of that frame's
mask) take the median when they are at least 80 % of it: a robust background of the
frames so far, in which an object seen in fewer than half of them is not.  (Pixel by pixel
a vehicle driving in over the frames sampled looks the same; as a blob it is at most half
ghost pixels, its front having arrived later.)  Only foreground pixels are read, so it
costs little; after ``bootstrap`` frames the sample is dropped.  An object that stands
through more than half of the first frames stays in the model, as it would in MOG2's; where
it leaves, its ghost fades at the slow rate.  A ghost that the tracker takes for the vehicle
that left it (their blobs merged, then the track stayed with the ghost) is then held as a
standing vehicle (the detector's road image, from the first frame, still shows the vehicle
there) and stays.

With ``shadows`` a foreground pixel darker than the mean by a brightness ratio ``r`` in ``[shadow_ratio, 1)`` (channel sums) whose
colour is that of the mean scaled by ``r`` (every channel within the pixel's threshold)
is marked shadow (127), as MOG2 marks it; foreground is 255, background 0.

The per-frame test is in 8-bit (one absolute difference, the channel maximum, one
comparison against a threshold image); the float model, its 8-bit copy and the
threshold image are learned every ``update_every``-th frame (2; the rate compounded over
the frames between; every frame over the first 16).  MOG2 with three mixtures costs
4.3 ms a 640x480 frame on one core; with this model the whole ingest runs 2.1x as many
frames a second, 272 / 243 against MOG2's 127 / 117 (the short / long clip of
``bench/video.py --variant mog2='{"subtractor": "mog2"}' --options
'{"subtractor": "running"}'``, CPU time, load 7-9).
"""

from __future__ import annotations

import numpy as np

__all__ = ["RunningBackground"]


class RunningBackground:
    """Running mean and spread per pixel; :meth:`apply` returns MOG2's mask convention."""

    def __init__(self, history: int = 500, deviations: float = 4.0, noise_floor: float = 15.0,
                 foreground_rate: float = 0.1, shadows: bool = True, shadow_ratio: float = 0.5,
                 initial_spread: float = 4.0, update_every: int = 2, bootstrap: int = 64, samples: int = 15):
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
        self.k_samples = max(3, int(samples)) | 1  # odd: the median is one of them
        self.bootstrap = int(bootstrap)
        self.samples: list | None = [] if self.bootstrap >= self.k_samples - 1 else None
        self.stride = 1

    def _start(self, img: np.ndarray) -> np.ndarray:
        self.mu = img.astype(np.float32)
        self.bg8 = img.copy()
        h, w = img.shape[:2]
        self.spread = np.full((h, w), self.spread0, np.float32)
        self.thr = np.empty((h, w), np.uint8)
        self._threshold()
        self.n = 1
        self.repaired = 0  # pixels the start-up sample repaired (for inspection)
        self.chan = [np.empty((h, w), np.uint8) for _ in range(img.shape[2])]
        self.s = np.empty((h, w), np.uint8)
        return np.zeros((h, w), np.uint8)

    def _threshold(self) -> None:
        cv2 = self.cv2
        cv2.convertScaleAbs(self.spread, self.thr, alpha=self.k)
        cv2.max(self.thr, self.floor, self.thr)

    def apply(self, img: np.ndarray) -> np.ndarray:
        """Foreground mask of ``img`` (uint8, (h, w, 3) BGR, the same size every call), and learn it."""
        if self.mu is None:
            fg = self._start(img)
        else:
            fg = self._apply(img)
        if self.samples is not None:
            self._sample(img, fg)
        return fg

    def _sample(self, img: np.ndarray, fg: np.ndarray) -> None:
        """The start-up sample (see the module docstring): ``img`` is the ``n``-th frame."""
        if (self.n - 1) % self.stride:
            return
        self.samples.append(img.copy())
        if len(self.samples) >= 5:
            self._repair(fg)
        if len(self.samples) == self.k_samples:
            self.samples = self.samples[::2]
            self.stride *= 2
            if self.stride * (self.k_samples - 1) > self.bootstrap:
                self.samples = None

    def _repair(self, fg: np.ndarray) -> None:
        """Foreground pixels of blobs of ``fg`` that are mostly (80 %) ghost pixels take the
        median of their samples (see the module docstring)."""
        cv2 = self.cv2
        n, labels = cv2.connectedComponents(fg, connectivity=8)
        if n < 2:
            return
        pts = cv2.findNonZero(fg).reshape(-1, 2)
        u, v = pts[:, 0], pts[:, 1]
        x = np.stack([s[v, u] for s in self.samples])  # (k, m, 3)
        k = x.shape[0] // 2
        med = np.partition(x, k, axis=0)[k]
        thr = self.thr[v, u]
        agree = (np.abs(x.astype(np.int16) - med).max(axis=2) <= thr).sum(axis=0)
        bad = (2 * agree >= x.shape[0]) & (np.abs(self.mu[v, u] - med).max(axis=1) > thr)
        lab = labels[v, u]
        share = np.bincount(lab, bad, n) / np.maximum(np.bincount(lab, None, n), 1)
        bad &= share[lab] >= 0.8
        if bad.any():
            u, v = u[bad], v[bad]
            self.mu[v, u] = med[bad]
            self.bg8[v, u] = med[bad]
            self.repaired += int(bad.sum())

    def _apply(self, img: np.ndarray) -> np.ndarray:
        cv2 = self.cv2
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
        # gathers by flat index and channel columns: a third of the time of 2-d fancy
        # indexing and reductions over the (m, 3) arrays' short axis (the same values)
        at = (v + y0).astype(np.intp) * img.shape[1] + (u + x0)
        x = img.reshape(-1, 3).take(at, axis=0).astype(np.float32)
        if mu_box.flags.c_contiguous:
            m = mu_box.reshape(-1, 3).take(v.astype(np.intp) * mu_box.shape[1] + u, axis=0)
        else:
            m = mu_box[v, u]
        r = (x[:, 0] + x[:, 1] + x[:, 2]) / np.maximum(m[:, 0] + m[:, 1] + m[:, 2], 1.0)
        m *= r[:, None]
        m -= x
        np.abs(m, out=m)
        d = np.maximum(np.maximum(m[:, 0], m[:, 1]), m[:, 2])
        sh = (r >= self.shadow_ratio) & (r < 1.0) & (d <= self.thr.reshape(-1).take(at))
        fb[v[sh], u[sh]] = 127
