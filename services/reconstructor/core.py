"""Reconstructor core: assemble sweeps, merge them per pixel, back-project, accumulate.

Pure numpy, never imports zenoh. Three pieces:

- :class:`SweepAssembler` collects one sensor's sweep frames and hands out a sweep only when
  the ``sweep_index`` 0..sweep_size-1 of one ``sweep_id`` arrived in order, at most
  ``max_missing`` of them lost on the way. A new sweep id or the index going back (a restarted
  driver) before completion, a larger gap, a change of image size or a timeout discards the
  partial sweep, counted by reason: a sweep cut short is never merged as if complete.
- :func:`merge_sweep` reduces a whole sweep at once: per pixel the maximum intensity over the
  sweep, the frame and range that produced it, and (``refine``) a sub-step range from the
  intensity profile around the peak; then back-projects with the sensor geometry.
- :class:`VoxelAccumulator` is a rolling voxel map of random-curtain returns between sweeps.

Why refinement: with 1 cm steps the peak frame alone quantises depth to ±5 mm, and noise on a
slab 5-11 cm thick moves the peak by several steps. Inside the slab the return falls off
linearly with the distance to the sheet, so the intensity-weighted mean of the curtain ranges
over the frames near the peak is an unbiased, noise-averaged estimate of the surface's range
(``centroid``, the default); ``tent`` fits the linear profile to the peak and its two
neighbours (exact without noise, noisier with it); ``none`` keeps the peak frame's range.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from common.messages import Frame
from common.sensor import SensorModel

log = logging.getLogger("plcsafe.reconstructor")

Refine = Literal["centroid", "tent", "none"]


# --------------------------------------------------------------------------- sweep assembly


@dataclass(frozen=True)
class Sweep:
    """A complete sweep of one sensor: frames in sweep_index order (``missing`` of its
    sweep_size frames were lost on the way and are absent)."""

    sensor: str
    sweep_id: int
    frames: tuple[Frame, ...]
    missing: int = 0

    @property
    def first_capture_ns(self) -> int:
        return self.frames[0].capture_ns

    @property
    def last_capture_ns(self) -> int:
        return self.frames[-1].capture_ns


@dataclass
class SweepAssembler:
    """Collects one sensor's sweep frames into complete sweeps (see module docstring).

    ``timeout_s``: a sweep with no new frame for this long (receive clock) is discarded.
    ``max_missing``: frames of one sweep that may be lost on the way (frames travel BULK,
    which drops under congestion) before the sweep counts as broken; a lost planar step only
    thins the data at its depth. 0 = every frame required. A restart (new sweep id, or the
    index going back) always discards the partial sweep, whatever this allows.
    """

    sensor: str
    timeout_s: float = 5.0
    max_missing: int = 2
    completed: int = 0
    discarded: dict[str, int] = field(default_factory=dict)
    ignored: dict[str, int] = field(default_factory=dict)
    merged_with_missing: int = 0
    _frames: list[Frame] = field(default_factory=list)
    _sweep_id: int | None = None
    _missing: int = 0
    _dead_id: int | None = None  # a sweep already discarded: its late frames are dropped
    _last_ns: int = 0

    @property
    def in_progress(self) -> int:
        """Frames of the partial sweep held now."""
        return len(self._frames)

    def _discard(self, reason: str) -> None:
        if self._frames:
            self.discarded[reason.split(":")[0]] = self.discarded.get(reason.split(":")[0], 0) + 1
            log.warning(
                "%s: discarded partial sweep %s (%d/%d frames): %s",
                self.sensor, self._sweep_id, len(self._frames), self._frames[0].sweep_size, reason,
            )
            self._dead_id = self._sweep_id
        self._frames = []
        self._sweep_id = None
        self._missing = 0

    def _ignore(self, reason: str) -> None:
        self.ignored[reason] = self.ignored.get(reason, 0) + 1

    def poll(self, now_ns: int) -> None:
        """Discard a partial sweep that has timed out."""
        if self._frames and now_ns - self._last_ns > self.timeout_s * 1e9:
            self._discard("timeout")

    def add(self, frame: Frame, now_ns: int) -> Sweep | None:
        """Add one frame (any kind); return the sweep it completes, if any."""
        self.poll(now_ns)
        if frame.kind != "sweep":
            self._ignore("not a sweep frame")
            return None
        # A sweep frame may also carry the driver's once-a-second decimated viewer image: its
        # sparse returns are complete all the same, so it counts (the image is not used).
        if frame.sensor != self.sensor:
            self._ignore("other sensor")
            return None
        if frame.sweep_id < 0 or frame.sweep_size <= 0 or not 0 <= frame.sweep_index < frame.sweep_size:
            self._ignore("bad sweep fields")
            return None
        if self._frames:
            last = self._frames[-1].sweep_index
            if frame.sweep_id != self._sweep_id or frame.sweep_index <= last:
                self._discard("new sweep before completion (driver restart?)")
        if not self._frames:
            if frame.sweep_index > self.max_missing:
                if frame.sweep_id != self._dead_id:
                    self._ignore("joined mid-sweep")
                return None
            self._sweep_id, self._dead_id, self._missing = frame.sweep_id, None, frame.sweep_index
        else:
            first = self._frames[0]
            if (frame.sweep_size, frame.rows, frame.cols) != (first.sweep_size, first.rows, first.cols):
                self._discard("sweep size or image size changed")
                return None
            self._missing += frame.sweep_index - self._frames[-1].sweep_index - 1
            if self._missing > self.max_missing:
                self._discard(f"gap: index {frame.sweep_index} after {self._frames[-1].sweep_index}, {self._missing} frames lost")
                return None
        self._frames.append(frame)
        self._last_ns = now_ns
        if frame.sweep_index == frame.sweep_size - 1:
            sweep = Sweep(self.sensor, frame.sweep_id, tuple(self._frames), self._missing)
            if self._missing:
                self.merged_with_missing += 1
                log.info("%s: sweep %d complete with %d of %d frames lost on the way", self.sensor, frame.sweep_id, self._missing, frame.sweep_size)
            self._frames, self._sweep_id, self._missing = [], None, 0
            self.completed += 1
            return sweep
        return None


# --------------------------------------------------------------------------- merging


@dataclass(frozen=True)
class Merged:
    """A merged sweep: one entry per pixel that returned anywhere in the sweep."""

    rows: np.ndarray  # (K,) int
    cols: np.ndarray  # (K,) int
    intensity: np.ndarray  # (K,) max intensity over the sweep
    frame_index: np.ndarray  # (K,) frame that gave the max
    range_m: np.ndarray  # (K,) range of the surface (refined, or the peak frame's)
    points_sensor: np.ndarray  # (K, 3) float64


def stack_frames(frames: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate sparse frames: (pixel id, intensity, frame index) per return, and the
    (F, W) float64 ranges. Pixel id = row * W + col (int32)."""
    w = frames[0].cols
    counts = np.fromiter((f.pixel_rows.shape[0] for f in frames), dtype=np.int64, count=len(frames))
    rows = np.concatenate([f.pixel_rows for f in frames]).astype(np.int32)
    cols = np.concatenate([f.pixel_cols for f in frames])
    pix = rows * np.int32(w)
    pix += cols
    inten = np.concatenate([f.pixel_intensities for f in frames])
    kidx = np.repeat(np.arange(len(frames), dtype=np.int32), counts)
    bad = (rows >= frames[0].rows) | (cols >= w)
    if bad.any():  # a pixel outside the image the frame declares: drop it, not the sweep
        log.warning("%s: %d returns outside the %dx%d image dropped", frames[0].sensor, int(bad.sum()), frames[0].rows, w)
        pix, inten, kidx = pix[~bad], inten[~bad], kidx[~bad]
    ranges = np.stack([np.asarray(f.ranges_m, dtype=np.float64) for f in frames])
    return pix, inten, kidx, ranges


def _interp_ranges(ranges_m: np.ndarray, k: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Ranges at fractional frame indices k (K,) of columns cols (K,), linear between frames."""
    f = len(ranges_m)
    k = np.clip(k, 0.0, f - 1.0)
    k0 = np.minimum(np.floor(k).astype(np.intp), f - 2) if f > 1 else np.zeros(len(k), dtype=np.intp)
    t = k - k0
    if f == 1:
        return ranges_m[0, cols]
    return ranges_m[k0, cols] * (1.0 - t) + ranges_m[k0 + 1, cols] * t


def _peaks(n_pix: int, pix: np.ndarray, inten: np.ndarray, kidx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: the max intensity (-inf where none) and the frame that gave it (-1 none)."""
    best = np.full(n_pix, -np.inf, dtype=np.float32)
    np.maximum.at(best, pix, inten)
    at_max = inten == best[pix]
    peak_k = np.full(n_pix, -1, dtype=np.int32)
    peak_k[pix[at_max]] = kidx[at_max]  # ties: any one of the tied frames
    return best, peak_k


def _windowed_centroid(n_pix: int, pix: np.ndarray, inten: np.ndarray, kidx: np.ndarray, win: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: intensity-weighted mean frame index of the returns within ``win`` (per
    pixel, frames) of the pixel's peak frame, and the peak frame."""
    _, peak_k = _peaks(n_pix, pix, inten, kidx)
    kd = kidx - peak_k[pix]
    wts = np.where(np.abs(kd) <= win[pix], inten, np.float32(0.0))
    sw = np.zeros(n_pix, dtype=np.float32)
    swk = np.zeros(n_pix, dtype=np.float32)
    np.add.at(sw, pix, wts)
    np.add.at(swk, pix, wts * kd.astype(np.float32))
    with np.errstate(invalid="ignore", divide="ignore"):
        return peak_k + swk / sw, peak_k


def merge_arrays(
    model: SensorModel,
    pix: np.ndarray,
    inten: np.ndarray,
    kidx: np.ndarray,
    ranges_m: np.ndarray,
    *,
    refine: Refine = "centroid",
    window: float = 1.0,
) -> Merged:
    """Per-pixel merge of concatenated sweep returns (see :func:`stack_frames`), vectorised.

    pix (N,) int32 pixel ids, inten (N,) float32, kidx (N,) int32 frame index, ranges_m
    (F, W): each frame's curtain as imaged. Pixels whose range is undefined are dropped.

    ``none``: one scatter-max gives each pixel's peak intensity, a gather/compare/scatter the
    frame that gave it; the range is that frame's.
    ``centroid``: one pass of scatter-adds gives each pixel's intensity-weighted mean frame
    index and its spread; a clean slab profile spreads at most over the slab (half-width h
    frames, variance <= h²/6), so a pixel whose spread is larger has noise returns far from
    its surface and is recomputed on its own returns within ``window`` half-thicknesses of its
    peak frame. The range is read at the mean index, interpolated between the neighbouring
    curtains.
    ``tent``: the linear slab profile fitted to the peak and its two neighbouring frames.
    """
    n_pix = model.height * model.width
    w = model.width
    if ranges_m.ndim != 2 or ranges_m.shape[1] != w:
        raise ValueError(f"ranges_m must be (F, {w}), got {ranges_m.shape}")
    n_frames = len(ranges_m)
    inten = np.asarray(inten, dtype=np.float32)
    if refine == "centroid" and len(pix):
        best = np.full(n_pix, -np.inf, dtype=np.float32)
        np.maximum.at(best, pix, inten)
        # Moments about the sweep's middle keep float32 sums exact enough (|k| <= F/2).
        kc = (kidx - np.int32(n_frames // 2)).astype(np.float32)
        wk = inten * kc
        sw = np.zeros(n_pix, dtype=np.float32)
        swk = np.zeros(n_pix, dtype=np.float32)
        swkk = np.zeros(n_pix, dtype=np.float32)
        np.add.at(sw, pix, inten)
        np.add.at(swk, pix, wk)
        wk *= kc
        np.add.at(swkk, pix, wk)
        lit = np.flatnonzero(sw > 0)
        lsw = sw[lit].astype(np.float64)
        mean = swk[lit] / lsw
        var = swkk[lit] / lsw - mean * mean
        kmean = mean + n_frames // 2
        lcols = lit % w
        r = _interp_ranges(ranges_m, kmean, lcols)
        steps = np.abs(np.diff(ranges_m, axis=0))
        step = float(np.nanmedian(steps)) if n_frames > 1 and np.isfinite(steps).any() else 0.0
        if step > 0:
            with np.errstate(invalid="ignore"):
                depth = np.abs(r) * model.column_dirs_xz[lcols, 1]
                h = np.nan_to_num(model.thickness_m(depth) / 2.0 / step, nan=1.0)
            spread = ~(var <= h * h / 6.0 * 1.5 + 0.5)
            if spread.any():
                win_pix = np.zeros(n_pix, dtype=np.int32)
                win_pix[lit[spread]] = np.ceil(window * h[spread]).astype(np.int32) + 1
                sel = np.flatnonzero(win_pix[pix] > 0)
                kw, _ = _windowed_centroid(n_pix, pix[sel], inten[sel], kidx[sel], win_pix)
                ks = np.nan_to_num(kw[lit[spread]])
                kmean[spread] = ks
                r[spread] = _interp_ranges(ranges_m, ks, lcols[spread])
        k_out = np.rint(np.clip(kmean, 0, n_frames - 1)).astype(np.int32)
    elif refine in ("none", "tent", "centroid"):
        best, peak_k = _peaks(n_pix, pix, inten, kidx)
        lit = np.flatnonzero(peak_k >= 0)
        lcols = lit % w
        k_out = peak_k[lit]
        r = ranges_m[k_out, lcols]
        if refine == "tent" and len(pix):
            kd = kidx - peak_k[pix]
            nb = {}
            for sign in (-1, 1):
                m = kd == sign
                vals = np.zeros(n_pix, dtype=np.float64)
                vals[pix[m]] = inten[m]
                nb[sign] = vals[lit]
            i0 = best[lit].astype(np.float64)
            lo = np.minimum(nb[-1], nb[1])
            with np.errstate(invalid="ignore", divide="ignore"):
                delta = np.where(i0 > lo, (nb[1] - nb[-1]) / (2.0 * (i0 - lo)), 0.0)
            rt = _interp_ranges(ranges_m, k_out + np.clip(delta, -0.5, 0.5), lcols)
            r = np.where(np.isfinite(rt), rt, r)
    else:
        raise ValueError(f"refine must be centroid, tent or none, got {refine!r}")
    ok = np.isfinite(r) & (r > 0)
    if not ok.all():
        lit, lcols, k_out, r = lit[ok], lcols[ok], k_out[ok], r[ok]
    lrows = lit // w
    pts = pixel_points_at_ranges(model, lrows, lcols, r)
    return Merged(lrows, lcols, best[lit], k_out, r, pts)


def pixel_points_at_ranges(model: SensorModel, rows: np.ndarray, cols: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """(K, 3) sensor-frame points of pixels given ONE range per pixel (K,) along its column's
    ray in the x-z plane: the same geometry as ``SensorModel.pixel_points_sensor``, which
    takes per-column curtain ranges (W,) instead."""
    d = model.column_dirs_xz[cols]
    z = range_m * d[:, 1]
    return np.stack([range_m * d[:, 0], model.row_slopes[rows] * z, z], axis=1)


def merge_sweep(model: SensorModel, frames: Sequence[Frame], *, refine: Refine = "centroid") -> Merged:
    """Merge a complete sweep's sparse frames into one return per pixel, back-projected to
    the sensor frame (see the module docstring for ``refine``)."""
    if not frames:
        raise ValueError("merge_sweep needs at least one frame")
    if (frames[0].rows, frames[0].cols) != (model.height, model.width):
        raise ValueError(f"frames are {frames[0].rows}x{frames[0].cols}, sensor {model.sensor_id} is {model.height}x{model.width}")
    return merge_arrays(model, *stack_frames(frames), refine=refine)


def frame_points_sensor(model: SensorModel, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Back-project one frame's returns on its own curtain: (K, 3) sensor-frame points and
    their intensities (returns on laser-off columns dropped)."""
    rows = frame.pixel_rows.astype(np.intp)
    cols = frame.pixel_cols.astype(np.intp)
    r = np.asarray(frame.ranges_m, dtype=np.float64)
    ok = (rows < model.height) & (cols < model.width)
    rows, cols = rows[ok], cols[ok]
    inten = frame.pixel_intensities[ok]
    fin = np.isfinite(r[cols])
    return model.pixel_points_sensor(rows[fin], cols[fin], r), inten[fin]


def transform(points: np.ndarray, a_from_b: np.ndarray) -> np.ndarray:
    """(N, 3) points in frame b -> frame a. Written out rather than as a BLAS matmul: an
    (N, 3) x (3, 3) product gains nothing from BLAS threads and suffers when the cores are busy."""
    p = np.asarray(points, dtype=np.float64)
    r, t = a_from_b[:3, :3], a_from_b[:3, 3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    out = np.empty((len(p), 3))
    for i in range(3):
        out[:, i] = r[i, 0] * x + r[i, 1] * y + r[i, 2] * z + t[i]
    return out


def points_to_world(points_sensor: np.ndarray, world_from_sensor: np.ndarray) -> np.ndarray:
    """(N, 3) sensor-frame points to world through a (possibly refined) pose."""
    return transform(points_sensor, world_from_sensor)


# --------------------------------------------------------------------------- accumulation


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel (21 bits per axis, ±10 km at 1 cm)."""
    ijk = np.floor(points / voxel_m).astype(np.int64) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def voxel_centres(keys: np.ndarray, voxel_m: float) -> np.ndarray:
    """Inverse of :func:`voxel_keys`: (N, 3) voxel centres."""
    mask = (1 << 21) - 1
    ijk = np.stack([(keys >> 42) & mask, (keys >> 21) & mask, keys & mask], axis=1) - (1 << 20)
    return (ijk + 0.5) * voxel_m


def voxel_downsample(points: np.ndarray, voxel_m: float, values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean point (M, 3) and mean value (M,) per occupied voxel, and each input point's voxel
    index (N,) into them."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.intp)
    _, inv, cnt = np.unique(voxel_keys(points, voxel_m), return_inverse=True, return_counts=True)
    inv = inv.ravel()
    m = len(cnt)
    mean = np.stack([np.bincount(inv, weights=points[:, i], minlength=m) for i in range(3)], axis=1) / cnt[:, None]
    vals = np.zeros(m) if values is None else np.bincount(inv, weights=values, minlength=m) / cnt
    return mean, vals, inv


class VoxelAccumulator:
    """A rolling voxel map: intensity-weighted mean position per voxel, with exponential
    forgetting so returns of things that left fade out. Random-curtain returns go here
    between sweeps (a single curtain's depth is only known to within its thickness, so these
    points are coarser than a merged sweep's)."""

    def __init__(self, voxel_m: float = 0.03, *, half_life_s: float = 60.0, max_voxels: int = 2_000_000):
        self.voxel_m = voxel_m
        self.half_life_s = half_life_s
        self.max_voxels = max_voxels
        self._keys = np.zeros(0, dtype=np.int64)
        self._w = np.zeros(0)
        self._sum = np.zeros((0, 3))
        self._isum = np.zeros(0)
        self._t_ns: int | None = None

    def __len__(self) -> int:
        return len(self._keys)

    def add(self, points_world: np.ndarray, intensities: np.ndarray, stamp_ns: int) -> None:
        """Add returns (N, 3) with intensities (N,) observed at stamp_ns."""
        if self._t_ns is not None and stamp_ns > self._t_ns and len(self._keys):
            decay = 0.5 ** ((stamp_ns - self._t_ns) / 1e9 / self.half_life_s)
            self._w *= decay
            self._sum *= decay
            self._isum *= decay
        self._t_ns = stamp_ns if self._t_ns is None else max(self._t_ns, stamp_ns)
        if len(points_world) == 0:
            return
        w = np.asarray(intensities, dtype=np.float64)
        keys = np.concatenate([self._keys, voxel_keys(points_world, self.voxel_m)])
        uniq, inv = np.unique(keys, return_inverse=True)
        allw = np.concatenate([self._w, w])
        alls = np.concatenate([self._sum, points_world * w[:, None]])
        alli = np.concatenate([self._isum, w * w])
        self._keys = uniq
        self._w = np.bincount(inv, weights=allw, minlength=len(uniq))
        self._sum = np.stack([np.bincount(inv, weights=alls[:, i], minlength=len(uniq)) for i in range(3)], axis=1)
        self._isum = np.bincount(inv, weights=alli, minlength=len(uniq))
        keep = self._w > 1e-6
        if len(self._keys) > self.max_voxels:
            keep &= self._w >= np.partition(self._w, -self.max_voxels)[-self.max_voxels]
        if not keep.all():
            self._keys, self._w, self._sum, self._isum = self._keys[keep], self._w[keep], self._sum[keep], self._isum[keep]

    def points(self, min_weight: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) weighted-mean point and (M,) mean intensity of voxels with weight > min_weight."""
        m = self._w > min_weight
        w = self._w[m]
        return self._sum[m] / w[:, None], self._isum[m] / w

    def clear(self) -> None:
        self.__init__(self.voxel_m, half_life_s=self.half_life_s, max_voxels=self.max_voxels)
