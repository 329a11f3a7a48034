"""Shadow-map interpolation by level-set image blending (paper section 5.2, Whitaker 2000).

Given the binary shadow maps ``S_i`` and ``S_j`` of two neighbouring light directions, the
shadow map of the half-way direction is the *meeting image* of two images evolved towards each
other (Whitaker, "A level-set approach to image blending", IEEE TIP 9(11), 2000)::

    du/dt = |grad u| (v - u),        u(0) = G_sigma * S_i
    dv/dt = |grad v| (u - v),        v(0) = G_sigma * S_j

re-quantised at 0.5. Why it gives the half-way shape: a level set ``{u = c}`` moves along its
normal with speed ``-u_t / |grad u|``; with ``u_t = |grad u| (v - u)`` the lit region of ``u``
grows where ``v > u`` (inside the other map's lit region) and shrinks where ``v < u``, each front
at speed ``|v - u|`` (about 1/2 on the 0.5 level set, while the other map is still saturated
there). Both fronts move towards each other at the same speed, so in 1-D a step at ``a`` and a
step at ``b`` meet exactly at ``(a + b) / 2``; in 2-D a translated blob meets close to its
half-way position. Pixels where the two images agree never change (``u_t = v_t = 0`` where
``u = v``), so fixed structures stay fixed, and only the region where the maps differ has to be
evolved. The equations are symmetric under ``u -> 1 - u``, so evolving the lit region (``S = 1``
lit, the convention here) or the shadow region is the same computation.

As in the paper (section 5.2), the gradient uses **central differences** instead of Whitaker's
up-wind scheme; time stepping is explicit Euler. Implementation choices, each measured in
``tests/test_levelset.py``:

* ``dt = 1`` (default). Explicit Euler with central differences is only conditionally
  stable here: on discs moving 9 px it stayed bounded with a monotonically decreasing
  ``mean |u - v|`` (and the same blend as ``dt = 0.1``) whenever ``dt * max |grad u| <= 0.54``,
  for pre-smoothing sigma 0, 0.5, 1 and 2, and blew up (values far outside [0, 1]) from
  products of 0.72-1.15 on. With sigma = 1 (``max |grad| = 0.36``) that is stable up to
  ``dt = 1.5`` (0.54 / 0.36) and unstable at 2, matching METHOD.md's "stable up to dt ~1".
  :func:`stable_dt` caps any requested ``dt`` at ``STABILITY_LIMIT / max |grad|`` (0.5, so
  ``dt <= 1.39`` at sigma = 1) so sharper inputs stay stable too; ``dt = 1`` (a product of
  0.36) converges on a disc moving 9 px in 75 steps (0.5 took 132). Until issue 14 it was 0.5
  with a cap of 300 steps: ``dt = 1`` with 150 evolves as long in half the steps, which moves
  the re-quantised blend in 1.2 % of the evolving pixels (0.5 against 0.25 moves 0.3 %) and
  no benchmark figure by more than 0.02 dB (docs/decisions.md, "level-set time step"). No
  clamping, narrow band or speed normalisation was necessary.
* Stopping is a convergence test, not a fixed count: the mean ``|u - v|`` over the pixels where
  the smoothed inputs differ falls below ``tolerance``, or stops decreasing (relative decrease
  below ``min_decrease`` in one step), or ``max_iterations`` (150) is reached. The fronts meet
  long before ``mean |u - v|`` reaches the tolerance (the rest is a slow asymptotic approach in
  flat regions, where ``|grad u|`` is small), so the cap costs nothing: on the 453x211,
  230-light analytic capture (169 edges; 4 % of them ran into the former cap of 2000 and took
  24 % of the time) the re-quantised blend after 300 steps (of ``dt = 0.5``) differs from
  the one after 2000 in no pixel, after 100 steps in at most 0.09 % of the pixels where the
  maps differ, and the level sets take 40 % less time. 150 steps of ``dt = 1`` move a front
  by 75-150 px.
* On real captures neither rule stops a blend before the cap: on an interior 512-px tile
  of the 1 MP analytic capture (a 768-px shadow window, 60 lights) every one of its 219
  blends ran 150 steps. Our addition, ``settle_steps`` (10): every 10 steps the re-quantised
  meeting image is compared with the one 10 steps before, and the evolution stops when no
  pixel changed. The blend is what it would be at 150 steps but for pixels whose meeting
  value crosses 0.5 again later: 23 pixels over 73 of those blends, which took 25 % fewer
  steps and 16 % less time (the fronts of far-moving shadows still move after 100 steps:
  their meeting images last changed after 111 steps at the median); on the tests' discs
  the blends are the same in a third to a fifth of the steps. ``settle_steps = 0`` is
  METHOD.md's rule alone (docs/decisions.md, "level-set settling").
* Only the bounding box of the differing pixels, plus the smoothing support, is evolved,
  and within it only the pixels where the smoothed maps differ are visited (elsewhere
  both time derivatives are zero for ever): the same numbers as a sweep of the whole box, in
  two thirds of the time on a 512x512 crop of the 1 MP analytic capture (166 edges, 48 -> 31
  s; 18 % of the box differs) and of ``benchmarks/kernel_speed.py``'s 48-shadow row.
* Pixels where the two input maps agree keep their common value (``keep_agreement``), so the
  blended shadow lies between the intersection and the union of the two shadows, as a moving
  convex shadow does. On the analytic discs and ellipses of the tests this changes no pixel;
  it keeps thin features both maps share (a 1 px shadow line), which the re-quantised
  pre-smoothing would otherwise erase near a moving boundary.

Known failure (paper section 7.1): a shadow moving by more than about half its width shrinks in
the blend, and shadows that do not overlap at all blend to nothing (each front sees only the
other map's *lit* region and retreats). It is intrinsic to the equations, not to the
discretisation: fronts move along their normals and meet where the distances to both boundaries
are equal, so two discs of radius ``r`` whose centres are ``d`` apart blend to the ellipse
``|p - c_i| + |p - c_j| = 2 r`` (semi-axes ``r`` and ``sqrt(r^2 - d^2 / 4)``, area share
``sqrt(1 - (d / 2r)^2)``: 0.92 at 0.4 widths, 0.80 at 0.6, 0 at 1.0; measured IoU with it
>= 0.95). :func:`blend_shadow_maps` detects this per connected
shadow component and reports it in :class:`BlendInfo` (``vanished``, ``warning``) instead of
hiding it; :func:`overlap_ratio` is the cheap pre-check.

Why hand-written: no maintained Python library implements Whitaker's level-set image blending
(scikit-image's level sets are segmentation (Chan-Vese, morphological snakes), not two coupled
evolving images); the scheme is a few lines of numba.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit
from scipy import ndimage

from relume.config import DEFAULTS

#: The defaults of the blend: the configuration's ``level_sets`` section.
_BLEND = DEFAULTS.level_sets
#: Largest ``dt * max |grad u|`` allowed (:func:`stable_dt`): a property of the numerical
#: scheme (measured, see :func:`stable_dt`), not a setting of the method.
STABILITY_LIMIT = 0.5
#: Moving pixels of a row fewer than this many pixels apart are stepped as one run
#: (:func:`_row_runs`): the still pixels between them cost a wasted update each, but a longer
#: run vectorises (a property of the implementation, not a setting of the method; it never
#: changes a number).
RUN_GAP = 8


@dataclass
class BlendInfo:
    """Diagnostics of one :func:`blend_shadow_maps` call.

    Attributes
    ----------
    iterations : time steps taken (0 when the inputs agree everywhere after smoothing).
    dt : the time step used (the requested one, capped by :func:`stable_dt`).
    mean_difference : final mean ``|u - v|`` over the evolved (initially differing) pixels.
    converged : ``mean_difference < tolerance``.
    stalled : stopped because ``mean |u - v|`` stopped decreasing (before reaching tolerance).
    settled : stopped because the re-quantised meeting image was what it had been
        ``settle_steps`` steps before (before reaching tolerance or the step limit).
    vanished : some shadow component shrank below ``shrink_limit`` of its expected area (paper
        section 7.1: too little overlap between the two shadows).
    warning : human-readable description of the vanished components, or None.
    area_i, area_j, area_blend : shadow areas (pixels, ``~lit``) of the inputs and the blend.
    overlap : :func:`overlap_ratio` of the two shadow maps.
    box : ``(top, bottom, left, right)`` of the evolved window (empty when nothing evolved).
    components : per reported shadow component ``(area_i, area_j, area_blend)``.
    """

    iterations: int = 0
    dt: float = _BLEND.dt
    mean_difference: float = 0.0
    converged: bool = True
    stalled: bool = False
    settled: bool = False
    vanished: bool = False
    warning: str | None = None
    area_i: int = 0
    area_j: int = 0
    area_blend: int = 0
    overlap: float = 1.0
    box: tuple[int, int, int, int] = (0, 0, 0, 0)
    components: list[tuple[int, int, int]] = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# The evolution (numba)
# --------------------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _moving_pixels(u, v):  # pragma: no cover - numba
    """The flat indices, in raster order, of the pixels where ``u != v`` (int32)."""
    uf, vf = u.ravel(), v.ravel()
    count = 0
    for p in range(uf.size):
        if uf[p] != vf[p]:
            count += 1
    moving = np.empty(count, np.int32)
    k = 0
    for p in range(uf.size):
        if uf[p] != vf[p]:
            moving[k] = p
            k += 1
    return moving


@njit(cache=True, nogil=True)
def _row_runs(moving, h, w, gap):  # pragma: no cover - numba
    """The moving pixels off the window's border as runs along rows, and those on it.

    Returns ``runs`` (r, 2) int32, the flat ``[start, stop)`` of each run, inside one row's
    columns ``1 .. w - 2`` of a row ``1 .. h - 2``: moving pixels of a row fewer than ``gap``
    pixels apart share a run (the still pixels between them are updated to what they are);
    and ``border`` (b,) int32, the flat indices of the moving pixels on the window's border,
    whose clamped neighbours a run's fixed offsets cannot give."""
    runs = np.empty((moving.size, 2), np.int32)
    border = np.empty(moving.size, np.int32)
    n_runs = n_border = 0
    for k in range(moving.size):
        p = moving[k]
        r = p // w
        c = p - r * w
        if r == 0 or r == h - 1 or c == 0 or c == w - 1:
            border[n_border] = p
            n_border += 1
        elif n_runs > 0 and (runs[n_runs - 1, 1] - 1) // w == r and \
                p - runs[n_runs - 1, 1] < gap:
            runs[n_runs - 1, 1] = p + 1
        else:
            runs[n_runs, 0] = p
            runs[n_runs, 1] = p + 1
            n_runs += 1
    return runs[:n_runs].copy(), border[:n_border].copy()


@njit(cache=True, nogil=True, inline="always")
def _speed(dt, right, left, below, above):  # pragma: no cover - numba
    """``dt |grad|`` of a pixel from its four neighbours' values (central differences of
    float32 values, in float64)."""
    gx = 0.5 * (right - left)
    gy = 0.5 * (below - above)
    return dt * np.sqrt(gx * gx + gy * gy)


@njit(cache=True, nogil=True)
def _step_run(uf, vf, u_next, v_next, start, stop, w, dt):  # pragma: no cover - numba
    """One Euler step of the pixels ``start .. stop - 1`` of a row, away from the border
    (neighbours at fixed offsets, so the loop vectorises). A still pixel (``u == v``) is
    given its own value back: its step is ``(...) * 0``."""
    u, v = uf[start:stop], vf[start:stop]
    u_right, u_left = uf[start + 1:stop + 1], uf[start - 1:stop - 1]
    u_below, u_above = uf[start + w:stop + w], uf[start - w:stop - w]
    v_right, v_left = vf[start + 1:stop + 1], vf[start - 1:stop - 1]
    v_below, v_above = vf[start + w:stop + w], vf[start - w:stop - w]
    u_out, v_out = u_next[start:stop], v_next[start:stop]
    for i in range(stop - start):
        d = v[i] - u[i]
        u_out[i] = u[i] + _speed(dt, u_right[i], u_left[i], u_below[i], u_above[i]) * d
        v_out[i] = v[i] - _speed(dt, v_right[i], v_left[i], v_below[i], v_above[i]) * d


@njit(cache=True, nogil=True)
def _step_border_pixel(uf, vf, u_next, v_next, p, h, w, dt):  # pragma: no cover - numba
    """One Euler step of the pixel ``p`` on the window's border (clamped neighbours: the
    replicated border of the central differences)."""
    r = p // w
    c = p - r * w
    right, left = r * w + min(c + 1, w - 1), r * w + max(c - 1, 0)
    below, above = min(r + 1, h - 1) * w + c, max(r - 1, 0) * w + c
    d = vf[p] - uf[p]
    u_next[p] = uf[p] + _speed(dt, uf[right], uf[left], uf[below], uf[above]) * d
    v_next[p] = vf[p] - _speed(dt, vf[right], vf[left], vf[below], vf[above]) * d


@njit(cache=True, nogil=True)
def _evolve(u, v, active, dt, tolerance, max_iterations, min_decrease,
            settle_steps=0, run_gap=RUN_GAP):  # pragma: no cover
    """Explicit Euler steps of ``u_t = |grad u| (v - u)``, ``v_t = |grad v| (u - v)`` (central
    differences, replicated border) until ``mean |u - v|`` over ``active`` pixels is below
    ``tolerance`` or stops decreasing, or (``settle_steps`` > 0) the re-quantised meeting
    image ``(u + v) / 2 >= 0.5`` is in every pixel what it was ``settle_steps`` steps before
    (compared every ``settle_steps`` steps: a check in every step made each step a third
    slower).
    Both images are updated from the same old values (symmetric). Returns the evolved ``u``,
    ``v``, the number of steps and the per-step history of ``mean |u - v|`` (entry 0 =
    initial).

    Only the pixels where ``u != v`` at the start are visited (:func:`_moving_pixels`): where
    the two images agree both time derivatives are zero, so such a pixel never changes and
    adds exactly 0 to the sum. They are stepped as runs along rows (:func:`_row_runs`,
    :func:`_step_run`), the few on the window's border one by one, and the sum is then taken
    over them in raster order: the numbers are those of a sweep over the whole window, in
    raster order (module docstring: two thirds of the time on a real capture's edges; the
    runs then take less than half of that, docs/decisions.md "level-set kernel")."""
    h, w = u.shape
    n_active = 0
    total = 0.0
    for r in range(h):
        for c in range(w):
            if active[r, c]:
                n_active += 1
                total += abs(u[r, c] - v[r, c])
    history = np.zeros(max_iterations + 1, dtype=np.float64)
    history[0] = total / max(n_active, 1)
    if history[0] < tolerance:
        return u, v, 0, history[:1]
    moving = _moving_pixels(u, v)
    runs, border = _row_runs(moving, h, w, run_gap)
    counted = active.ravel()
    n_summed = 0
    for k in range(moving.size):
        n_summed += counted[moving[k]]
    summed = np.empty(n_summed, np.int32)     # the moving pixels of the mean, in raster order
    n_summed = 0
    for k in range(moving.size):
        if counted[moving[k]]:
            summed[n_summed] = moving[k]
            n_summed += 1
    uf, vf = u.ravel(), v.ravel()
    u_next, v_next = uf.copy(), vf.copy()
    # the blend's re-quantised pixel: (u + v) / 2 >= 0.5 in float32 is u + v >= 1
    meeting = np.empty(moving.size, np.bool_)
    for k in range(moving.size):
        meeting[k] = uf[moving[k]] + vf[moving[k]] >= 1.0
    steps = 0
    for it in range(max_iterations):
        for k in range(runs.shape[0]):
            _step_run(uf, vf, u_next, v_next, runs[k, 0], runs[k, 1], w, dt)
        for k in range(border.size):
            _step_border_pixel(uf, vf, u_next, v_next, border[k], h, w, dt)
        total = 0.0
        for k in range(summed.size):
            total += abs(u_next[summed[k]] - v_next[summed[k]])
        uf, u_next = u_next, uf
        vf, v_next = v_next, vf
        steps = it + 1
        history[steps] = total / max(n_active, 1)
        if history[steps] < tolerance:
            break
        if history[steps] > history[steps - 1] * (1.0 - min_decrease):
            break
        if settle_steps > 0 and steps % settle_steps == 0 and _settled(uf, vf, moving, meeting):
            break
    return uf.reshape(h, w), vf.reshape(h, w), steps, history[:steps + 1]


@njit(cache=True, nogil=True)
def _settled(uf, vf, moving, meeting):  # pragma: no cover - numba
    """Whether the re-quantised meeting image of the ``moving`` pixels equals ``meeting``,
    which is then updated to it."""
    same = True
    for k in range(moving.size):
        meets = uf[moving[k]] + vf[moving[k]] >= 1.0
        if meets != meeting[k]:
            meeting[k] = meets
            same = False
    return same


def max_gradient(a: np.ndarray) -> float:
    """Largest central-difference gradient norm ``|grad a|`` of an image (0 for a constant)."""
    a = np.asarray(a, dtype=np.float32)
    gx = np.zeros_like(a)
    gy = np.zeros_like(a)
    gx[:, 1:-1] = 0.5 * (a[:, 2:] - a[:, :-2])
    gy[1:-1] = 0.5 * (a[2:] - a[:-2])
    return float(np.sqrt(gx * gx + gy * gy).max()) if a.size else 0.0


def stable_dt(u: np.ndarray, v: np.ndarray, dt: float = _BLEND.dt,
              limit: float = STABILITY_LIMIT) -> float:
    """``dt`` capped so that ``dt * max |grad| <= limit`` over both images.

    Measured (``tests/test_levelset.py``, discs moving 9 px): the central-difference scheme
    stayed bounded and monotone for ``dt * max|grad u| <= 0.54`` at every pre-smoothing
    sigma in {0, 0.5, 1, 2}, and blew up first at products between 0.72 and 1.15; the cap at
    0.5 keeps every tested case in the stable range. For sigma = 1 (``max |grad| = 0.36``) it
    allows ``dt <= 0.5 / 0.36 = 1.39``, so the default ``dt = 1`` is unaffected.
    """
    g = max(max_gradient(u), max_gradient(v))
    return float(dt) if g <= 0 else float(min(dt, limit / g))


def evolve(u0: np.ndarray, v0: np.ndarray, dt: float = _BLEND.dt,
           tolerance: float = _BLEND.tolerance, max_iterations: int = _BLEND.max_iterations,
           min_decrease: float = _BLEND.min_decrease,
           active: np.ndarray | None = None, settle_steps: int = _BLEND.settle_steps
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whitaker's coupled level-set evolution with central differences (paper section 5.2).

    Parameters
    ----------
    u0, v0 : (H, W) float images in [0, 1] (smoothed masks).
    dt : explicit time step (default 1; see the module docstring for stability).
    tolerance : stop when the mean ``|u - v|`` over ``active`` is below it (default 1e-3).
    max_iterations : hard limit on the number of steps (default 150).
    min_decrease : stop when the mean ``|u - v|`` decreases by less than this relative amount
        in one step (it stopped decreasing; default 1e-5).
    active : (H, W) bool pixels over which the mean is taken; default where ``u0 != v0``.
    settle_steps : every this many steps, stop when the re-quantised meeting image
        ``(u + v) / 2 >= 0.5`` is in every pixel what it was this many steps before (default
        10; 0 never stops so; our addition, see the module docstring).

    Returns
    -------
    u, v : (H, W) float32 evolved images.
    history : (steps + 1,) float64 mean ``|u - v|`` before each step and after the last.
    """
    return _evolve_at(u0, v0, stable_dt(u0, v0, dt), tolerance, max_iterations, min_decrease,
                      active, settle_steps)


def _evolve_at(u0, v0, dt, tolerance, max_iterations, min_decrease, active, settle_steps):
    """:func:`evolve` with a ``dt`` that is already stable (:func:`stable_dt`)."""
    u = np.ascontiguousarray(u0, dtype=np.float32).copy()
    v = np.ascontiguousarray(v0, dtype=np.float32).copy()
    if u.size >= 2 ** 31:
        raise ValueError(f"a level-set window of {u.shape} pixels is too large (< 2**31)")
    if active is None:
        active = u != v
    u, v, _, history = _evolve(u, v, np.ascontiguousarray(active), np.float32(dt),
                               float(tolerance), int(max_iterations), float(min_decrease),
                               int(settle_steps))
    return u, v, history


# --------------------------------------------------------------------------------------------
# Blending of two shadow maps
# --------------------------------------------------------------------------------------------

def smooth_mask(mask: np.ndarray, sigma: float = _BLEND.presmooth_sigma) -> np.ndarray:
    """Gaussian smoothing (kernel radius ``ceil(4 sigma)``, replicated border) of a bool mask,
    float32 in [0, 1]; ``sigma <= 0`` returns the mask as float32."""
    m = np.ascontiguousarray(mask, dtype=np.float32)
    if sigma <= 0:
        return m.copy()
    k = 2 * int(np.ceil(4 * sigma)) + 1
    return cv2.GaussianBlur(m, (k, k), sigma, borderType=cv2.BORDER_REPLICATE)


def overlap_ratio(shadow_i: np.ndarray, shadow_j: np.ndarray) -> float:
    """``|S_i & S_j| / min(|S_i|, |S_j|)`` of two bool *shadow* masks (True = shadow).

    1 when the smaller shadow lies inside the other, 0 when they do not overlap (the level-set
    blend then yields no shadow at all, paper section 7.1). 1 when either mask is empty.
    """
    a = int(np.count_nonzero(shadow_i))
    b = int(np.count_nonzero(shadow_j))
    if min(a, b) == 0:
        return 1.0
    return int(np.count_nonzero(shadow_i & shadow_j)) / min(a, b)


def blend_margin(presmooth_sigma: float = _BLEND.presmooth_sigma) -> int:
    """Pixels around the differences of two maps that :func:`blend_shadow_maps` evolves (twice
    the smoothing's support, plus 2)."""
    radius = int(np.ceil(4 * presmooth_sigma)) if presmooth_sigma > 0 else 0
    return 2 * radius + 2


def _difference_box(lit_i: np.ndarray, lit_j: np.ndarray, margin: int):
    """Bounding box ``(top, bottom, left, right)`` of ``lit_i != lit_j`` grown by ``margin``
    and clipped to the image, or None when the masks are equal."""
    rows = np.flatnonzero(np.any(lit_i != lit_j, axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(np.any(lit_i[rows[0]:rows[-1] + 1] != lit_j[rows[0]:rows[-1] + 1],
                                 axis=0))
    h, w = lit_i.shape
    return (int(max(rows[0] - margin, 0)), int(min(rows[-1] + 1 + margin, h)),
            int(max(cols[0] - margin, 0)), int(min(cols[-1] + 1 + margin, w)))


def differences_reaching(lit_i: np.ndarray, lit_j: np.ndarray, region: tuple[slice, slice],
                         margin: int) -> np.ndarray:
    """``lit_j`` with every difference from ``lit_i`` removed (set to ``lit_i``) but those of
    the components of ``lit_i != lit_j`` (grown by ``margin`` px, so that differences close
    enough to interact in a blend are one) that reach ``region`` (rows, columns slices).

    A blend changes a pixel only inside a difference component and its smoothing margin, so
    over ``region`` :func:`blend_shadow_maps` of ``lit_i`` and the result is that of
    ``lit_i`` and ``lit_j`` but for the stopping rule, which averages over the evolved box;
    the box then spans only what reaches ``region`` (a spatial tile's crop inside its window,
    :class:`relume.upsampling.ShadowWindow`).

    References
    ----------
    Paper section 5.2 (level-set blending), on a spatial tile (issue 14).
    """
    differ = np.asarray(lit_i, bool) != np.asarray(lit_j, bool)
    if not differ.any():
        return np.asarray(lit_j, bool)
    size = 2 * margin + 1
    grown = cv2.dilate(differ.view(np.uint8), np.ones((size, size), np.uint8)).astype(bool)
    labels, _ = ndimage.label(grown, structure=np.ones((3, 3), bool))
    reaching = np.unique(labels[region])
    keep = np.isin(labels, reaching[reaching > 0])
    return np.where(differ & ~keep, lit_i, lit_j)


def shadow_components(shadow_i: np.ndarray, shadow_j: np.ndarray, shadow_blend: np.ndarray,
                      min_area: int = _BLEND.min_component_area
                      ) -> list[tuple[int, int, int]]:
    """Per 8-connected component of ``shadow_i | shadow_j`` (the union), the shadow areas
    ``(area_i, area_j, area_blend)`` inside it; components with a mean input area below
    ``min_area`` pixels are left out."""
    labels, n = ndimage.label(shadow_i | shadow_j, structure=np.ones((3, 3), bool))
    if n == 0:
        return []
    counts = [np.bincount(labels[s], minlength=n + 1)[1:]
              for s in (shadow_i, shadow_j, shadow_blend)]
    out = []
    for a, b, c in zip(*counts):
        if 0.5 * (a + b) >= min_area:
            out.append((int(a), int(b), int(c)))
    return out


def _vanished(components, shrink_limit: float) -> list[tuple[int, int, int]]:
    """Components whose blended area is below ``shrink_limit`` of their mean input area."""
    return [(a, b, c) for a, b, c in components if c < shrink_limit * 0.5 * (a + b)]


def blend_shadow_maps(lit_i: np.ndarray, lit_j: np.ndarray,
                      presmooth_sigma: float = _BLEND.presmooth_sigma, dt: float = _BLEND.dt,
                      tolerance: float = _BLEND.tolerance,
                      max_iterations: int = _BLEND.max_iterations,
                      min_decrease: float = _BLEND.min_decrease,
                      shrink_limit: float = _BLEND.shrink_limit,
                      min_component_area: int = _BLEND.min_component_area,
                      keep_agreement: bool = _BLEND.keep_agreement,
                      settle_steps: int = _BLEND.settle_steps, return_info: bool = False):
    """The shadow map half way between two neighbouring light directions (paper section 5.2).

    Smooths both binary lit masks (``u(0) = G * S_i``, ``v(0) = G * S_j``), evolves them towards
    each other by Whitaker's level-set blending with central differences (:func:`evolve`) until
    they meet, and re-quantises the meeting image ``(u + v) / 2`` at 0.5. Only the bounding box
    of ``lit_i != lit_j`` (plus the smoothing support) is evolved; wherever the two inputs
    agree the output is their common value (``keep_agreement``). Exactly symmetric:
    ``blend(i, j) == blend(j, i)``.

    Parameters
    ----------
    lit_i, lit_j : (H, W) bool lit masks ``S`` (True = lit, False = shadow).
    presmooth_sigma : Gaussian sigma in pixels of the initial smoothing (default 1.0; the
        evolution needs a non-zero gradient across the mask edges).
    dt : explicit time step (default 1; capped where it would be unstable, see the module
        docstring).
    tolerance : convergence threshold on the mean ``|u - v|`` (default 1e-3).
    max_iterations : hard limit on the time steps (default 150; see the module docstring).
    min_decrease : relative decrease per step below which the evolution is considered to have
        stopped decreasing (default 1e-5).
    shrink_limit : a shadow component whose blended area is below this share of the mean of its
        input areas is reported as vanished (default 0.5).
    min_component_area : smaller shadow components (mean input area, pixels) are not reported.
    keep_agreement : where ``lit_i == lit_j`` keep that value (default True); False takes the
        re-quantised meeting image wherever the smoothed inputs differ.
    settle_steps : every this many steps, stop when the re-quantised meeting image is what
        it was this many steps before (default 10; 0: only ``tolerance``, ``min_decrease``
        and ``max_iterations`` stop it, METHOD.md's rule).
    return_info : also return a :class:`BlendInfo`.

    Returns
    -------
    (H, W) bool lit mask at the half-way direction, and the :class:`BlendInfo` when
    ``return_info``.
    """
    lit_i = np.asarray(lit_i, dtype=bool)
    lit_j = np.asarray(lit_j, dtype=bool)
    if lit_i.shape != lit_j.shape or lit_i.ndim != 2:
        raise ValueError(f"need two (H, W) masks of one shape, got {lit_i.shape} and "
                         f"{lit_j.shape}")
    out = lit_i.copy()
    info = BlendInfo()
    box = _difference_box(lit_i, lit_j, blend_margin(presmooth_sigma))
    if box is not None:
        t, b, l, r = box
        u0 = smooth_mask(lit_i[t:b, l:r], presmooth_sigma)
        v0 = smooth_mask(lit_j[t:b, l:r], presmooth_sigma)
        active = u0 != v0
        info.dt = stable_dt(u0, v0, dt)
        u, v, history = _evolve_at(u0, v0, info.dt, tolerance, max_iterations, min_decrease,
                                   active, settle_steps)
        blend = 0.5 * (u + v) >= 0.5
        window = out[t:b, l:r]
        if keep_agreement:
            differ = lit_i[t:b, l:r] != lit_j[t:b, l:r]
        else:
            differ = active
        window[differ] = blend[differ]
        info.iterations = len(history) - 1
        info.mean_difference = float(history[-1])
        info.converged = bool(history[-1] < tolerance)
        stopped_early = (not info.converged) and info.iterations < max_iterations
        info.stalled = stopped_early and bool(history[-1] > history[-2] * (1.0 - min_decrease))
        info.settled = stopped_early and not info.stalled
        info.box = box
    if return_info:
        shadow_i, shadow_j, shadow_k = ~lit_i, ~lit_j, ~out
        info.area_i = int(np.count_nonzero(shadow_i))
        info.area_j = int(np.count_nonzero(shadow_j))
        info.area_blend = int(np.count_nonzero(shadow_k))
        info.overlap = overlap_ratio(shadow_i, shadow_j)
        if box is not None:
            info.components = shadow_components(shadow_i, shadow_j, shadow_k,
                                                min_component_area)
            lost = _vanished(info.components, shrink_limit)
            if lost:
                info.vanished = True
                info.warning = (
                    f"{len(lost)} shadow component(s) shrank below {shrink_limit:.0%} of their "
                    "expected area in the level-set blend (the shadows move too far between the "
                    "two light directions; paper section 7.1): (area_i, area_j, area_blend) = "
                    + ", ".join(str(x) for x in lost))
        return out, info
    return out
