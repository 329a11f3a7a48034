"""Nearest-patch search (PatchMatch) and similarity-weighted voting, the shared engine of the
highlight hole filling (paper section 4.1) and of the regularisation with image-based priors
(paper section 6.2).

Both steps follow Wexler et al., "Space-time completion of video" (2004/2007): every window of
the current estimate looks up its most similar window in a set of source images, and every
pixel then becomes the similarity-weighted mean of what the matched windows say it should be.
The lookup here is PatchMatch (Barnes et al., SIGGRAPH 2009): random initialisation,
propagation of good offsets to the scan-order neighbours (the scan order alternates per
iteration) and a random search around the current best match with an exponentially shrinking
radius.

Why this is hand-written: no well-kept Python library offers PatchMatch with the things these
two steps need together, namely validity masks on the sources (highlight pixels must never be
copied), unknown pixels in the target window, several aligned source images, the paper's term
that favours close-by regions and the paper's intensity-scale-invariant distance.
``skimage.restoration.inpaint_biharmonic`` and ``cv2.inpaint`` are diffusion methods, not
exemplar-based ones, and OpenCV's ``xphoto`` inpainting offers no source masks or scale term.
The hot loops are compiled with numba (``cache=True``); they run serially because the searches
are sequential by nature (propagation reads the matches just found).

Random numbers by position, not by order: every random draw is a pure function of the key
``(seed, image, pass, iteration, y, x, draw)``, with ``(y, x)`` the pixel in the coordinates of
the whole image (``origin`` + position in the target), ``pass`` the caller's count of calls on
the same image (EM iteration, pyramid level, regularisation iteration), ``iteration`` 0 for
the random initialisation and ``1 .. iterations`` for the search passes, and ``draw`` the
index of the draw within that pixel's step. A pixel therefore draws the same numbers whether
the image is searched whole, in tiles or crops, or in any number of workers (what propagation
brings from the neighbours may still differ, as the neighbours searched together differ). The
generator is hand-written (splitmix64's mixer, Steele, Lea and Flood, OOPSLA 2014, applied to
a key rather than to a running state) because numpy's ``Generator`` and numba's
``np.random`` are sequential streams and numba offers no counter-based generator. It lives in
this file, not in a module of its own, because numba's cache does not notice changes to jitted
functions imported from another file (numba issue #1833): the cached kernel would keep an old
generator.

Conventions
-----------
* Images are ``(H, W, C)`` float32, source stacks ``(S, Hs, Ws, C)``; all sources share one
  pixel frame with the target (the images of one capture are aligned), which is what the
  locality term measures distances in.
* Window of radius ``r``: ``(2r + 1) x (2r + 1)`` pixels centred on the pixel.
* Border handling: a *target* window is clipped at the target border (pixels outside the target
  do not count, as if their weight were 0). A *source* window is a candidate for a target
  window only if every source pixel under the clipped target window lies inside the source and
  is valid, so a masked source pixel is never compared, copied or voted, and no source pixel is
  clamped or mirrored. Away from the border this is "the whole (2r+1)^2 source window is
  inside and valid"; a target window clipped at the left border, say, may match a source window
  clipped the same way, so aligned images match at their borders too. Random initialisation
  draws from the centres whose whole window is inside and valid.
* Distance between target window at ``t = (ty, tx)`` and source window at ``s = (sy, sx)``::

      d = sum_w w(p) |T(t + p) - lam * I(s + p)|^2 / sum_w w(p)
          + locality * ((ty - sy)^2 + (tx - sx)^2) / (H * W)

  with ``w`` the target weights (0 = unknown pixel), the squared norm summed over channels,
  ``H, W`` the target size (the quotient is unchanged by pyramid scaling) and ``lam = 1``
  unless ``scale_invariant``, where ``lam = <T, I>_w / <I, I>_w`` minimises the first term
  (paper section 6.2; ``lam = 1`` when ``<I, I>_w`` is ~0). A window whose weights are all 0
  gets the locality term alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

_TINY = 1e-12          # <I, I> per unit weight below which the scale guard sets lam = 1


@dataclass(frozen=True)
class NNF:
    """A nearest-neighbour field: for each target pixel the centre of its matched source window.

    Attributes
    ----------
    index : (H, W) int32 source image index, -1 where the pixel was not asked for.
    y, x : (H, W) int32 centre of the matched window in that source (-1 where unmatched).
    distance : (H, W) float32 patch distance including the locality term (inf where unmatched).
    scale : (H, W) float32 intensity scale ``lam`` of the match (1 unless scale-invariant).
    """

    index: np.ndarray
    y: np.ndarray
    x: np.ndarray
    distance: np.ndarray
    scale: np.ndarray

    @property
    def matched(self) -> np.ndarray:
        """(H, W) bool: pixels that carry a match."""
        return self.index >= 0


# --------------------------------------------------------------------------------------------
# counter-based random numbers (module docstring, "Random numbers by position")
# --------------------------------------------------------------------------------------------

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)    # splitmix64's increment, 2^64 / golden ratio (odd)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)      # splitmix64's finaliser constants
_MIX2 = np.uint64(0x94D049BB133111EB)
_UINT64 = (1 << 64) - 1


@njit(cache=True)
def _mix64(z):  # pragma: no cover - numba
    """splitmix64's finaliser: a bijection of uint64 in which every input bit flips each output
    bit with probability about 1/2."""
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def _subkey(key, value):  # pragma: no cover - numba
    """The key of sub-stream ``value`` of ``key`` (injective in ``value`` for a fixed key)."""
    return _mix64(key ^ _mix64(np.uint64(value) + _GOLDEN))


@njit(cache=True)
def _stream_key(seed, image, pass_index):  # pragma: no cover - numba
    """Key of one :func:`patchmatch` call: the run's seed, the image, the caller's pass."""
    return _subkey(_subkey(_mix64(np.uint64(seed)), image), pass_index)


@njit(cache=True)
def _pixel_key(iteration_key, y, x):  # pragma: no cover - numba
    """Key of pixel (y, x) (whole-image coordinates, 0 <= y, x < 2^32) in one iteration."""
    return _mix64(iteration_key ^ ((np.uint64(y) << np.uint64(32)) | np.uint64(x)))


@njit(cache=True)
def _draw(pixel_key, draw):  # pragma: no cover - numba
    """Draw number ``draw`` (>= 0) of a pixel: uniform uint64 (splitmix64 seeded with the key)."""
    return _mix64(pixel_key + np.uint64(draw + 1) * _GOLDEN)


@njit(cache=True)
def _uniform_int(pixel_key, draw, low, high):  # pragma: no cover - numba
    """Integer uniform in ``[low, high)`` (``high > low``) from draw ``draw`` of a pixel: the
    high 32 bits scaled by the range (multiply-shift, bias below (high - low) / 2^32; ranges of
    2^32 or more fall back to the remainder of all 64 bits)."""
    n = np.uint64(high - low)
    v = _draw(pixel_key, draw)
    if n <= np.uint64(0xFFFFFFFF):
        return low + np.int64(((v >> np.uint64(32)) * n) >> np.uint64(32))
    return low + np.int64(v % n)


def random_key(seed: int, image: int = 0, pass_index: int = 0, iteration: int = 0,
               y: int = 0, x: int = 0) -> int:
    """The key of one pixel's draws in one PatchMatch iteration (module docstring, "Random
    numbers by position"); :func:`random_int` and the kernels draw from it.

    Parameters
    ----------
    seed : the run's seed (any integer; taken modulo 2^64).
    image : which image of the capture or of the synthesised set the search is for (>= 0).
    pass_index : the caller's count of calls on that image (>= 0).
    iteration : 0 for the random initialisation, k for the k-th search pass.
    y, x : the pixel in whole-image coordinates (>= 0).

    Returns
    -------
    the uint64 key, as a Python int.
    """
    stream = _stream_key(np.uint64(int(seed) & _UINT64), np.int64(image), np.int64(pass_index))
    iteration_key = _subkey(np.uint64(stream), np.int64(iteration))
    return int(_pixel_key(np.uint64(iteration_key), np.int64(y), np.int64(x)))


def random_int(key: int, draw: int, low: int, high: int) -> int:
    """Draw number ``draw`` of the pixel with ``key`` (:func:`random_key`) as an integer
    uniform in ``[low, high)``, the numbers PatchMatch's initialisation and search use."""
    if high <= low:
        raise ValueError(f"empty range [{low}, {high})")
    return int(_uniform_int(np.uint64(key), np.int64(draw), np.int64(low), np.int64(high)))


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------

@njit(cache=True)
def _distance(target, tweight, wsum, ty, tx, sources, s, sy, sx, r, scale_inv, loc_coef,
              best):  # pragma: no cover - numba
    """Patch distance (module docstring) and the scale lam; may stop early once above ``best``."""
    height, width, channels = target.shape
    loc = loc_coef * ((ty - sy) * (ty - sy) + (tx - sx) * (tx - sx))
    ws = wsum[ty, tx]
    if ws <= 0.0:
        return loc, 1.0
    if not scale_inv:
        limit = (best - loc) * ws
        acc = 0.0
        for dy in range(-r, r + 1):
            yy = ty + dy
            if yy < 0 or yy >= height:
                continue
            for dx in range(-r, r + 1):
                xx = tx + dx
                if xx < 0 or xx >= width:
                    continue
                w = tweight[yy, xx]
                if w == 0.0:
                    continue
                for c in range(channels):
                    diff = target[yy, xx, c] - sources[s, sy + dy, sx + dx, c]
                    acc += w * diff * diff
            if acc > limit:          # already worse than the best: the exact value is not needed
                break
        return acc / ws + loc, 1.0
    ee = 0.0
    ei = 0.0
    ii = 0.0
    for dy in range(-r, r + 1):
        yy = ty + dy
        if yy < 0 or yy >= height:
            continue
        for dx in range(-r, r + 1):
            xx = tx + dx
            if xx < 0 or xx >= width:
                continue
            w = tweight[yy, xx]
            if w == 0.0:
                continue
            for c in range(channels):
                e = target[yy, xx, c]
                i = sources[s, sy + dy, sx + dx, c]
                ee += w * e * e
                ei += w * e * i
                ii += w * i * i
    if ii > _TINY * ws:
        lam = ei / ii
        d = ee - lam * ei
    else:
        lam = 1.0
        d = ee - 2.0 * ei + ii
    if d < 0.0:
        d = 0.0
    return d / ws + loc, lam


@njit(cache=True)
def _allowed(bad, s, sy, sx, ty, tx, r, height, width):  # pragma: no cover - numba
    """True if source window (s, sy, sx) may be matched to the target window at (ty, tx): every
    source pixel under the part of the target window inside the target lies inside the source
    and is valid. ``bad`` is the (S, Hs + 1, Ws + 1) integral image of invalid pixels."""
    y0 = sy - min(r, ty)
    y1 = sy + min(r, height - 1 - ty)
    x0 = sx - min(r, tx)
    x1 = sx + min(r, width - 1 - tx)
    if y0 < 0 or x0 < 0 or y1 + 1 >= bad.shape[1] or x1 + 1 >= bad.shape[2]:
        return False
    return (bad[s, y1 + 1, x1 + 1] - bad[s, y0, x1 + 1] - bad[s, y1 + 1, x0]
            + bad[s, y0, x0]) == 0


@njit(cache=True)
def _try(target, tweight, wsum, ty, tx, sources, s, sy, sx, r, scale_inv, loc_coef,
         idx, ys, xs, dist, lam):  # pragma: no cover - numba
    """Replace the match of (ty, tx) by source window (s, sy, sx) if that one is closer."""
    if idx[ty, tx] == s and ys[ty, tx] == sy and xs[ty, tx] == sx:
        return
    d, l = _distance(target, tweight, wsum, ty, tx, sources, s, sy, sx, r, scale_inv, loc_coef,
                     dist[ty, tx])
    if d < dist[ty, tx]:
        idx[ty, tx] = s
        ys[ty, tx] = sy
        xs[ty, tx] = sx
        dist[ty, tx] = d
        lam[ty, tx] = l


@njit(cache=True, nogil=True)
def _patchmatch_kernel(target, tweight, wsum, tmask, sources, bad, candidates, r, iterations,
                       scale_inv, loc_coef, search_radius, samples, stream, oy, ox, idx, ys, xs,
                       dist, lam):  # pragma: no cover - numba
    """PatchMatch iterations in place on (idx, ys, xs, dist, lam); entries with idx < 0 or an
    disallowed centre are initialised at random among ``candidates`` (flat indices into the
    (S, Hs, Ws) grid of centres whose full window is valid). The draws of target pixel
    (ty, tx) are keyed by ``stream`` (:func:`_stream_key`), the iteration and its whole-image
    position (oy + ty, ox + tx)."""
    height, width = tmask.shape
    n_src, hs, ws_ = bad.shape[0], bad.shape[1] - 1, bad.shape[2] - 1
    plane = hs * ws_
    init_key = _subkey(stream, 0)
    for ty in range(height):
        for tx in range(width):
            if not tmask[ty, tx]:
                continue
            s = idx[ty, tx]
            if s < 0 or s >= n_src or ys[ty, tx] < 0 or ys[ty, tx] >= hs or xs[ty, tx] < 0 \
                    or xs[ty, tx] >= ws_ or not _allowed(bad, s, ys[ty, tx], xs[ty, tx], ty,
                                                         tx, r, height, width):
                key = _pixel_key(init_key, oy + ty, ox + tx)
                flat = candidates[_uniform_int(key, 0, 0, candidates.size)]
                s = flat // plane
                idx[ty, tx] = s
                ys[ty, tx] = (flat - s * plane) // ws_
                xs[ty, tx] = flat % ws_
            d, l = _distance(target, tweight, wsum, ty, tx, sources, idx[ty, tx], ys[ty, tx],
                             xs[ty, tx], r, scale_inv, loc_coef, np.inf)
            dist[ty, tx] = d
            lam[ty, tx] = l
    for it in range(iterations):
        iteration_key = _subkey(stream, it + 1)
        step = 1 if it % 2 == 0 else -1
        y0 = 0 if step == 1 else height - 1
        x0 = 0 if step == 1 else width - 1
        for iy in range(height):
            ty = y0 + step * iy
            for ix in range(width):
                tx = x0 + step * ix
                if not tmask[ty, tx]:
                    continue
                # propagation from the neighbour above / left (below / right on odd passes)
                ny = ty - step
                if 0 <= ny < height and tmask[ny, tx]:
                    s = idx[ny, tx]
                    cy = ys[ny, tx] + step
                    cx = xs[ny, tx]
                    if _allowed(bad, s, cy, cx, ty, tx, r, height, width):
                        _try(target, tweight, wsum, ty, tx, sources, s, cy, cx, r, scale_inv,
                             loc_coef, idx, ys, xs, dist, lam)
                nx = tx - step
                if 0 <= nx < width and tmask[ty, nx]:
                    s = idx[ty, nx]
                    cy = ys[ty, nx]
                    cx = xs[ty, nx] + step
                    if _allowed(bad, s, cy, cx, ty, tx, r, height, width):
                        _try(target, tweight, wsum, ty, tx, sources, s, cy, cx, r, scale_inv,
                             loc_coef, idx, ys, xs, dist, lam)
                # random search: per radius `samples` tries in the current source and as many in
                # a source drawn at random (matches can jump between the aligned sources)
                key = _pixel_key(iteration_key, oy + ty, ox + tx)
                draw = 0
                w = search_radius
                while w >= 1:
                    for k in range(2 * samples):
                        if k % 2 == 0:
                            s = idx[ty, tx]
                        else:
                            s = _uniform_int(key, draw, 0, n_src)
                            draw += 1
                        cy = ys[ty, tx] + _uniform_int(key, draw, -w, w + 1)
                        cx = xs[ty, tx] + _uniform_int(key, draw + 1, -w, w + 1)
                        draw += 2
                        cy = min(max(cy, 0), hs - 1)
                        cx = min(max(cx, 0), ws_ - 1)
                        if _allowed(bad, s, cy, cx, ty, tx, r, height, width):
                            _try(target, tweight, wsum, ty, tx, sources, s, cy, cx, r,
                                 scale_inv, loc_coef, idx, ys, xs, dist, lam)
                    w //= 2


@njit(cache=True, nogil=True)
def _brute_force_kernel(target, tweight, wsum, tmask, sources, bad, r, scale_inv, loc_coef,
                        idx, ys, xs, dist, lam):  # pragma: no cover - numba
    """Exact search over every allowed centre (first minimum in (s, y, x) order wins)."""
    height, width = tmask.shape
    n_src, hs, ws_ = bad.shape[0], bad.shape[1] - 1, bad.shape[2] - 1
    for ty in range(height):
        for tx in range(width):
            if not tmask[ty, tx]:
                continue
            best = np.inf
            for s in range(n_src):
                for sy in range(hs):
                    for sx in range(ws_):
                        if not _allowed(bad, s, sy, sx, ty, tx, r, height, width):
                            continue
                        d, l = _distance(target, tweight, wsum, ty, tx, sources, s, sy, sx, r,
                                         scale_inv, loc_coef, best)
                        if d < best:
                            best = d
                            idx[ty, tx] = s
                            ys[ty, tx] = sy
                            xs[ty, tx] = sx
                            dist[ty, tx] = d
                            lam[ty, tx] = l


@njit(cache=True, nogil=True)
def _vote_kernel(target, idx, ys, xs, lam, weights, sources, r, out_mask):  # pragma: no cover
    """Weighted sums of the matched source pixels over all windows covering each pixel."""
    height, width, channels = target.shape
    acc = np.zeros((height, width, channels), dtype=np.float64)
    wacc = np.zeros((height, width), dtype=np.float64)
    for ty in range(height):
        for tx in range(width):
            s = idx[ty, tx]
            if s < 0:
                continue
            w = weights[ty, tx]
            if w == 0.0:
                continue
            wl = w * lam[ty, tx]
            for dy in range(-r, r + 1):
                yy = ty + dy
                if yy < 0 or yy >= height:
                    continue
                for dx in range(-r, r + 1):
                    xx = tx + dx
                    if xx < 0 or xx >= width or not out_mask[yy, xx]:
                        continue
                    for c in range(channels):
                        acc[yy, xx, c] += wl * sources[s, ys[ty, tx] + dy, xs[ty, tx] + dx, c]
                    wacc[yy, xx] += w
    out = target.copy()
    for yy in range(height):
        for xx in range(width):
            if out_mask[yy, xx] and wacc[yy, xx] > 0.0:
                for c in range(channels):
                    out[yy, xx, c] = acc[yy, xx, c] / wacc[yy, xx]
    return out, wacc


# --------------------------------------------------------------------------------------------
# input preparation
# --------------------------------------------------------------------------------------------

def _as_stack(sources: np.ndarray) -> np.ndarray:
    sources = np.asarray(sources, dtype=np.float32)
    if sources.ndim == 3:
        sources = sources[None]
    if sources.ndim != 4:
        raise ValueError(f"sources must be (S, Hs, Ws, C) or (Hs, Ws, C), got {sources.shape}")
    return np.ascontiguousarray(sources)


def candidate_centres(source_valid: np.ndarray, radius: int) -> np.ndarray:
    """Source centres whose whole window lies inside the image and is valid (paper sec. 4.1:
    highlight pixels are removed from the texture references).

    Parameters
    ----------
    source_valid : (S, Hs, Ws) bool, pixels that may be copied.
    radius : window radius r.

    Returns
    -------
    (S, Hs, Ws) bool, True where a window of radius ``radius`` centred there is a candidate.
    """
    valid = np.ascontiguousarray(np.asarray(source_valid, dtype=bool))
    return _source_tables(np.zeros(valid.shape + (1,), np.float32), valid, int(radius))[1]


@njit(cache=True, nogil=True)
def _source_tables(sources, valid, r):  # pragma: no cover - numba
    """The integral image ``bad`` (S, Hs + 1, Ws + 1) of the source pixels that may not be
    copied (not ``valid`` or not finite in some channel), and ``ok`` (S, Hs, Ws): the centres
    whose whole window of radius ``r`` is inside the source and free of them."""
    n_src, height, width, channels = sources.shape
    bad = np.zeros((n_src, height + 1, width + 1), np.int64)
    for s in range(n_src):
        for y in range(height):
            row = 0
            for x in range(width):
                usable = valid[s, y, x]
                for c in range(channels):
                    usable = usable and np.isfinite(sources[s, y, x, c])
                row += 0 if usable else 1
                bad[s, y + 1, x + 1] = bad[s, y, x + 1] + row
    ok = np.zeros((n_src, height, width), np.bool_)
    for s in range(n_src):
        for y in range(r, height - r):
            for x in range(r, width - r):
                ok[s, y, x] = (bad[s, y + r + 1, x + r + 1] - bad[s, y - r, x + r + 1]
                               - bad[s, y + r + 1, x - r] + bad[s, y - r, x - r]) == 0
    return bad, ok


def _prepare(target, sources, radius, target_mask, target_weight, source_valid, locality):
    target = np.ascontiguousarray(np.asarray(target, dtype=np.float32))
    if target.ndim == 2:
        target = target[..., None]
    sources = _as_stack(sources)
    if sources.shape[-1] != target.shape[-1]:
        raise ValueError(f"target has {target.shape[-1]} channels, sources {sources.shape[-1]}")
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    height, width = target.shape[:2]
    tmask = np.ones((height, width), bool) if target_mask is None else np.asarray(target_mask, bool)
    tweight = (np.ones((height, width), np.float32) if target_weight is None
               else np.ascontiguousarray(np.asarray(target_weight, dtype=np.float32)))
    if tmask.shape != (height, width) or tweight.shape != (height, width):
        raise ValueError("target_mask and target_weight must be (H, W) like the target")
    valid = (np.ones(sources.shape[:3], bool) if source_valid is None
             else np.asarray(source_valid, bool).reshape(sources.shape[:3]))
    bad, ok = _source_tables(sources, np.ascontiguousarray(valid), int(radius))
    size = 2 * radius + 1
    wsum = np.ascontiguousarray(
        _box_sum(tweight.astype(np.float64), size))   # target weights per (clipped) window
    loc_coef = float(locality) / float(height * width)
    return target, sources, np.ascontiguousarray(tmask), tweight, wsum, ok, bad, loc_coef


def _box_sum(image: np.ndarray, size: int) -> np.ndarray:
    """Sum over a size x size window, zero outside the image (integral image)."""
    r = size // 2
    padded = np.pad(image, r + 1, mode="constant")
    integral = padded.cumsum(0).cumsum(1)
    h, w = image.shape
    return (integral[size:size + h, size:size + w] - integral[:h, size:size + w]
            - integral[size:size + h, :w] + integral[:h, :w])


def _empty_nnf(height, width):
    return (np.full((height, width), -1, np.int32), np.full((height, width), -1, np.int32),
            np.full((height, width), -1, np.int32), np.full((height, width), np.inf, np.float32),
            np.ones((height, width), np.float32))


def _finish(tmask, idx, ys, xs, dist, lam) -> NNF:
    unmatched = ~tmask
    idx[unmatched] = -1
    ys[unmatched] = -1
    xs[unmatched] = -1
    dist[unmatched] = np.inf
    lam[unmatched] = 1.0
    return NNF(index=idx, y=ys, x=xs, distance=dist, scale=lam)


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------

def patchmatch(target: np.ndarray, sources: np.ndarray, radius: int = 3, iterations: int = 5,
               target_mask: np.ndarray | None = None, target_weight: np.ndarray | None = None,
               source_valid: np.ndarray | None = None, locality: float = 0.0,
               scale_invariant: bool = False, search_radius: int | None = None, seed: int = 0,
               init: NNF | None = None, samples: int = 1, image: int = 0,
               origin: tuple[int, int] = (0, 0), pass_index: int = 0) -> NNF:
    """Approximate nearest-neighbour field from target windows to source windows (PatchMatch,
    Barnes et al. 2009), the window lookup of paper sections 4.1 and 6.2.

    Parameters
    ----------
    target : (H, W, C) float32 image whose windows are matched.
    sources : (S, Hs, Ws, C) float32 stack of source images (or one (Hs, Ws, C) image).
    radius : window radius r; windows are (2r + 1)^2 pixels. Default 3 (7x7).
    iterations : propagation + random-search passes, scan order alternating. Default 5.
    target_mask : (H, W) bool, target centres that need a match. Default all.
    target_weight : (H, W) float32 per-pixel weight in the distance, 0 = unknown. Default 1.
    source_valid : (S, Hs, Ws) bool, pixels that may be copied; a source window is a candidate
        only if all its pixels (under the clipped target window, see the module docstring) are
        inside the source and valid. Non-finite source pixels are invalid. Default all valid.
    locality : weight of the term favouring close-by source windows (paper sec. 4.1):
        ``locality * ((ty - sy)^2 + (tx - sx)^2) / (H * W)`` added to the distance. Default 0.
    scale_invariant : match up to an intensity scale ``lam = <T, I>/<I, I>`` (paper sec. 6.2).
    search_radius : starting radius of the random search, halved down to 1.
        Default ``max(Hs, Ws)``.
    seed : the run's seed. The random initialisation and search of a pixel draw from a
        counter-based generator keyed by ``(seed, image, pass_index, iteration, y, x, draw)``
        (module docstring), so the result is deterministic for the key and a pixel's draws do
        not depend on how the image is split into calls.
    init : an NNF of the same target size to start from (e.g. the previous iteration's);
        entries that are not valid candidates are re-initialised at random.
    samples : random-search tries per radius, each in the current source and in a random one.
        Default 1.
    image : which image of the capture (or of the synthesised set) the target belongs to, in
        the key of the draws. Default 0.
    origin : (row, column) of the target's top-left pixel in the whole image, so that a tile
        or crop keys its pixels as the whole image does. Default (0, 0).
    pass_index : the caller's count of calls on the same image (EM iteration, pyramid level),
        so that every call draws fresh numbers. Default 0.

    Returns
    -------
    NNF with index/y/x of the matched source centre, its distance and scale.
    """
    target, sources, tmask, tweight, wsum, ok, bad, loc_coef = _prepare(
        target, sources, radius, target_mask, target_weight, source_valid, locality)
    height, width = tmask.shape
    candidates = np.flatnonzero(ok)
    if candidates.size == 0:
        raise ValueError("no source window of radius %d is fully valid and inside a source"
                         % radius)
    if init is not None:
        if init.index.shape != (height, width):
            raise ValueError(f"init NNF is {init.index.shape}, target is {(height, width)}")
        idx, ys, xs = (np.array(a, dtype=np.int32) for a in (init.index, init.y, init.x))
        dist = np.full((height, width), np.inf, np.float32)
        lam = np.ones((height, width), np.float32)
    else:
        idx, ys, xs, dist, lam = _empty_nnf(height, width)
    if search_radius is None:
        search_radius = max(sources.shape[1], sources.shape[2])
    oy, ox = (int(v) for v in origin)
    if min(oy, ox, int(image), int(pass_index)) < 0:
        raise ValueError(f"image, origin and pass_index must be >= 0, got image={image}, "
                         f"origin={tuple(origin)}, pass_index={pass_index}")
    stream = np.uint64(_stream_key(np.uint64(int(seed) & _UINT64), np.int64(image),
                                   np.int64(pass_index)))
    _patchmatch_kernel(target, tweight, wsum, tmask, sources, bad, candidates, int(radius),
                       int(iterations), bool(scale_invariant), loc_coef, int(search_radius),
                       int(samples), stream, np.int64(oy), np.int64(ox), idx, ys, xs, dist, lam)
    return _finish(tmask, idx, ys, xs, dist, lam)


def brute_force_nnf(target: np.ndarray, sources: np.ndarray, radius: int = 3,
                    target_mask: np.ndarray | None = None,
                    target_weight: np.ndarray | None = None,
                    source_valid: np.ndarray | None = None, locality: float = 0.0,
                    scale_invariant: bool = False) -> NNF:
    """Exact nearest-neighbour field by exhaustive search, same distance as :func:`patchmatch`
    (paper sections 4.1 and 6.2); the reference the PatchMatch tests compare against.

    Parameters
    ----------
    target, sources, radius, target_mask, target_weight, source_valid, locality,
    scale_invariant : as in :func:`patchmatch`.

    Returns
    -------
    NNF of the exact optimum (ties: the first in source, row, column order).
    """
    target, sources, tmask, tweight, wsum, ok, bad, loc_coef = _prepare(
        target, sources, radius, target_mask, target_weight, source_valid, locality)
    if not ok.any():
        raise ValueError("no source window of radius %d is fully valid and inside a source"
                         % radius)
    idx, ys, xs, dist, lam = _empty_nnf(*tmask.shape)
    _brute_force_kernel(target, tweight, wsum, tmask, sources, bad, int(radius),
                        bool(scale_invariant), loc_coef, idx, ys, xs, dist, lam)
    return _finish(tmask, idx, ys, xs, dist, lam)


def similarity_weights(nnf: NNF, sigma_percentile: float = 75.0) -> np.ndarray:
    """Wexler et al.'s similarity ``s = exp(-d / (2 sigma^2))`` of each match (paper sec. 6.2),
    with ``sigma^2`` the ``sigma_percentile`` percentile of the matched distances.

    The weights are divided by ``exp(-d_min / (2 sigma^2))`` (a common factor, which cancels in
    the vote) so they cannot all underflow.

    Parameters
    ----------
    nnf : field whose matched entries are weighted.
    sigma_percentile : percentile of the distances taken as sigma^2. Default 75 (Wexler).

    Returns
    -------
    (H, W) float64 weights, 0 where unmatched.
    """
    matched = nnf.matched
    weights = np.zeros(nnf.index.shape, np.float64)
    if not matched.any():
        return weights
    d = nnf.distance[matched].astype(np.float64)
    sigma2 = float(np.percentile(d, sigma_percentile))
    sigma2 = max(sigma2, 1e-6 * float(d.mean()), 1e-30)
    weights[matched] = np.exp(-(d - d.min()) / (2.0 * sigma2))
    return weights


def vote(nnf: NNF, sources: np.ndarray, target: np.ndarray, out_mask: np.ndarray,
         radius: int = 3, sigma_percentile: float = 75.0,
         weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Similarity-weighted voting, paper eq. (3) after Wexler et al.: each pixel of ``out_mask``
    becomes the weighted mean, over all matched windows covering it, of the (scaled) source
    pixel the window puts there.

    Parameters
    ----------
    nnf : matches of the target windows (from :func:`patchmatch`).
    sources : the (S, Hs, Ws, C) stack the NNF refers to.
    target : (H, W, C) current estimate; pixels outside ``out_mask`` (and pixels no window
        covers) are returned unchanged.
    out_mask : (H, W) bool, pixels to update.
    radius : window radius the NNF was computed with. Default 3.
    sigma_percentile : see :func:`similarity_weights`. Default 75.
    weights : (H, W) per-window weights overriding the similarity weights.

    Returns
    -------
    (updated image (H, W, C) float32, total vote weight per pixel (H, W) float64).
    """
    sources = _as_stack(sources)
    target = np.ascontiguousarray(np.asarray(target, dtype=np.float32))
    if weights is None:
        weights = similarity_weights(nnf, sigma_percentile)
    return _vote_kernel(target, nnf.index, nnf.y, nnf.x, nnf.scale.astype(np.float64),
                        np.ascontiguousarray(weights, dtype=np.float64), sources, int(radius),
                        np.ascontiguousarray(out_mask, dtype=np.bool_))
