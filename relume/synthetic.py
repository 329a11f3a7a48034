"""An analytic renderer: a textured plane with spheres under distant point lights.

It makes synthetic captures with dense ground truth (the built-in example and the test
fixtures): cast and attached shadows that move with the light, highlights that glide over
glossy and near-mirror spheres, and bright *diffuse* texture patches that a highlight detector
must not mistake for specular.

Conventions (those of :mod:`relume.field`)
------------------------------------------
* A light direction ``l`` is the unit vector from the object towards the light; x to the image
  right, y to the image top, z towards the camera (z > 0 is the upper hemisphere).
* Orthographic camera looking down -z; the view vector is ``v = (0, 0, 1)``.
* World units are pixels. The plane ``z = 0`` fills the image: pixel ``(row, col)`` has its
  centre at ``x = col + 0.5 - W/2``, ``y = H/2 - (row + 0.5)``; row 0 is the top of the image
  (largest y). Sphere centres are at height ``z = radius`` (they rest on the plane), so the
  image position of a surface point ``(x, y, z)`` is ``col = x + W/2 - 0.5``,
  ``row = H/2 - y - 0.5``.

Shading model (per surface point with normal ``n``, light ``l``, half-vector
``h = normalise(l + v)``)::

    radiance = albedo * max(n.l, 0) * vis
             + ks * (s + 8) / 8 * max(n.h, 0) ** s * vis * [n.l > 0]
             + ambient * albedo

* Lights are distant and of unit power; the unit is chosen so that a white (albedo 1) surface
  facing the light has radiance 1 (i.e. irradiance pi times a Lambertian BRDF albedo / pi).
* The specular lobe is Blinn-Phong with exponent ``s`` (``shininess``) and the energy-normalising
  factor ``(s + 8) / 8`` (that is ``pi`` times the usual ``(s + 8) / (8 pi)``), so sharper lobes
  get brighter peaks: the near-mirror sphere has an HDR highlight of peak ``ks * (s + 8) / 8``.
  The lobe has no cosine factor, so its peak sits exactly where ``n = h``: on a sphere of centre
  ``C`` and radius ``R`` the highlight is at image position ``C_xy + R * h_xy``
  (:func:`highlight_position`).
* ``vis`` is 0 in cast shadow: the ray from the surface point towards the light hits a sphere
  (analytic ray/sphere test against every sphere, the point's own sphere excluded since a convex
  surface only shadows itself through ``n.l <= 0``). Attached shadow is ``n.l <= 0``.
* ``ambient`` (``Scene.ambient``, default :data:`DEFAULT_AMBIENT` = 0.02) is a constant, light
  independent term, part of the diffuse component, so that shadow interiors are dark but not
  pure black (texture stays faintly visible in shadow, as in real captures). Set it to 0 for
  exactly black shadows.

Anti-aliasing and ground truth
------------------------------
Each pixel is the mean of ``supersample x supersample`` regularly placed sub-pixel samples
(default 2 x 2: real cameras integrate over a pixel, so edges are anti-aliased). Ground-truth
maps are per pixel:

* ``visibility``: the share of the pixel's samples that are directly lit (``n.l > 0`` and not
  occluded), in [0, 1].
* ``lit = visibility >= 0.5`` (majority of the samples). ``cast_shadow`` and
  ``attached_shadow`` split the rest: a pixel that is not lit is a cast shadow when at least as
  many of its samples are cast-shadowed as attached-shadowed. The three masks partition the
  image.
* ``penumbra``: pixels whose visibility is strictly between 0 and 1, or where ``lit`` differs
  from a 4-neighbour (both sides), dilated by ``penumbra_radius`` pixels (default 1, a 3 x 3
  box). Point lights give hard shadows, so this is the anti-aliased boundary band plus a margin;
  evaluate shadow decisions "away from the penumbra" with ``~penumbra``.
* ``highlight``: ``lum(specular) > max(highlight_rel * lum(albedo), highlight_abs)`` with the
  pixel's mean albedo, defaults :data:`HIGHLIGHT_REL` = 0.1 and :data:`HIGHLIGHT_ABS` = 0.01:
  where the specular term adds at least 10 % of the surface's albedo, the visible highlight.
* ``specular``: the specular term alone; ``diffuse``: the rest (Lambert + ambient), both
  noise-free; ``images = diffuse + specular (+ noise)``.
* Light-independent maps: ``normals``, ``depth`` (z of the visible point) and ``surface_id``
  (-1 plane, ``k`` sphere ``k``) at the pixel centre; ``albedo`` the mean over the samples.

Luminance is Rec. 709 (0.2126, 0.7152, 0.0722) on linear RGB.

Noise (``noise_sigma``): zero-mean Gaussian, the same sigma on every channel, added to
``images`` only, then clipped at 0 so images stay non-negative. Image ``i`` draws its noise
from ``numpy.random.default_rng((noise_seed, i))``, so the result does not depend on the chunk
size.

Performance (measured on the 2-core development machine while it was shared with other jobs
(load 2-3), numpy, 2 x 2 supersampling, best/typical of three runs):
256 x 192 x 150 lights: ~2.4 s with ``outputs=("images",)``, ~3-4 s with all outputs;
453 x 211 x 230 lights: ~2.5-4 s images only, ~5.5-9 s with all outputs. A good part of the
time is first-touch page faults of the output arrays themselves. Lights are rendered in chunks
(``chunk``, default 8) so the working memory stays near 60 bytes per sample and light in the
chunk (~25 MB at 256 x 192); the outputs are ``n * H * W * 3 * 4`` bytes per float image
stack.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from relume.color import LUMINANCE_WEIGHTS, linear_to_srgb
from relume.field import ReflectanceField

__all__ = [
    "DEFAULT_AMBIENT",
    "HIGHLIGHT_ABS",
    "HIGHLIGHT_REL",
    "OUTPUTS",
    "PlaneTexture",
    "Scene",
    "SceneRender",
    "Sphere",
    "contact_sheet",
    "default_names",
    "default_scene",
    "dome_directions",
    "highlight_position",
    "midpoint_directions",
    "path_directions",
    "plane_albedo",
    "random_directions",
    "render",
    "render_field",
    "ring_directions",
]

#: Rec. 709 luminance weights on linear RGB.
#: Default constant ambient term (times albedo): shadows dark but not black.
DEFAULT_AMBIENT = 0.02
#: Ground-truth highlight: specular luminance above this share of the albedo luminance ...
HIGHLIGHT_REL = 0.1
#: ... and above this absolute level.
HIGHLIGHT_ABS = 0.01
#: Every per-light output :func:`render` can produce.
OUTPUTS = ("images", "lit", "cast_shadow", "attached_shadow", "visibility", "specular",
           "diffuse", "highlight", "penumbra")

_VIEW = np.array([0.0, 0.0, 1.0])
# Occluders are shrunk by this relative amount in the shadow test, so that plane samples just
# outside a sphere's footprint are never shadowed by round-off under an overhead light.
_OCCLUDER_SHRINK = 1e-4


# ---------------------------------------------------------------------------------------------
# Scene description
# ---------------------------------------------------------------------------------------------


@dataclass
class Sphere:
    """A sphere resting on the plane (its centre is at height ``radius``).

    Parameters
    ----------
    center_xy : (float, float)
        Centre in world units (pixels), x right, y up, origin at the image centre.
    radius : float
        Radius in pixels.
    albedo : (3,) floats
        Diffuse albedo (linear RGB). For ``kind == "textured"`` it is modulated by a
        longitude/latitude checker on the sphere (factor 0.45 or 1).
    specular : (3,) floats
        Specular strength ``ks`` per channel (0 for a matte sphere).
    shininess : float
        Blinn-Phong exponent ``s``; the lobe peak is ``ks * (s + 8) / 8``.
    kind : str
        ``"diffuse"``, ``"glossy"``, ``"mirror"`` or ``"textured"`` (a label; only
        ``"textured"`` changes the shading).
    """

    center_xy: tuple[float, float]
    radius: float
    albedo: tuple[float, float, float] = (0.6, 0.6, 0.6)
    specular: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shininess: float = 1.0
    kind: str = "diffuse"

    @property
    def center(self) -> np.ndarray:
        """The 3D centre ``(x, y, radius)``."""
        return np.array([self.center_xy[0], self.center_xy[1], self.radius], dtype=np.float64)


@dataclass
class PlaneTexture:
    """Procedural albedo of the plane ``z = 0``, defined on world coordinates (pixels).

    The albedo is ``base_color`` times smooth colour noise (value noise on a periodic
    ``noise_grid`` x ``noise_grid`` lattice of spacing ``noise_cell`` px, bicubic), times a
    checker (``checker_size`` px squares, the dark squares at ``checker_contrast``), times thin
    dark stripes (period ``stripe_period`` px, at angle ``stripe_angle_deg``, a fifth of each
    period at ``stripe_contrast``), with bright diffuse ``patches`` (discs and squares, ``(x, y,
    half-size)`` in world units) of albedo ``patch_albedo`` pasted on top. Values stay in
    [0.03, 0.95].
    """

    seed: int = 0
    base_color: tuple[float, float, float] = (0.52, 0.47, 0.40)
    noise_cell: float = 22.0
    noise_grid: int = 32
    noise_amount: float = 0.45
    checker_size: float = 16.0
    checker_contrast: float = 0.62
    stripe_period: float = 9.0
    stripe_angle_deg: float = 30.0
    stripe_contrast: float = 0.75
    patches: list[tuple[float, float, float]] = field(default_factory=list)
    patch_albedo: tuple[float, float, float] = (0.92, 0.90, 0.86)


@dataclass
class Scene:
    """A textured plane filling a ``width`` x ``height`` image, with spheres resting on it.

    Parameters
    ----------
    width, height : int
        Image size in pixels (= world units).
    spheres : list of Sphere
        Non-overlapping spheres on the plane.
    texture : PlaneTexture
        The plane's procedural albedo.
    plane_specular : (3,) floats
        Optional glossy term of the plane (default 0: the plane is diffuse).
    plane_shininess : float
        Blinn-Phong exponent of the plane's glossy term.
    ambient : float
        Constant ambient term times albedo (default :data:`DEFAULT_AMBIENT`).
    """

    width: int
    height: int
    spheres: list[Sphere] = field(default_factory=list)
    texture: PlaneTexture = field(default_factory=PlaneTexture)
    plane_specular: tuple[float, float, float] = (0.0, 0.0, 0.0)
    plane_shininess: float = 30.0
    ambient: float = DEFAULT_AMBIENT

    def describe(self) -> str:
        """A short description for metadata."""
        kinds = ", ".join(f"{s.kind} r={s.radius:.3g} s={s.shininess:.4g}" for s in self.spheres)
        return (f"textured plane {self.width}x{self.height} px (texture seed {self.texture.seed}) "
                f"with {len(self.spheres)} spheres ({kinds}); ambient {self.ambient:g}")

    def sphere_index(self, kind: str) -> int:
        """Index of the first sphere of ``kind`` (ValueError when there is none)."""
        for i, s in enumerate(self.spheres):
            if s.kind == kind:
                return i
        raise ValueError(f"the scene has no {kind!r} sphere")


def default_scene(width: int = 256, height: int = 192, seed: int = 0) -> Scene:
    """The built-in scene: a textured plane with four spheres.

    Layout and sizes scale with the image (x positions with ``width / 256``, y positions with
    ``height / 192``, radii with the smaller of the two). At 256 x 192:

    ====  ==========  ===========  ======  ===============  ==========
    idx   kind        centre       radius  ks               shininess
    ====  ==========  ===========  ======  ===============  ==========
    0     diffuse     (-70, 35)    22      0                1
    1     glossy      (55, 40)     24      0.25             50
    2     mirror      (-35, -45)   18      0.5              1500
    3     textured    (78, -50)    16      0.2              120
    ====  ==========  ===========  ======  ===============  ==========

    A 20 px sphere lit from 30-50 deg elevation casts a shadow ~1.2-1.7 radii beyond its
    footprint (tens of pixels). The near-mirror's highlight under a point light is ~3-4 px
    across with an HDR peak; the glossy one ~15 px. ``seed`` drives the plane texture (noise
    and the six bright diffuse patches); the sphere layout is fixed.
    """
    fx, fy = width / 256.0, height / 192.0
    fr = min(fx, fy)
    spheres = [
        Sphere((-70 * fx, 35 * fy), 22 * fr, albedo=(0.72, 0.34, 0.28), kind="diffuse"),
        Sphere((55 * fx, 40 * fy), 24 * fr, albedo=(0.22, 0.40, 0.66),
               specular=(0.25, 0.25, 0.25), shininess=50.0, kind="glossy"),
        Sphere((-35 * fx, -45 * fy), 18 * fr, albedo=(0.10, 0.10, 0.09),
               specular=(0.5, 0.5, 0.5), shininess=1500.0, kind="mirror"),
        Sphere((78 * fx, -50 * fy), 16 * fr, albedo=(0.70, 0.58, 0.18),
               specular=(0.2, 0.2, 0.2), shininess=120.0, kind="textured"),
    ]
    rng = np.random.default_rng(seed)
    patches = []
    for _ in range(6):
        x = rng.uniform(-0.45, 0.45) * width
        y = rng.uniform(-0.45, 0.45) * height
        r = rng.uniform(5.0, 11.0) * fr
        patches.append((float(x), float(y), float(r)))
    texture = PlaneTexture(seed=seed, noise_cell=22.0 * fr, checker_size=16.0 * fr,
                           stripe_period=9.0 * fr, patches=patches)
    return Scene(width=width, height=height, spheres=spheres, texture=texture)


def plane_albedo(texture: PlaneTexture, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The plane's albedo at world positions ``x, y`` (any equal shapes): ``(..., 3)`` float."""
    from scipy.ndimage import map_coordinates

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    shape = x.shape
    xf, yf = x.ravel(), y.ravel()
    g = int(texture.noise_grid)
    rng = np.random.default_rng(texture.seed)
    lattice = rng.uniform(0.0, 1.0, size=(3, g, g))
    lum_lattice = rng.uniform(0.0, 1.0, size=(g, g))
    coords = np.stack([yf / texture.noise_cell, xf / texture.noise_cell])
    noise_lum = map_coordinates(lum_lattice, coords, order=3, mode="grid-wrap")
    noise_rgb = np.stack([map_coordinates(lattice[c], coords, order=3, mode="grid-wrap")
                          for c in range(3)], axis=-1)
    base = np.asarray(texture.base_color, dtype=np.float64)
    a = texture.noise_amount
    alb = base * (1.0 - a + 2.0 * a * noise_lum[:, None]) * (0.8 + 0.4 * noise_rgb)
    cs = texture.checker_size
    dark = (np.floor(xf / cs) + np.floor(yf / cs)) % 2 == 1
    alb[dark] *= texture.checker_contrast
    th = math.radians(texture.stripe_angle_deg)
    phase = (xf * math.cos(th) + yf * math.sin(th)) / texture.stripe_period
    stripe = (phase - np.floor(phase)) < 0.2
    alb[stripe] *= texture.stripe_contrast
    patch = np.asarray(texture.patch_albedo, dtype=np.float64)
    for k, (px, py, pr) in enumerate(texture.patches):
        if k % 2 == 0:
            inside = (xf - px) ** 2 + (yf - py) ** 2 < pr * pr
        else:
            inside = (np.abs(xf - px) < pr) & (np.abs(yf - py) < pr)
        alb[inside] = patch
    return np.clip(alb, 0.03, 0.95).reshape(shape + (3,))


def _sphere_texture(normals: np.ndarray) -> np.ndarray:
    """Longitude/latitude checker on a sphere: factor 1 or 0.45 per normal ``(m, 3)``."""
    lon = np.arctan2(normals[:, 1], normals[:, 0])
    lat = np.arcsin(np.clip(normals[:, 2], -1.0, 1.0))
    cell = (np.floor(lon / (np.pi / 5)) + np.floor(lat / (np.pi / 8))) % 2
    return np.where(cell == 0, 1.0, 0.45)


# ---------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------


@dataclass
class _Geometry:
    points: np.ndarray      # (m, 3) float64 visible surface point per sample
    normals: np.ndarray     # (m, 3) float64
    surface: np.ndarray     # (m,) int16: -1 plane, k sphere k
    albedo: np.ndarray      # (m, 3) float64
    ks: np.ndarray          # (m, 3) float64 ks * (s + 8) / 8
    shininess: np.ndarray   # (m,) float64


def _sample_xy(width: int, height: int, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """World x, y of the samples, flattened in (sub-row, sub-col, row, col) order: sample
    ``j * H * W + p`` is sub-sample ``j`` of pixel ``p``, so pooling sums contiguous blocks."""
    ss = int(supersample)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    x = (np.arange(width)[None, None, None, :] + 0.5 + offs[None, :, None, None]) - width / 2.0
    y = height / 2.0 - (np.arange(height)[None, None, :, None] + 0.5 + offs[:, None, None, None])
    x, y = np.broadcast_arrays(x, y)
    return x.reshape(-1).copy(), y.reshape(-1).copy()


def _pool(a: np.ndarray, S: int, axis: int = 1) -> np.ndarray:
    """Mean over the ``S`` contiguous sub-sample blocks of ``axis`` (length ``S * HW``)."""
    blocks = np.split(a, S, axis=axis)
    out = blocks[0].astype(np.float32, copy=True)
    for b in blocks[1:]:
        out += b
    if S > 1:
        out *= np.float32(1.0 / S)
    return out


def _geometry(scene: Scene, x: np.ndarray, y: np.ndarray) -> _Geometry:
    """First surface hit by the orthographic rays through world ``(x, y)`` looking down -z."""
    m = len(x)
    z = np.zeros(m)
    surface = np.full(m, -1, dtype=np.int16)
    for k, sph in enumerate(scene.spheres):
        cx, cy = sph.center_xy
        d2 = (x - cx) ** 2 + (y - cy) ** 2
        r2 = sph.radius ** 2
        inside = d2 < r2
        zk = np.where(inside, sph.radius + np.sqrt(np.maximum(r2 - d2, 0.0)), -np.inf)
        better = zk > z
        z = np.where(better, zk, z)
        surface[better] = k
    points = np.stack([x, y, z], axis=-1)
    normals = np.zeros((m, 3))
    normals[:, 2] = 1.0
    albedo = np.empty((m, 3))
    ks = np.zeros((m, 3))
    shininess = np.ones(m)
    plane = surface < 0
    albedo[plane] = plane_albedo(scene.texture, x[plane], y[plane])
    if np.any(np.asarray(scene.plane_specular) > 0):
        s = float(scene.plane_shininess)
        ks[plane] = np.asarray(scene.plane_specular) * (s + 8.0) / 8.0
        shininess[plane] = s
    for k, sph in enumerate(scene.spheres):
        sel = surface == k
        if not np.any(sel):
            continue
        n = (points[sel] - sph.center) / sph.radius
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        normals[sel] = n
        alb = np.broadcast_to(np.asarray(sph.albedo, dtype=np.float64), (len(n), 3)).copy()
        if sph.kind == "textured":
            alb *= _sphere_texture(n)[:, None]
        albedo[sel] = alb
        s = float(sph.shininess)
        ks[sel] = np.asarray(sph.specular, dtype=np.float64) * (s + 8.0) / 8.0
        shininess[sel] = s
    return _Geometry(points, normals, surface, albedo, ks, shininess)


def highlight_position(scene: Scene, sphere: int, direction: Sequence[float]) -> np.ndarray:
    """Analytic image position ``(row, col)`` (float pixels) of the highlight peak on sphere
    ``sphere`` for a light from ``direction``: where the normal equals the half-vector."""
    l = np.asarray(direction, dtype=np.float64)
    l = l / np.linalg.norm(l)
    h = l + _VIEW
    h /= np.linalg.norm(h)
    sph = scene.spheres[sphere]
    x = sph.center_xy[0] + sph.radius * h[0]
    y = sph.center_xy[1] + sph.radius * h[1]
    return np.array([scene.height / 2.0 - y - 0.5, x + scene.width / 2.0 - 0.5])


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


@dataclass
class SceneRender:
    """The result of :func:`render`. Per-light arrays are ``None`` when not requested.

    Attributes
    ----------
    images : (n, H, W, 3) float32
        Linear radiance, ``diffuse + specular`` plus noise (clipped at 0).
    directions : (n, 3) float64
        The unit light directions.
    lit, cast_shadow, attached_shadow : (n, H, W) bool
        Ground-truth visibility (see the module docstring); they partition the image.
    visibility : (n, H, W) float32
        Share of each pixel's sub-samples that are directly lit.
    specular, diffuse : (n, H, W, 3) float32
        The specular component alone and the rest (Lambert + ambient), noise-free.
    highlight : (n, H, W) bool
        True specular pixels: ``lum(specular) > max(highlight_rel * lum(albedo),
        highlight_abs)``.
    penumbra : (n, H, W) bool
        Pixels near a shadow boundary.
    normals : (H, W, 3) float32
        Normal of the visible surface at the pixel centre.
    depth : (H, W) float32
        z of the visible surface at the pixel centre.
    surface_id : (H, W) int16
        -1 for the plane, ``k`` for sphere ``k``, at the pixel centre.
    albedo : (H, W, 3) float32
        Mean diffuse albedo over the pixel's samples.
    scene : Scene
    options : dict
        The render options used.
    """

    directions: np.ndarray
    scene: Scene
    normals: np.ndarray
    depth: np.ndarray
    surface_id: np.ndarray
    albedo: np.ndarray
    images: np.ndarray | None = None
    lit: np.ndarray | None = None
    cast_shadow: np.ndarray | None = None
    attached_shadow: np.ndarray | None = None
    visibility: np.ndarray | None = None
    specular: np.ndarray | None = None
    diffuse: np.ndarray | None = None
    highlight: np.ndarray | None = None
    penumbra: np.ndarray | None = None
    options: dict = field(default_factory=dict)

    def to_field(self, names: Sequence[str] | None = None) -> ReflectanceField:
        """The images as a :class:`ReflectanceField` (needs ``"images"`` among the outputs)."""
        if self.images is None:
            raise ValueError('this render has no images: render with "images" in outputs')
        n = len(self.directions)
        if names is None:
            names = default_names(n)
        meta = {"source": "synthetic", "encoding": "linear", "scene": self.scene.describe(),
                "full_sphere": bool(np.any(self.directions[:, 2] < 0))}
        meta.update({k: v for k, v in self.options.items() if k in ("supersample", "noise_sigma",
                                                                     "noise_seed")})
        return ReflectanceField(images=self.images, directions=self.directions.copy(),
                                names=list(names), mask=None, metadata=meta)


def default_names(n: int) -> list[str]:
    """``light_000.exr``, ``light_001.exr``, ... (more digits when ``n > 1000``)."""
    width = max(3, len(str(max(n - 1, 0))))
    return [f"light_{i:0{width}d}.exr" for i in range(n)]


def _as_directions(directions) -> np.ndarray:
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(d)):
        raise ValueError("light directions must be finite and non-zero")
    return d / norm


def _boundary(mask: np.ndarray) -> np.ndarray:
    """Pixels of a (k, H, W) bool stack that differ from a 4-neighbour (both sides)."""
    out = np.zeros_like(mask)
    dv = mask[:, 1:, :] != mask[:, :-1, :]
    out[:, 1:, :] |= dv
    out[:, :-1, :] |= dv
    dh = mask[:, :, 1:] != mask[:, :, :-1]
    out[:, :, 1:] |= dh
    out[:, :, :-1] |= dh
    return out


def render(scene: Scene, directions, *, supersample: int = 2, noise_sigma: float = 0.0,
           noise_seed: int = 0, outputs: str | Iterable[str] = "all", chunk: int = 8,
           highlight_rel: float = HIGHLIGHT_REL, highlight_abs: float = HIGHLIGHT_ABS,
           penumbra_radius: int = 1) -> SceneRender:
    """Render ``scene`` under each distant light in ``directions`` (n, 3), with ground truth.

    Parameters
    ----------
    scene : Scene
    directions : array-like (n, 3)
        Light directions (normalised here). Lights below the horizon are allowed (the plane is
        then in attached shadow).
    supersample : int
        Sub-pixel samples per axis (default 2: 2 x 2 samples per pixel; 1 = pixel centres).
    noise_sigma, noise_seed : float, int
        Gaussian noise on ``images`` (see the module docstring).
    outputs : "all" or iterable of names from :data:`OUTPUTS`
        Which per-light arrays to produce, e.g. ``("images",)`` to save memory and time.
    chunk : int
        Lights rendered together (memory ~ ``chunk * H * W * supersample**2 * 60`` bytes).
    highlight_rel, highlight_abs : float
        Ground-truth highlight thresholds.
    penumbra_radius : int
        Dilation of the penumbra band in pixels (0: the boundary pixels only).
    """
    if outputs == "all":
        wanted = set(OUTPUTS)
    else:
        wanted = {outputs} if isinstance(outputs, str) else set(outputs)
        unknown = wanted - set(OUTPUTS)
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}; choose from {OUTPUTS}")
    ss = int(supersample)
    if ss < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    chunk = max(1, int(chunk))
    D = _as_directions(directions)
    n = len(D)
    W, H = int(scene.width), int(scene.height)
    S = ss * ss

    x, y = _sample_xy(W, H, ss)
    geo = _geometry(scene, x, y)
    xc, yc = _sample_xy(W, H, 1)
    centre = _geometry(scene, xc, yc)
    albedo_px = _pool(geo.albedo.astype(np.float32), S, axis=0).reshape(H, W, 3)

    N = geo.normals.astype(np.float32)
    NT = np.ascontiguousarray(N.T)                   # (3, m): contiguous per-sample rows
    PT = np.ascontiguousarray(geo.points.T.astype(np.float32))
    albT = np.ascontiguousarray(geo.albedo.T.astype(np.float32))
    # Occlusion constants per sphere: c = |p - C|^2 - R'^2, +inf on the sphere itself.
    occluders = []
    for k, sph in enumerate(scene.spheres):
        rr = sph.radius * (1.0 - _OCCLUDER_SHRINK)
        c = np.sum((geo.points - sph.center) ** 2, axis=1) - rr * rr
        c[geo.surface == k] = np.inf
        occluders.append((sph.center.astype(np.float32), c.astype(np.float32)))
    glossy = np.flatnonzero(np.any(geo.ks > 0, axis=1))
    Ng = N[glossy]
    ksg = geo.ks[glossy].astype(np.float32)
    sg = geo.shininess[glossy].astype(np.float32)
    HW = H * W
    g_pixel = glossy % HW                          # glossy is sorted: blocks by sub-sample
    g_blocks = np.searchsorted(glossy, np.arange(S + 1) * HW)
    ambient = np.float32(scene.ambient)

    out: dict[str, np.ndarray] = {}
    for name in ("images", "specular", "diffuse"):
        if name in wanted:
            out[name] = np.empty((n, H, W, 3), dtype=np.float32)
    for name in ("lit", "cast_shadow", "attached_shadow", "highlight", "penumbra"):
        if name in wanted:
            out[name] = np.empty((n, H, W), dtype=bool)
    if "visibility" in wanted:
        out["visibility"] = np.empty((n, H, W), dtype=np.float32)
    need_masks = bool(wanted & {"lit", "cast_shadow", "attached_shadow", "visibility",
                                "penumbra"})
    need_spec = bool(wanted & {"images", "specular", "highlight"})
    need_diff = bool(wanted & {"images", "diffuse"})
    if "highlight" in wanted:
        hl_thresh = np.maximum(highlight_rel * (albedo_px @ LUMINANCE_WEIGHTS), highlight_abs)

    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        k = stop - start
        L = D[start:stop].astype(np.float32)
        ndl = L @ NT                                    # (k, m)
        PL = L @ PT
        occ = np.zeros(ndl.shape, dtype=bool)
        for C, c in occluders:
            b = PL - (L @ C)[:, None]
            occ |= (b < 0) & (b * b > c[None, :])
        front = ndl > 0
        vis = front & ~occ
        if need_diff:
            shade = np.where(vis, ndl, np.float32(0))
            if ambient:
                shade += ambient
            # Fused shade * albedo and sub-sample mean, channel by channel: no (k, m, 3)
            # temporary (large fresh allocations cost more in page faults than the maths).
            diff_c = np.empty((k, 3, HW), dtype=np.float32)
            for ch in range(3):
                a = albT[ch]
                np.multiply(shade[:, :HW], a[:HW], out=diff_c[:, ch])
                for j in range(1, S):
                    diff_c[:, ch] += shade[:, j * HW:(j + 1) * HW] * a[j * HW:(j + 1) * HW]
            if S > 1:
                diff_c *= np.float32(1.0 / S)
            diff_px = diff_c.transpose(0, 2, 1).reshape(k, H, W, 3)
        if need_spec:
            spec_px = np.zeros((k, H * W, 3), dtype=np.float32)
            if len(glossy):
                Hh = D[start:stop] + _VIEW
                Hh /= np.linalg.norm(Hh, axis=1, keepdims=True)
                ndh = np.maximum(Hh.astype(np.float32) @ Ng.T, np.float32(0))
                lobe = np.power(ndh, sg[None, :]) * vis[:, glossy]
                lobe *= np.float32(1.0 / S)
                for j in range(S):
                    sel = slice(g_blocks[j], g_blocks[j + 1])
                    spec_px[:, g_pixel[sel], :] += lobe[:, sel, None] * ksg[None, sel]
            spec_px = spec_px.reshape(k, H, W, 3)
        if need_diff and "diffuse" in out:
            out["diffuse"][start:stop] = diff_px
        if need_spec and "specular" in out:
            out["specular"][start:stop] = spec_px
        if "images" in out:
            img = out["images"][start:stop]
            np.add(diff_px, spec_px, out=img)
            if noise_sigma > 0:
                for j in range(k):
                    rng = np.random.default_rng((int(noise_seed), start + j))
                    img[j] += np.float32(noise_sigma) * rng.standard_normal((H, W, 3),
                                                                            dtype=np.float32)
                np.maximum(img, 0, out=img)
        if "highlight" in out:
            out["highlight"][start:stop] = (spec_px @ LUMINANCE_WEIGHTS) > hl_thresh[None]
        if need_masks:
            lit_frac = _pool(vis, S).reshape(k, H, W)
            lit = lit_frac >= 0.5
            if "visibility" in out:
                out["visibility"][start:stop] = lit_frac
            if "lit" in out:
                out["lit"][start:stop] = lit
            if "cast_shadow" in out or "attached_shadow" in out:
                cast_n = _pool(front & occ, S).reshape(k, H, W)
                att_n = _pool(~front, S).reshape(k, H, W)
                cast = ~lit & (cast_n >= att_n)
                if "cast_shadow" in out:
                    out["cast_shadow"][start:stop] = cast
                if "attached_shadow" in out:
                    out["attached_shadow"][start:stop] = ~lit & ~cast
            if "penumbra" in out:
                band = ((lit_frac > 0) & (lit_frac < 1)) | _boundary(lit)
                if penumbra_radius > 0:
                    from scipy.ndimage import maximum_filter

                    w = 2 * int(penumbra_radius) + 1
                    band = maximum_filter(band, size=(1, w, w))
                out["penumbra"][start:stop] = band

    options = {"supersample": ss, "noise_sigma": float(noise_sigma), "noise_seed": int(noise_seed),
               "highlight_rel": float(highlight_rel), "highlight_abs": float(highlight_abs),
               "penumbra_radius": int(penumbra_radius)}
    return SceneRender(
        directions=D, scene=scene,
        normals=centre.normals.reshape(H, W, 3).astype(np.float32),
        depth=centre.points[:, 2].reshape(H, W).astype(np.float32),
        surface_id=centre.surface.reshape(H, W),
        albedo=albedo_px, options=options, **out)


def render_field(scene: Scene, directions, names: Sequence[str] | None = None,
                 **opts) -> ReflectanceField:
    """Render the images only and wrap them as a :class:`ReflectanceField`.

    ``opts`` go to :func:`render` (``outputs`` is forced to ``("images",)``). Names default to
    ``light_000.exr`` ... ; metadata: ``source="synthetic"``, ``encoding="linear"``, ``scene``
    (a short description), ``full_sphere`` (any light below the horizon) and the render
    options.
    """
    opts = dict(opts)
    opts["outputs"] = ("images",)
    return render(scene, directions, **opts).to_field(names)


# ---------------------------------------------------------------------------------------------
# Light-direction sets
# ---------------------------------------------------------------------------------------------


def _from_elev_azim(elev_deg, azim_deg) -> np.ndarray:
    e = np.radians(np.asarray(elev_deg, dtype=np.float64))
    a = np.radians(np.asarray(azim_deg, dtype=np.float64))
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)


def dome_directions(n: int, min_elevation_deg: float = 10.0,
                    seed: int | None = None) -> np.ndarray:
    """``n`` well-spread directions on the cap above ``min_elevation_deg`` (n, 3).

    A Fibonacci spiral, equal-area on the cap: ``z_i`` evenly spaced in
    ``(sin(min_elevation), 1)`` (mid-points of n equal bands), azimuth stepping by the golden
    angle. Deterministic; ``seed`` (optional) only rotates the whole set about z by a seeded
    random angle, for a different but equally well-spread set.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    zmin = math.sin(math.radians(min_elevation_deg))
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (i + 0.5) / n * (1.0 - zmin)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    if seed is not None:
        phi = phi + np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi)
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def ring_directions(elevations_deg: Sequence[float], counts: Sequence[int],
                    azimuth_offset_deg: float = 0.0, stagger: bool = True) -> np.ndarray:
    """Rings of evenly spaced azimuths (SynthRTI / dome style), ring by ring, in order.

    Ring ``r`` has ``counts[r]`` lights at elevation ``elevations_deg[r]``; azimuths start at
    ``azimuth_offset_deg`` and, with ``stagger``, every other ring is turned by half its step.
    An elevation of 90 gives the zenith (use a count of 1).
    """
    if len(elevations_deg) != len(counts):
        raise ValueError("elevations_deg and counts must have the same length")
    out = []
    for r, (e, c) in enumerate(zip(elevations_deg, counts)):
        c = int(c)
        if c < 1:
            continue
        step = 360.0 / c
        az = azimuth_offset_deg + step * np.arange(c) + (0.5 * step if stagger and r % 2 else 0.0)
        out.append(_from_elev_azim(np.full(c, float(e)), az))
    if not out:
        return np.zeros((0, 3))
    d = np.concatenate(out)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def random_directions(n: int, seed: int = 0, min_elevation_deg: float = 10.0) -> np.ndarray:
    """``n`` directions uniform (by solid angle) on the cap above ``min_elevation_deg``."""
    rng = np.random.default_rng(seed)
    zmin = math.sin(math.radians(min_elevation_deg))
    z = rng.uniform(zmin, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def path_directions(start: Sequence[float], end: Sequence[float], steps: int) -> np.ndarray:
    """``steps`` directions along the great-circle arc from ``start`` to ``end`` (both
    included), equally spaced in angle (slerp)."""
    a = _as_directions(start)[0]
    b = _as_directions(end)[0]
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    cos = float(np.clip(a @ b, -1.0, 1.0))
    if cos < -1.0 + 1e-9:
        raise ValueError("start and end are antipodal: the great circle is not defined")
    omega = math.acos(cos)
    t = np.linspace(0.0, 1.0, steps) if steps > 1 else np.zeros(1)
    if omega < 1e-12:
        return np.repeat(a[None], steps, axis=0)
    d = (np.sin((1.0 - t) * omega)[:, None] * a + np.sin(t * omega)[:, None] * b) / math.sin(omega)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def midpoint_directions(directions, count: int | None = None, seed: int = 0) -> np.ndarray:
    """Held-out directions between sparse ones: the normalised midpoints of the edges of the
    spherical Delaunay triangulation of ``directions`` (convex hull with a virtual south pole,
    pole facets dropped, as in METHOD.md). With ``count``, a seeded random subset of them (all
    of them when there are no more than ``count``), in edge order."""
    from scipy.spatial import ConvexHull

    d = _as_directions(directions)
    n = len(d)
    pts = np.vstack([d, [[0.0, 0.0, -1.0]]])
    hull = ConvexHull(pts)
    tri = hull.simplices[~np.any(hull.simplices == n, axis=1)]
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    mid = d[edges[:, 0]] + d[edges[:, 1]]
    norm = np.linalg.norm(mid, axis=1)
    mid = mid[norm > 1e-9] / norm[norm > 1e-9, None]
    if count is not None and count < len(mid):
        idx = np.sort(np.random.default_rng(seed).choice(len(mid), size=count, replace=False))
        mid = mid[idx]
    return mid


# ---------------------------------------------------------------------------------------------
# Viewing
# ---------------------------------------------------------------------------------------------


def contact_sheet(images: np.ndarray, columns: int = 3, exposure: float = 1.0,
                  gap: int = 4) -> np.ndarray:
    """Tile ``(n, H, W, C)`` linear images into one sRGB uint8 image (clipped, ``exposure``
    times brighter), ``columns`` wide with ``gap`` px of grey between tiles."""
    imgs = np.asarray(images)
    if imgs.ndim == 3:
        imgs = imgs[..., None]
    if imgs.shape[-1] == 1:
        imgs = np.repeat(imgs, 3, axis=-1)
    n, H, W, _ = imgs.shape
    cols = max(1, min(columns, n))
    rows = -(-n // cols)
    sheet = np.full((rows * H + (rows + 1) * gap, cols * W + (cols + 1) * gap, 3), 0.25)
    for i in range(n):
        r, c = divmod(i, cols)
        y0, x0 = gap + r * (H + gap), gap + c * (W + gap)
        sheet[y0:y0 + H, x0:x0 + W] = linear_to_srgb(imgs[i, ..., :3] * exposure)
    return np.round(sheet * 255.0).astype(np.uint8)


def _main(argv: Sequence[str] | None = None) -> None:
    """``python -m relume.synthetic [out.png]``: a contact sheet of six lights, and timings."""
    import sys
    import time

    from PIL import Image

    args = list(sys.argv[1:] if argv is None else argv)
    path = args[0] if args else "/tmp/synthetic_sheet.png"
    scene = default_scene()
    dirs = np.concatenate([
        ring_directions([90], [1]),
        _from_elev_azim([60, 45, 35, 30, 20], [0, 60, 150, 220, 300])])
    r = render(scene, dirs)
    Image.fromarray(contact_sheet(r.images, columns=3)).save(path)
    print(f"wrote {path}")
    for (w, h, n) in ((256, 192, 150), (453, 211, 230)):
        sc = default_scene(w, h)
        d = dome_directions(n)
        for outs in ("all", ("images",)):
            t0 = time.perf_counter()
            render(sc, d, outputs=outs)
            print(f"{w}x{h} x {n} lights, outputs={outs}: {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    _main()
