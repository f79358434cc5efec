"""Needle segmentation, ordered track and sub-pixel tip in image pixels.

All coordinates are image px (u right, v down; pixel centres at integer coordinates).
Given a reference frame taken before insertion and a current frame:

1. both to grey; the current frame's slow illumination change is removed by a gain field
   (ratio of area-downsampled frames, median-filtered, bilinearly upsampled);
2. difference ``d = gain * reference - current`` (the needle is dark, so d > 0 on it),
   Gaussian smoothing, threshold at ``threshold_sigmas`` robust noise sigmas, 3x3 closing;
3. the connected part touching the port is flood-filled; blobs elsewhere are ignored;
4. the track is walked from the port into the tissue (corridor-limited steps on the
   component's pixels; a short gap straight ahead is bridged to the next mask component,
   but only if the needle goes on beyond it), then refined to sub-pixel centres by
   Gaussian-windowed centroids of cross-track profiles (samples without signal dropped);
5. the tip is the half-maximum point of the along-track profile beyond the track's end
   (unbiased for a blurred butt end), found with sub-pixel interpolation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from needlerig.errors import VisionError


@dataclass(frozen=True)
class DetectorParams:
    """Tuning of :class:`NeedleDetector`; lengths in px, levels in grey levels (0..255).

    smooth_sigma_px: Gaussian smoothing of the difference image; threshold_sigmas /
    min_threshold: the needle mask is ``d > max(k * robust noise sigma, min)``;
    gain_cell_px: cell size of the illumination gain field; port_radius_px: how far from
    the port the needle's mask must start; step_px / corridor_px / max_turn_deg: the
    track walk's step, half-width and largest turn per step; max_gap_px: longest gap in
    the mask bridged along the track; min_length_px: shorter tracks are "no needle";
    sample_spacing_px: spacing of the refined track samples; centroid_sigma_px /
    centroid_passes: Gaussian window and iterations of the cross-track centroid.
    grey: how a colour frame becomes grey: "luma" (OpenCV's BGR2GRAY) or "max" (the
    brightest channel: a dark neutral needle stays as dark against a red bead as against
    the gel, so the tip is not lost where the needle covers a bead; the noise is ~1.5x luma's).
    """

    smooth_sigma_px: float = 0.7
    threshold_sigmas: float = 5.0
    min_threshold: float = 4.0
    gain_cell_px: int = 16
    port_radius_px: float = 6.0
    step_px: float = 6.0
    corridor_px: float = 3.0
    max_turn_deg: float = 40.0
    min_length_px: float = 5.0
    max_gap_px: float = 6.0
    sample_spacing_px: float = 1.0
    centroid_sigma_px: float = 1.0
    centroid_passes: int = 3
    grey: str = "luma"
    #: with ``grey`` "max" on colour frames: a pixel whose red exceeds its green and blue by more
    #: than this (grey levels) is a bead, not needle (the needle is dark and neutral); beads that
    #: moved since the reference (pushed by the tip) leave no needle-like darkening (0: off)
    bead_redness: float = 60.0


@dataclass(frozen=True)
class NeedleDetection:
    """A detected needle in image px.

    ``track_px`` is the (N, 2) sub-pixel centreline ordered from the port to the tip (its
    last row is ``tip_px``); ``tip_direction`` the unit tangent at the tip; ``contrast``
    the needle's darkening and ``noise_sigma`` the smoothed difference noise (grey levels);
    ``confidence`` in [0, 1] combines contrast-to-noise and track continuity.
    """

    tip_px: tuple[float, float]
    track_px: np.ndarray = field(compare=False, repr=False)
    confidence: float
    tip_direction: tuple[float, float] = (0.0, 0.0)
    contrast: float = 0.0
    noise_sigma: float = 0.0
    length_px: float = 0.0


def to_gray(image: np.ndarray, what: str = "frame") -> np.ndarray:
    """BGR / BGRA / grey uint8 (or float) image -> float32 grey."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        raise VisionError(f"{what} is not an image array")
    if image.ndim == 3:
        if image.shape[2] == 1:
            image = image[:, :, 0]
        elif image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
        else:
            raise VisionError(f"{what} has {image.shape[2]} channels (expected 1, 3 or 4)")
    return image.astype(np.float32, copy=False)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > 0 else v


class NeedleDetector:
    """Detects the needle in frames against one reference frame (prepared once)."""

    def __init__(self, reference: np.ndarray, port_px: tuple[float, float], *,
                 into_tissue_px: tuple[float, float] = (0.0, 1.0),
                 params: DetectorParams = DetectorParams()) -> None:
        self.params = params
        if params.grey not in ("luma", "max"):
            raise VisionError(f"DetectorParams.grey must be 'luma' or 'max', got {params.grey!r}")
        self.ref = self._grey(reference, "reference")
        self._ref_red = self._red(reference)
        #: the needle over a bead darkens it less than it darkens the gel (its shading and its colour
        #: make the bead darker than the gel): a needle is opaque, so there its darkening is scaled by
        #: its coverage, (level - needle) / (reference - needle), in a zone a little larger than
        #: the reference's beads (a JPEG frame's colour is half resolution: it bleeds ~2 px)
        self._level = float(np.median(self.ref))
        self._bead_zone = None
        self._bead_gain = None
        #: luma: the darkening a bead causes per grey level of its redness (R - max(G, B)), read off
        #: the reference's beads; a bead that moved since (pushed by the tip) darkens the gel where it
        #: is now by about that much, which is taken off the darkening there (a needle is neutral)
        self._bead_dark_per_red = 0.0
        self._ref_redness = self._redness(reference) if self._ref_red is not None else None
        if self._ref_red is not None and self._ref_red.any():
            self._bead_zone = cv2.dilate(self._ref_red.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            if params.grey == "luma":
                red_amount = self._ref_redness[self._ref_red]
                dark = self._level - self.ref[self._ref_red]
                per_red = np.median(dark / np.maximum(red_amount, 1.0))
                self._bead_dark_per_red = float(np.clip(per_red, 0.0, 3.0))
            if params.grey == "max":  # the first pass's scaling, the needle's level taken as 0
                gain = self._level / np.maximum(self.ref[self._ref_red], 1.0)
                self._bead_gain = np.clip(gain, 1.0, 3.0).astype(np.float32)
        h, w = self.ref.shape
        u, v = float(port_px[0]), float(port_px[1])
        if not (math.isfinite(u) and math.isfinite(v)) or not (0 <= u <= w - 1 and 0 <= v <= h - 1):
            raise VisionError(f"port ({u:g}, {v:g}) px lies outside the {w}x{h} image")
        self.port = np.array([u, v])
        inward = np.asarray(into_tissue_px, dtype=float)
        if inward.shape != (2,) or not np.hypot(*inward) > 0:
            raise VisionError(f"into_tissue_px must be a non-zero 2-vector, got {into_tissue_px!r}")
        self.inward = _unit(inward)
        c = max(int(params.gain_cell_px), 1)
        self._small_size = (max(w // c, 1), max(h // c, 1))
        self._ref_small = np.maximum(cv2.resize(self.ref, self._small_size,
                                                interpolation=cv2.INTER_AREA), 1.0)

    def _red(self, image: np.ndarray) -> np.ndarray | None:
        """Pixels that are a bead's red (see ``bead_redness``), or None (off, or not a colour frame)."""
        if (not self.params.bead_redness > 0 or not isinstance(image, np.ndarray)
                or image.ndim != 3 or image.shape[2] < 3):
            return None
        return self._redness(image) > self.params.bead_redness

    @staticmethod
    def _redness(image: np.ndarray) -> np.ndarray:
        """R - max(G, B), at least 0 (float32 grey levels) of a colour image."""
        b, g, r = (image[:, :, i].astype(np.float32) for i in range(3))
        return np.maximum(r - np.maximum(b, g), 0.0)

    def _grey(self, image: np.ndarray, what: str) -> np.ndarray:
        if (self.params.grey == "max" and isinstance(image, np.ndarray) and image.ndim == 3
                and image.shape[2] >= 3):
            return cv2.max(cv2.max(image[:, :, 0], image[:, :, 1]), image[:, :, 2]).astype(np.float32)
        return to_gray(image, what)

    # -- segmentation -------------------------------------------------------------------
    def difference(self, frame: np.ndarray, needle_level: float | None = None) -> np.ndarray:
        """Smoothed, illumination-compensated darkening ``gain * ref - cur`` (float32 grey levels);
        with ``needle_level`` (the needle's grey in this frame), scaled to the gel's level on the
        reference's beads (the needle's coverage there times the gel's contrast)."""
        d, lit, _cur = self._darkening(frame)
        return self._scaled(d, lit, needle_level)

    def _darkening(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(``gain * ref - cur`` with the moved beads handled, ``gain * ref``, ``cur``), unsmoothed."""
        cur = self._grey(frame, "frame")
        if cur.shape != self.ref.shape:
            raise VisionError(f"frame size {cur.shape[1]}x{cur.shape[0]} differs from the reference "
                              f"{self.ref.shape[1]}x{self.ref.shape[0]}")
        small = cv2.resize(cur, self._small_size, interpolation=cv2.INTER_AREA)
        ratio = small / self._ref_small
        if min(ratio.shape) >= 5:
            ratio = cv2.medianBlur(ratio, 5)
        gain = cv2.resize(ratio, (cur.shape[1], cur.shape[0]), interpolation=cv2.INTER_LINEAR)
        lit = cv2.multiply(self.ref, gain)
        d = cv2.subtract(lit, cur)
        if self._ref_red is not None and self._ref_redness is not None and isinstance(frame, np.ndarray) \
                and frame.ndim == 3 and frame.shape[2] >= 3:
            # a bead that moved since the reference (the tip pushes it): where it is now and was not
            # (the needle over a bead is dark and neutral, not red) is no needle
            redness = self._redness(frame)
            if self.params.grey == "max":
                red = redness > self.params.bead_redness
                d[red & ~self._ref_red] = 0.0
                # in the brightest channel a bead is about as bright as the gel: where it was and is
                # not, only a pixel much darker than the bead had been is needle (in luma the gel
                # there is brighter than the bead was: no darkening)
                d[self._ref_red & ~red & (cur > 0.6 * self.ref)] = 0.0
            else:
                # wherever the reference shows no bead: a bead pushed 1 mm still lies mostly within
                # the zone kept round its old place, and there its darkening (a bead is darker than
                # the gel in luma) read as needle, carrying the tip on to the bead's far edge
                moved = ~self._ref_red
                more_red = np.maximum(redness - gain * self._ref_redness, 0.0)
                d[moved] -= self._bead_dark_per_red * more_red[moved]
        return d, lit, cur

    def _scaled(self, d: np.ndarray, lit: np.ndarray, needle_level: float | None) -> np.ndarray:
        """``d`` (changed in place) scaled on the beads (see :meth:`difference`), then smoothed."""
        if needle_level is not None and self._bead_zone is not None:
            z = self._bead_zone
            n0 = float(needle_level)
            cover = (self._level - n0) / np.maximum(lit[z] - n0, 1.0)
            d[z] = np.maximum(d[z], 0.0) * np.clip(cover, 1.0, 4.0)  # a bead pushed away: brighter
        elif self._bead_gain is not None:
            d[self._ref_red] *= self._bead_gain
        s = self.params.smooth_sigma_px
        if s > 0:
            d = cv2.GaussianBlur(d, (0, 0), s)
        return d

    def detect(self, frame: np.ndarray) -> NeedleDetection:
        """Detect the needle in ``frame``; raise VisionError when there is none at the port.

        Where the tip ends on or near a bead of the reference, a second pass scales the darkening
        there by the needle's coverage (:meth:`difference` with the needle's grey, read along the
        first pass's track off the beads), so that the half-maximum tip is not pulled short."""
        d, lit, cur = self._darkening(frame)
        det = self._detect(self._scaled(d.copy(), lit, None))
        level = self._needle_level_near_bead(det, cur)
        if level is None:
            return det
        return self._detect(self._scaled(d, lit, level))

    def _needle_level_near_bead(self, det: NeedleDetection, cur: np.ndarray) -> float | None:
        """The needle's grey along ``det``'s track off the beads, when its tip is within a few px of
        a bead zone; None otherwise (or when too little of the track lies off the beads)."""
        zone = self._bead_zone
        if zone is None:
            return None
        h, w = zone.shape
        u, v = (int(round(c)) for c in det.tip_px)
        r = 6
        if not zone[max(v - r, 0):min(v + r + 1, h), max(u - r, 0):min(u + r + 1, w)].any():
            return None
        uv = np.rint(np.asarray(det.track_px, dtype=float)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        uv = uv[inside]
        off = ~zone[uv[:, 1], uv[:, 0]]
        if int(off.sum()) < 5:
            return None
        # the centre line's pixels are covered by the needle, its edges blend in: the darker quarter
        return float(np.percentile(cur[uv[off, 1], uv[off, 0]], 25))

    def _detect(self, d: np.ndarray) -> NeedleDetection:
        p = self.params
        sample = d[::4, ::4]
        med = float(np.median(sample))
        sigma = 1.4826 * float(np.median(np.abs(sample - med))) + 1e-6
        thr = max(p.threshold_sigmas * sigma, p.min_threshold) + med
        mask = (d > thr).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        pix, weights = self._component_at_port(mask, d)
        coarse = self._walk(pix, weights, mask, d)
        return self._refine(d, coarse, sigma, thr - med, med)

    def _component_at_port(self, mask: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = mask.shape
        r = self.params.port_radius_px
        u0, u1 = max(int(self.port[0] - r), 0), min(int(self.port[0] + r) + 2, w)
        v0, v1 = max(int(self.port[1] - r), 0), min(int(self.port[1] + r) + 2, h)
        vv, uu = np.nonzero(mask[v0:v1, u0:u1])
        near = np.hypot(uu + u0 - self.port[0], vv + v0 - self.port[1]) <= r
        seeds = list(zip((uu[near] + u0).tolist(), (vv[near] + v0).tolist()))
        if not seeds:
            raise VisionError(f"no needle found at the port ({self.port[0]:.1f}, {self.port[1]:.1f}) px")
        box = None
        for su, sv in seeds:
            if mask[sv, su] != 1:
                continue
            _, _, _, rect = cv2.floodFill(mask, None, (su, sv), 2, flags=8)
            x, y, bw, bh = rect
            box = (x, y, x + bw, y + bh) if box is None else (
                min(box[0], x), min(box[1], y), max(box[2], x + bw), max(box[3], y + bh))
        assert box is not None
        return _filled_pixels(mask, d, box)

    # -- ordered track ------------------------------------------------------------------
    def _walk(self, pix: np.ndarray, weights: np.ndarray, mask: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Coarse ordered polyline from the port along the component (px); short gaps to
        another mask component straight ahead are bridged (that component joins the set).

        A walk that stops within its first few steps of a component that goes on (a port estimate a
        few px aside of the needle: the first step runs sideways and the next turn is too sharp) is
        walked again from the needle's pixel nearest the port."""
        pts = self._walk_from(self.port, pix, weights, mask.copy(), d)  # (a gap bridged marks the mask)
        p = self.params
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
        if length >= 4.0 * p.step_px or len(pix) < 4.0 * p.step_px * 2.0 * p.corridor_px:
            return pts
        below = (pix - self.port) @ self.inward >= -1.0
        if not below.any():
            return pts
        gap = np.hypot(*(pix - self.port).T)
        start = pix[below][int(np.argmin(gap[below]))].astype(float)
        if float(np.hypot(*(start - self.port))) < 1.5:
            return pts  # the port is on the needle: the walk from it was the right one
        try:
            again = self._walk_from(start, pix, weights, mask, d)
        except VisionError:
            return pts
        return again if float(np.hypot(*np.diff(again, axis=0).T).sum()) > length else pts

    def _walk_from(self, origin: np.ndarray, pix: np.ndarray, weights: np.ndarray, mask: np.ndarray,
                   d: np.ndarray) -> np.ndarray:
        p = self.params
        origin = np.asarray(origin, dtype=float)
        rel = pix - origin
        dist = np.hypot(rel[:, 0], rel[:, 1])
        near = (dist > 1.0) & (dist <= 3.0 * p.step_px) & (rel @ self.inward > 0.0)
        if not near.any():
            raise VisionError(f"no needle found entering the tissue at the port "
                              f"({self.port[0]:.1f}, {self.port[1]:.1f}) px")
        t = _unit((weights[near, None] * rel[near] / dist[near, None]).sum(axis=0))
        pts = [origin.copy()]
        cur = origin.copy()
        last_jump = -1  # index in pts of the point reached by the last gap jump
        cos_max = math.cos(math.radians(p.max_turn_deg))
        max_steps = int(4 * (pix.shape[0] + 10) / max(p.step_px, 1.0)) + 10
        at_end = False  # the last step was short: the mask ends here, unless a gap follows
        for _ in range(max_steps):
            rel = pix - cur
            s = rel @ t
            n = rel[:, 0] * -t[1] + rel[:, 1] * t[0]
            inside = np.abs(n) <= p.corridor_px
            sel = (s > 0.5) & (s <= p.step_px) & inside
            if not at_end and sel.any():
                smax = float(s[sel].max())
                far = sel & (s >= smax - 2.0)
                at_end = smax < p.step_px - 1.5
            else:
                # the mask ends: is there more needle after a short gap (faint stretch, occlusion)?
                lo = 2.0 if at_end else 0.5
                jump = (s > lo) & (s <= p.step_px + p.max_gap_px) & inside
                if not jump.any():
                    more = self._component_ahead(mask, d, cur, t)
                    if more is None:
                        break
                    pix, weights = np.vstack([pix, more[0]]), np.concatenate([weights, more[1]])
                    rel = pix - cur
                    s = rel @ t
                    n = rel[:, 0] * -t[1] + rel[:, 1] * t[0]
                    inside = np.abs(n) <= p.corridor_px
                    jump = (s > lo) & (s <= p.step_px + p.max_gap_px) & inside
                    if not jump.any():
                        break
                smin = float(s[jump].min())
                far = jump & (s <= smin + 2.0)
                last_jump = len(pts)
                at_end = False
            wf = weights[far]
            q = (pix[far] * wf[:, None]).sum(axis=0) / wf.sum()
            step = q - cur
            ls = float(np.hypot(*step))
            if ls < 1.0 or ls > p.step_px + p.max_gap_px + p.corridor_px:
                break  # (a centroid of the pixels within reach lies within reach)
            t_new = step / ls
            if float(t_new @ t) < cos_max:
                break
            # drop the pixels this step walked past (keeps later steps cheap; pixels of the
            # track elsewhere, e.g. beyond a U-turn, stay)
            passed = (s > -p.step_px) & (s <= ls - 2.0) & (np.abs(n) <= p.corridor_px + 1.5)
            if passed.any():
                keep = ~passed
                pix, weights = pix[keep], weights[keep]
            cur, t = q, t_new
            pts.append(q)
        if last_jump > 0:
            # what lies beyond the last gap must be a real continuation, not a bubble
            beyond = (float(np.hypot(*np.diff(np.array(pts[last_jump:]), axis=0).T).sum())
                      if len(pts) > last_jump + 1 else 0.0)
            if beyond < 2.0 * p.step_px:
                pts = pts[:last_jump]
        if len(pts) < 2:
            raise VisionError(f"no needle found entering the tissue at the port "
                              f"({self.port[0]:.1f}, {self.port[1]:.1f}) px")
        return np.array(pts)

    def _component_ahead(self, mask: np.ndarray, d: np.ndarray, cur: np.ndarray, t: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray] | None:
        """Flood-fill an unvisited mask component within the gap corridor ahead of ``cur``."""
        p = self.params
        h, w = mask.shape
        reach = p.step_px + p.max_gap_px
        nrm = np.array([-t[1], t[0]])
        s_probe = np.arange(1.0, reach + 1e-9, 1.0)
        box = None
        for off in (0.0, -1.0, 1.0, -2.0, 2.0, -p.corridor_px, p.corridor_px):
            q = cur[None, :] + s_probe[:, None] * t[None, :] + off * nrm[None, :]
            uu = np.rint(q[:, 0]).astype(int)
            vv = np.rint(q[:, 1]).astype(int)
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            hits = np.nonzero(mask[vv[ok], uu[ok]] == 1)[0]
            if hits.size:
                su, sv = int(uu[ok][hits[0]]), int(vv[ok][hits[0]])
                _, _, _, (x, y, bw, bh) = cv2.floodFill(mask, None, (su, sv), 3, flags=8)
                box = (x, y, x + bw, y + bh)
                break
        if box is None:
            return None
        return _filled_pixels(mask, d, box, value=3, relabel=2)

    # -- sub-pixel refinement -------------------------------------------------------------
    def _refine(self, d: np.ndarray, coarse: np.ndarray, sigma: float, thr: float, base: float
                ) -> NeedleDetection:
        p = self.params
        seg = np.hypot(*np.diff(coarse, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(cum[-1])
        if total < p.min_length_px:
            raise VisionError(f"no needle found: only {total:.1f} px of track at the port")
        s_samples = np.arange(0.0, total + 1e-9, p.sample_spacing_px)
        c = np.column_stack([np.interp(s_samples, cum, coarse[:, 0]),
                             np.interp(s_samples, cum, coarse[:, 1])])
        tan = np.gradient(c, axis=0)
        tan /= np.hypot(tan[:, 0], tan[:, 1])[:, None]
        nrm = np.column_stack([-tan[:, 1], tan[:, 0]])
        dd = d - base if base != 0.0 else d
        # pass 1: wide profile, centroid of the positive part above half the threshold
        offs = np.arange(-8, 9, dtype=np.float64) * 0.5
        prof = _sample(dd, c, nrm, offs)
        wgt = np.clip(prof - 0.5 * thr, 0.0, None)
        ws = wgt.sum(axis=1)
        off1 = np.where(ws > 0, (wgt * offs).sum(axis=1) / np.where(ws > 0, ws, 1.0), 0.0)
        c = c + off1[:, None] * nrm
        # passes 2, 3: narrow symmetric window centred on the estimate
        offs = np.arange(-5, 6, dtype=np.float64) * 0.5
        win = (np.exp(-0.5 * (offs / p.centroid_sigma_px) ** 2) if p.centroid_sigma_px > 0
               else np.ones_like(offs))
        for _ in range(p.centroid_passes):
            prof = _sample(dd, c, nrm, offs)
            wgt = np.clip(prof, 0.0, None) * win
            ws = wgt.sum(axis=1)
            off = np.where(ws > 0, (wgt * offs).sum(axis=1) / np.where(ws > 0, ws, 1.0), 0.0)
            c = c + off[:, None] * nrm
        amp = _sample(dd, c, nrm, np.array([0.0]))[:, 0]
        tip, tip_dir, s_tip_idx, contrast = self._tip(dd, c, amp)
        # samples without needle signal (a bridged gap) carry no position: leave them out
        keep = c[:s_tip_idx][amp[:s_tip_idx] >= 0.3 * contrast]
        track = np.vstack([keep, tip[None, :]]) if len(keep) else tip[None, :]
        track.setflags(write=False)
        strong = amp[:s_tip_idx] > 0.5 * contrast if s_tip_idx > 0 else np.array([False])  # continuity
        coverage = float(strong.mean()) if strong.size else 0.0
        snr = contrast / max(sigma, 1e-6)
        confidence = coverage * snr * snr / (snr * snr + 25.0)
        length = float(np.hypot(*np.diff(track, axis=0).T).sum()) if len(track) > 1 else 0.0
        if length < p.min_length_px:
            raise VisionError(f"no needle found: only {length:.1f} px of track at the port")
        if contrast <= 0:
            raise VisionError(f"no needle found: a {length:.1f} px track from the port, but no darkening "
                              f"along its end (contrast {contrast:.1f})")
        return NeedleDetection((float(tip[0]), float(tip[1])), track, float(confidence),
                               (float(tip_dir[0]), float(tip_dir[1])), float(contrast), float(sigma), length)

    def _tip(self, dd: np.ndarray, c: np.ndarray, amp: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Half-maximum crossing of the along-track profile near the track's end."""
        m = len(c)
        k0 = max(0, m - 25)
        q = c[k0:]
        if len(q) >= 3:
            o = q[0]
            t = _unit(q[-1] - q[0])
            nrm = np.array([-t[1], t[0]])
            s = (q - o) @ t
            n = (q - o) @ nrm
            deg = 2 if len(q) >= 8 else 1
            coef = np.polyfit(s, n, deg)
        else:
            o = c[-1]
            t = _unit(c[-1] - c[0]) if m > 1 else self.inward
            nrm = np.array([-t[1], t[0]])
            s = np.zeros(1)
            coef = np.array([0.0, 0.0])
        s_last = float(s[-1])
        s_axis = np.arange(s_last - 12.0, s_last + 12.0 + 1e-9, 0.25)
        n_axis = np.polyval(coef, s_axis)
        curve = o + s_axis[:, None] * t + n_axis[:, None] * nrm
        slope = np.polyval(np.polyder(coef), s_axis)
        ct = np.column_stack([np.ones_like(slope), slope])
        ct /= np.hypot(ct[:, 0], ct[:, 1])[:, None]
        tang = ct[:, :1] * t + ct[:, 1:] * nrm
        cn = np.column_stack([-tang[:, 1], tang[:, 0]])
        along = _sample(dd, curve, cn, np.array([-0.5, 0.0, 0.5])).mean(axis=1)
        # the needle's level: behind the end, but not before the start of the track
        s_first = float(((c[0] - o) @ t))
        on = (s_axis <= s_last - 5.0) & (s_axis >= s_first)
        if on.sum() < 4:
            on = (s_axis <= s_last - 2.0) & (s_axis >= s_first)
        if on.sum() < 2:
            on = s_axis <= s_last
        contrast = float(np.median(along[on]))
        half = 0.5 * contrast
        start = int(np.nonzero(on)[0][-1])
        below = np.nonzero(along[start:] < half)[0]
        if below.size:
            i = max(start + int(below[0]), 1)
            a0, a1 = along[i - 1], along[i]
            f = (a0 - half) / (a0 - a1) if a0 != a1 else 0.0
            s_tip = s_axis[i - 1] + f * (s_axis[i] - s_axis[i - 1])
        else:
            s_tip = s_axis[-1]
        n_tip = float(np.polyval(coef, s_tip))
        tip = o + s_tip * t + n_tip * nrm
        sl = float(np.polyval(np.polyder(coef), s_tip))
        tip_dir = _unit(t + sl * nrm)
        # track samples beyond (or within 0.5 px of) the tip are dropped; the tail is short
        # enough to be monotonic along the tip direction
        beyond = (c[k0:] - tip) @ tip_dir
        idx = k0 + int(np.count_nonzero(beyond < -0.5))
        return tip, tip_dir, idx, contrast


#: the least weight (darkening) a mask pixel has in the walk's centroids
MIN_PIXEL_WEIGHT = 1e-3


def _filled_pixels(mask: np.ndarray, d: np.ndarray, box: tuple[int, int, int, int], value: int = 2,
                   relabel: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates (N, 2: u, v) and darkening of the mask pixels equal to ``value`` in ``box``."""
    x0, y0, x1, y1 = box
    sub = mask[y0:y1, x0:x1]
    vv, uu = np.nonzero(sub == value)
    if relabel is not None:
        sub[vv, uu] = relabel
    vv = vv + y0
    uu = uu + x0
    # the weights of centroids along the walk: a pixel the morphological closing added may be
    # lighter than the reference (d < 0), and a centroid over weights that nearly cancel lands
    # anywhere (a walk jumped 100 px past a tip into bare gel): such pixels count for little
    return (np.column_stack([uu, vv]).astype(np.float64),
            np.maximum(d[vv, uu].astype(np.float64), MIN_PIXEL_WEIGHT))


def _sample(img: np.ndarray, pts: np.ndarray, nrm: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at ``pts + offs * nrm``: array (len(pts), len(offs))."""
    mu = (pts[:, 0:1] + offs[None, :] * nrm[:, 0:1]).astype(np.float32)
    mv = (pts[:, 1:2] + offs[None, :] * nrm[:, 1:2]).astype(np.float32)
    return cv2.remap(img, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)


def detect_needle(frame: np.ndarray, reference: np.ndarray, port_px: tuple[float, float], *,
                  into_tissue_px: tuple[float, float] = (0.0, 1.0),
                  params: DetectorParams = DetectorParams()) -> NeedleDetection:
    """Detect the needle entering at ``port_px`` in ``frame`` against ``reference`` (px).

    ``into_tissue_px`` is the image direction pointing into the tissue at the port (down
    for the default camera). Raises VisionError when the images differ in size or no
    needle is found at the port.
    """
    return NeedleDetector(reference, port_px, into_tissue_px=into_tissue_px, params=params).detect(frame)
