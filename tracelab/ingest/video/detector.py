"""Background subtraction, morphology and blob filtering for one video (see
:mod:`tracelab.ingest.video`)."""

from __future__ import annotations

import math

import numpy as np

from tracelab.ingest.video.background import RunningBackground

__all__ = ["Detector", "Exposure", "sample_quantiles", "components", "part_at", "opened"]

_Q_FRAC = np.array([20.0, 50.0, 80.0]) / 100


def sample_quantiles(s: np.ndarray, mask: np.ndarray | None) -> np.ndarray | None:
    """Per-channel 20/50/80 % quantiles of an (h, w, c) uint8 sample (where ``mask`` is
    non-zero), (3, c): exactly ``np.percentile(samples, (20, 50, 80), axis=0)`` (linear
    interpolation between order statistics), read off the channels' histograms instead of
    sorting the samples (``None``: no sample pixel)."""
    import cv2  # lazy: OpenCV is heavy and only needed for video

    s = np.ascontiguousarray(s)
    c = s.shape[2]
    hist = np.stack([cv2.calcHist([s], [k], mask, [256], [0, 256]).ravel() for k in range(c)])
    cum = np.cumsum(hist.astype(np.int64).ravel())  # counts <= v; channel k adds k * n
    n = int(cum[255])  # samples per channel
    if n == 0:
        return None
    virt = (n - 1) * _Q_FRAC
    lo = np.floor(virt)
    g = (virt - lo)[:, None]
    lo = lo.astype(np.int64)
    ranks = np.concatenate([lo, np.minimum(lo + 1, n - 1)])[:, None] + np.arange(c) * n
    v = (np.searchsorted(cum, ranks, side="right") - np.arange(c) * 256).astype(np.float64)
    a, b = v[:3], v[3:]
    d = b - a
    # numpy's lerp: from below under one half, from above at or past it
    return np.where(g >= 0.5, b - d * (1 - g), a + d * g)


def components(fg: np.ndarray):
    """8-connected components of a mask: ``(n, labels, (x0, y0), stats, centroids)``,
    labelled on the bounding box of the foreground only (``labels`` covers the frame
    from ``(x0, y0)``; stats and centroids are in frame pixels).

    Grana's block-based labelling (the same labels, raster order, stats and centroids as
    the default algorithm, about 4x faster: 3.3 -> 0.8 ms a 640x480 frame) run on the
    crop, whose origin is even so that its 2x2 blocks lie on the frame's grid: then the
    labels come in the same order as on the whole frame, and the centroids, sums of
    pixel coordinates over areas, are recomputed from the crop's exactly (the sums are
    integers), so everything equals the whole frame's labelling bit for bit."""
    import cv2  # lazy: OpenCV is heavy and only needed for video

    x0, y0, w, h = cv2.boundingRect(fg)
    if w == 0:
        return 1, np.zeros((0, 0), np.int32), (0, 0), np.zeros((1, 5), np.int32), np.zeros((1, 2))
    w, h, x0, y0 = w + (x0 & 1), h + (y0 & 1), x0 & ~1, y0 & ~1
    n, labels, stats, cents = cv2.connectedComponentsWithStatsWithAlgorithm(
        fg[y0:y0 + h, x0:x0 + w], 8, cv2.CV_32S, cv2.CCL_GRANA)
    if x0 or y0:
        a = stats[:, cv2.CC_STAT_AREA, None].astype(np.float64)
        cents = (np.round(cents * a) + a * (x0, y0)) / np.maximum(a, 1.0)
        stats[:, 0] += x0
        stats[:, 1] += y0
    return n, labels, (x0, y0), stats, cents


def part_at(d: np.ndarray, p, kernel: np.ndarray) -> np.ndarray:
    """The part of the boolean mask ``d`` at pixel ``p`` (u, v; clipped to the mask), or
    nearest to it: the 8-connected component of ``d`` closed with ``kernel`` (so that the
    pieces of one vehicle stay together), and ``d``'s pixels in it."""
    import cv2  # lazy: OpenCV is heavy and only needed for video

    k, lab = cv2.connectedComponents(cv2.morphologyEx(d.view(np.uint8), cv2.MORPH_CLOSE, kernel), connectivity=8)
    if k <= 2:  # one part (or none)
        return d
    h, w = d.shape
    pu, pv = min(max(int(round(p[0])), 0), w - 1), min(max(int(round(p[1])), 0), h - 1)
    keep = int(lab[pv, pu])
    if keep == 0:
        vv, uu = np.nonzero(lab)
        i = int(np.argmin((uu - pu) ** 2 + (vv - pv) ** 2))
        keep = int(lab[vv[i], uu[i]])
    return d & (lab == keep)


def opened(m: np.ndarray, k_open, roi):
    """Foreground of a subtractor's mask ``m`` (shadows out, in the ``roi`` mask if any),
    opened with ``k_open`` (if any), and its bounding box.  Computed on the box of ``m``'s
    non-zero pixels and a margin of the opening's radius: beyond it ``m`` is zero, so that
    the erosion there is zero on either count and the dilation reaches no further (the
    same mask bit for bit)."""
    import cv2  # lazy: OpenCV is heavy and only needed for video

    h, w = m.shape
    bx, by, bw, bh = cv2.boundingRect(m)
    r = k_open.shape[0] // 2 if k_open is not None else 0
    x0, y0, x1, y1 = max(bx - r, 0), max(by - r, 0), min(bx + bw + r, w), min(by + bh + r, h)
    whole = (x1 - x0) * (y1 - y0) > 0.7 * m.size
    if whole:
        x0, y0, x1, y1 = 0, 0, w, h
    _, f = cv2.threshold(m[y0:y1, x0:x1], 254, 255, cv2.THRESH_BINARY)  # shadows (127) are not foreground
    if roi is not None:
        f = cv2.bitwise_and(f, roi[y0:y1, x0:x1])
    if k_open is not None and bw:
        f = cv2.morphologyEx(f, cv2.MORPH_OPEN, k_open)
    bx, by, bw, bh = cv2.boundingRect(f)
    if whole:
        return f, (bx, by, bw, bh)
    fg = np.zeros_like(m)
    fg[y0:y1, x0:x1] = f
    return fg, (bx + x0, by + y0, bw, bh)


class Exposure:
    """Exposure normalisation: every frame's per-channel 20/50/80 % quantiles (of the
    subsample ``sub``, inside ``sub_mask``) mapped affinely onto the first frame's."""

    def __init__(self, sub, sub_mask, size: tuple[int, int], planar: bool):
        import cv2  # lazy: OpenCV is heavy and only needed for video

        self.cv2 = cv2
        self.sub, self.sub_mask = sub, sub_mask
        self.ref_q: np.ndarray | None = None
        self.ramp = np.arange(256, dtype=np.float64)[:, None]
        self.normalised = None
        if planar:
            w, h = size
            self.normalised = np.empty((h, w, 3), np.uint8)
            self.affine = np.zeros((3, 4))

    def normalise(self, img: np.ndarray) -> np.ndarray:
        q = sample_quantiles(img[self.sub], self.sub_mask)
        if q is None:  # the ROI holds no pixel of the subsample: nothing to normalise against
            return img
        if self.ref_q is None:
            self.ref_q = q
            return img
        gain = (self.ref_q[2] - self.ref_q[0]) / np.maximum(q[2] - q[0], 1.0)
        gain = np.clip(gain, 0.25, 4.0)
        off = self.ref_q[1] - gain * q[1]
        if self.normalised is not None:
            # the same map per channel, rounded (the table truncates), in one pass of a
            # diagonal colour transform: 0.2 against 0.79 ms a 640x480 frame for the table's
            # LUT (0.37 split into planes, three cv2.addWeighted and merged, whose values it
            # equals); kept to the running model so that MOG2 and KNN see the frames they always saw
            a = self.affine
            a[(0, 1, 2), (0, 1, 2)] = gain
            a[:, 3] = off
            return self.cv2.transform(img, a, self.normalised)
        lut = np.clip(self.ramp * gain[None, :] + off[None, :], 0, 255).astype(np.uint8)
        return self.cv2.LUT(img, lut.reshape(256, 1, -1))


class Detector:
    """Background subtraction, morphology and blob filtering for one video."""

    def __init__(self, size: tuple[int, int], o: dict, roi: np.ndarray | None):
        # lazy: OpenCV is heavy and only needed for video
        import cv2

        self.cv2 = cv2
        w, h = size
        self.scale = min(1.0, int(o["max_width"]) / w)
        self.pw, self.ph = max(1, round(w * self.scale)), max(1, round(h * self.scale))
        # per axis, as cv2.resize maps them (the rounded size may differ from w * scale a little)
        self.sxy = np.array([self.pw / w, self.ph / h])
        diag = math.hypot(self.pw, self.ph)
        area = self.pw * self.ph
        self.min_area = o["min_area"] * area
        self.max_area = o["max_area"] * area
        self.max_aspect = float(o["max_aspect"])
        self.min_fill = float(o["min_fill"])
        self.split_growth = float(o["split_growth"])
        self.stand_speed = float(o["stand_speed"]) * diag  # processing px / s
        self.hold = bool(o["hold_standing"])
        self.bg_img: np.ndarray | None = None
        self.shadow_join = bool(o["shadow_join"]) and bool(o["shadows"])
        # odd sizes: even kernels shift the mask (and every centroid) by half a pixel per pass
        k_open = max(1, int(round(o["open_size"] * diag))) | 1
        k_close = max(1, int(round(o["close_size"] * diag))) | 1
        self.k_open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k_open, k_open)) if k_open > 1 else None
        # a square closing is separable (an order of magnitude faster than an ellipse)
        self.k_close = cv2.getStructuringElement(cv2.MORPH_RECT, (k_close, k_close)) if k_close > 1 else None
        if o["subtractor"] == "mog2":
            vt = 25.0 if o["var_threshold"] is None else float(o["var_threshold"])
            self.bg = cv2.createBackgroundSubtractorMOG2(int(o["history"]), vt, bool(o["shadows"]))
            self.bg.setBackgroundRatio(float(o["background_ratio"]))
            self.bg.setNMixtures(int(o["mixtures"]))
        elif o["subtractor"] == "running":
            self.bg = RunningBackground(int(o["history"]), float(o["deviations"]), float(o["noise_floor"]),
                                        float(o["foreground_rate"]), bool(o["shadows"]))
        else:
            vt = 400.0 if o["var_threshold"] is None else float(o["var_threshold"])
            self.bg = cv2.createBackgroundSubtractorKNN(int(o["history"]), vt, bool(o["shadows"]))
        self.roi = None
        if roi is not None:
            self.roi = roi if self.scale == 1.0 else cv2.resize(roi, (self.pw, self.ph), interpolation=cv2.INTER_NEAREST)
        self.normalize = bool(o["normalize_exposure"])
        step = max(1, int(round(min(self.pw, self.ph) / 60)))
        self.sub = (slice(None, None, step), slice(None, None, step))
        self.sub_mask = None if self.roi is None else np.ascontiguousarray(self.roi[self.sub])
        self.exposure = Exposure(self.sub, self.sub_mask, (self.pw, self.ph), o["subtractor"] == "running")

    def _normalise(self, img: np.ndarray) -> np.ndarray:
        return self.exposure.normalise(img)

    def _standing(self, tracks) -> list:
        """Boxes (processing px, int) and last blob areas of standing tracked vehicles."""
        if not self.hold or tracks is None or len(tracks) < 4 or len(tracks[0]) == 0:
            return []
        pos, areas, boxes, speed = tracks[:4]
        pos = self.to_processing(np.asarray(pos, dtype=np.float64))
        out = []
        s = self.scale
        sx, sy = self.sxy
        for j in np.flatnonzero(speed * s < self.stand_speed):
            # the last box and a margin of one original pixel, in processing pixels (a margin
            # of one processing pixel was two original ones at half the resolution: the box
            # then took in more of a vehicle passing by, and grew on it)
            x0, y0, x1, y1 = boxes[j]
            x0, y0 = max(int(np.floor((x0 - 1) * sx)), 0), max(int(np.floor((y0 - 1) * sy)), 0)
            x1, y1 = min(int(np.ceil((x1 + 1) * sx)), self.pw), min(int(np.ceil((y1 + 1) * sy)), self.ph)
            if x1 > x0 and y1 > y0:
                out.append(((x0, y0, x1, y1), areas[j] * sx * sy, pos[j]))
        return out

    def _held_detections(self, img, held) -> list:
        """A standing vehicle is still there if its box differs from the road image over at
        least half its last blob area; its detection is the centroid and box of those
        pixels (so that moving off shows as motion and ends the standing state).

        Of those pixels only the part at the vehicle's predicted position counts (the
        pixels joined by the closing, as blobs are; else the part nearest to it): a
        vehicle passing through the edge of the box would otherwise be taken into the
        standing one's detection, pull its centroid and grow its box."""
        out = []
        for (x0, y0, x1, y1), a, p in held:
            d = self.cv2.absdiff(img[y0:y1, x0:x1], self.bg_img[y0:y1, x0:x1]).max(axis=2) > 30
            n = int(np.count_nonzero(d))
            if n >= 0.5 * a and self.k_close is not None:
                d = part_at(d, (p[0] - x0, p[1] - y0), self.k_close)
                n = int(np.count_nonzero(d))
            if n >= 0.5 * a:
                vv, uu = np.nonzero(d)
                out.append((np.array([uu.mean() + x0, vv.mean() + y0]),
                            (uu.min() + x0, vv.min() + y0, uu.max() + x0 + 1, vv.max() + y0 + 1), n))
        return out

    def _mask(self, m: np.ndarray):
        """Foreground (shadows out, except shadow pixels next to foreground), opened and
        closed, and the road image's free pixels (neither foreground nor next to it).

        After the opening, everything lies within three closing radii of the opened
        foreground (the shadow join, the closing, the dilation of the free pixels), so it
        is computed on that box only: dilations see zeros beyond it as they would on the
        whole frame, and an erosion reaching past it only meets pixels that are
        background on either count (the same masks bit for bit)."""
        cv2 = self.cv2
        fg, (bx, by, bw, bh) = opened(m, self.k_open, self.roi)
        if self.k_close is None:
            return fg, cv2.bitwise_not(fg)
        if bw == 0:
            return fg, np.full_like(fg, 255)
        g = 3 * (self.k_close.shape[0] // 2) + 1
        x0, y0, x1, y1 = max(bx - g, 0), max(by - g, 0), min(bx + bw + g, fg.shape[1]), min(by + bh + g, fg.shape[0])
        whole = (x1 - x0) * (y1 - y0) > 0.7 * fg.size  # copying in and out would cost what the box saves
        if whole:
            x0, y0, x1, y1 = 0, 0, fg.shape[1], fg.shape[0]
        f = fg[y0:y1, x0:x1]
        if self.shadow_join:
            # dark parts of a vehicle (windscreen, roof glass) come out as "shadow": take
            # shadow pixels next to foreground into the blob, so they do not split it
            _, sh = cv2.threshold(m[y0:y1, x0:x1], 100, 255, cv2.THRESH_BINARY)  # foreground or shadow
            f = cv2.bitwise_or(f, cv2.bitwise_and(sh, cv2.dilate(f, self.k_close)))
        f = cv2.morphologyEx(f, cv2.MORPH_CLOSE, self.k_close)
        if whole:
            return f, cv2.bitwise_not(cv2.dilate(f, self.k_close))
        out = np.zeros_like(fg)
        out[y0:y1, x0:x1] = f
        free = np.full_like(fg, 255)
        free[y0:y1, x0:x1] = cv2.bitwise_not(cv2.dilate(f, self.k_close))
        return out, free

    def __call__(self, frame: np.ndarray, predictions: np.ndarray | None = None):
        """Blobs of one frame: centroids (n, 2), boxes (n, 4), areas (n,) in original pixels.

        ``predictions``: ``(positions (k, 2), last blob areas (k,))`` of tracked vehicles
        (original pixels).  A blob that contains two or more predicted positions and is
        larger than ``split_growth`` times the largest of those vehicles' last blobs is one
        that vehicles merged into (a queue, vehicles passing close): its pixels are split
        by nearest prediction.  (The growth test keeps a spurious track that sits on a
        fragment of a vehicle from cutting that vehicle in two.)
        """
        cv2 = self.cv2
        img = frame if self.scale == 1.0 else cv2.resize(frame, (self.pw, self.ph), interpolation=cv2.INTER_AREA)
        if self.normalize:
            img = self._normalise(img)
        # standing vehicles: the model must not learn them (they would fade into the
        # background); their boxes are fed from the last road image instead, and their
        # presence is checked against it below
        held = self._standing(predictions)
        if self.bg_img is None:
            self.bg_img = img.copy()
        img_in = img
        if held:
            img_in = img.copy()
            for (x0, y0, x1, y1), _, _ in held:
                img_in[y0:y1, x0:x1] = self.bg_img[y0:y1, x0:x1]
        m = self.bg.apply(img_in)
        fg, free = self._mask(m)
        self.last_mask = fg  # for inspection (the array of this frame, not a copy)
        held_out = self._held_detections(img, held)
        for (x0, y0, x1, y1), _, _ in held:
            free[y0:y1, x0:x1] = 0
        cv2.copyTo(img, free, self.bg_img)
        n, labels, (lx, ly), stats, cents = components(fg)
        inside: dict[int, list] = {}
        prev_area: dict[int, float] = {}
        if predictions is not None and len(predictions[0]) >= 2 and n > 1:
            pp = self.to_processing(np.asarray(predictions[0], dtype=np.float64))
            pa = np.asarray(predictions[1], dtype=np.float64) * self.scale ** 2
            pi = np.round(pp).astype(np.int64) - (lx, ly)  # in the labelled crop
            ok = (pi[:, 0] >= 0) & (pi[:, 0] < labels.shape[1]) & (pi[:, 1] >= 0) & (pi[:, 1] < labels.shape[0])
            for j in np.flatnonzero(ok):
                lab = int(labels[pi[j, 1], pi[j, 0]])
                if lab:
                    inside.setdefault(lab, []).append(pp[j])
                    prev_area[lab] = max(prev_area.get(lab, 0.0), float(pa[j]))
        out_c, out_b, out_a = [], [], []
        for k in range(1, n):
            a = stats[k, cv2.CC_STAT_AREA]
            if a < self.min_area:
                continue
            x, y, w, h = stats[k, :4]
            preds = inside.get(k, [])
            if len(preds) >= 2 and a > self.split_growth * prev_area[k]:  # merged: split by nearest prediction
                pts = np.argwhere(labels[y - ly:y - ly + h, x - lx:x - lx + w] == k)[:, ::-1].astype(np.float64) + (x, y)
                pr = np.asarray(preds)
                d2 = ((pts[:, None, :] - pr[None, :, :]) ** 2).sum(-1)
                part = d2.argmin(1)
                for j in range(pr.shape[0]):
                    q = pts[part == j]
                    if q.shape[0] < self.min_area / 2:
                        continue
                    lo, hi = q.min(0), q.max(0) + 1
                    out_c.append(q.mean(0))
                    out_b.append((lo[0], lo[1], hi[0], hi[1]))
                    out_a.append(q.shape[0])
                continue
            if a > self.max_area:
                continue
            sub = (labels[y - ly:y - ly + h, x - lx:x - lx + w] == k).astype(np.uint8)
            (_, _), (rw, rh), _ = cv2.minAreaRect(cv2.findNonZero(sub))
            rw, rh = max(rw, 1.0), max(rh, 1.0)
            if max(rw, rh) / min(rw, rh) > self.max_aspect or a / (rw * rh) < self.min_fill:
                continue
            out_c.append(cents[k])
            out_b.append((x, y, x + w, y + h))
            out_a.append(a)
        for c, b, a in held_out:
            out_c.append(c)
            out_b.append(b)
            out_a.append(a)
        if not out_c:
            return np.empty((0, 2)), np.empty((0, 4)), np.empty(0)
        if self.scale == 1.0:
            return np.asarray(out_c, np.float64), np.asarray(out_b, np.float64), np.asarray(out_a, np.float64)
        inv = 1.0 / self.sxy
        return (self.to_original(np.asarray(out_c, np.float64)), np.asarray(out_b, np.float64) * np.tile(inv, 2),
                np.asarray(out_a, np.float64) * inv[0] * inv[1])

    def to_original(self, p: np.ndarray) -> np.ndarray:
        """Pixel positions (u, v) of the processing frame in the original's pixels: pixel
        ``i`` covers ``[i / s, (i + 1) / s)`` of the original (``s`` = processing / original
        size per axis, as ``cv2.resize`` maps them), its centre is the original's
        ``(i + 0.5) / s - 0.5`` (``i / s`` was ``(1 / s - 1) / 2`` px off: 0.5 px at half
        the resolution).  Box edges are edges: ``x / s``."""
        if self.scale == 1.0:
            return p
        return (p + 0.5) / self.sxy - 0.5

    def to_processing(self, p: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`to_original`: original pixel positions in processing pixels."""
        if self.scale == 1.0:
            return p
        return (p + 0.5) * self.sxy - 0.5
