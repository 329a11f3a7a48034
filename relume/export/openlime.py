"""The OpenLIME / Relight web format: ``info.json`` + ``plane_N.jpg`` (issue 15).

The layout is the one Relight writes (``cnr-isti-vclab/relight`` ``src/cli/rtibuilder.cpp``:
``saveJSON``, ``save``, ``pickBasePCA``, ``minmaxMaterial``, ``finalizeMaterial``) and OpenLIME
reads (``cnr-isti-vclab/openlime`` ``src/LayerRTI.js``, ``src/ShaderRTI.js``), type
``bilinear``, colour space ``mrgb``:

- the model is sampled at the ``resolution x resolution`` nodes of the octahedral grid
  (:mod:`relume.export.sampling`); a pixel is the vector of its ``resolution^2 x 3`` sRGB
  values in [0, 1];
- PCA over the pixels gives a mean vector and ``nplanes`` unit basis vectors; both are stored
  as bytes in ``info.json``'s ``basis``: the mean as ``round(255 mean)``, basis vector ``p``
  as ``round(127 + range_p e_p)`` with ``range_p = 127 / max|e_p|`` (Relight truncates; rounding
  halves the error and reads the same);
- a pixel's coefficients are fitted by least squares against the *dequantised* basis (Relight
  projects on the exact one; fitting the stored one removes the basis quantisation from the
  residual at no cost), and stored 8-bit with a per-coefficient ``scale`` and ``bias``:
  ``r = (byte / 255 - bias) * scale``, three coefficients per JPEG (RGB channels);
- OpenLIME reconstructs a direction's display colour as
  ``base_0(d) + sum_j base_{j+1}(d) r_j`` with ``base_p(d)`` the bilinear blend of the four
  grid nodes around ``d``.

Relight's quantisation range is a quantile of the coefficients; here it is their full range,
so no pixel is clipped. JPEGs are 4:4:4 (Relight turns chroma subsampling off for ``mrgb``);
Relight stores them in the RGB JPEG colour space, which Pillow cannot write, so these are
YCbCr, which every decoder reads the same way.
"""

from __future__ import annotations

import io
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relume.color import srgb_to_linear
from relume.errors import CaptureError
from relume.export.sampling import octahedral_lookup
from relume.relight import RelightingModel

__all__ = ["OpenLIMEModel", "PixelMoments", "PlaneFit", "fit_planes", "pca_stride",
           "read_openlime", "write_openlime", "write_planes"]

INFO = "info.json"
_PCA_BLOCK = 8192  # pixels per block of the covariance and the coefficient fit


@dataclass
class PlaneFit:
    """The quantised PCA of a sampled field (module docstring).

    Attributes
    ----------
    basis_bytes : ndarray, shape ((nplanes + 1) * resolution^2 * 3,), uint8
        ``info.json``'s ``basis``: the mean, then each basis vector.
    ranges : ndarray, shape (nplanes,)
        ``range_p`` of each basis vector.
    planes : ndarray, shape (H, W, nplanes), uint8
        The quantised coefficients.
    scale, bias : ndarray, shape (nplanes,)
        Their dequantisation.
    """

    basis_bytes: np.ndarray
    ranges: np.ndarray
    planes: np.ndarray
    scale: np.ndarray
    bias: np.ndarray


def _pixel_vectors(samples: np.ndarray, rows: slice) -> np.ndarray:
    """(pixels, q * 3) float64 vectors of the pixels of ``rows``: node-major, channel inner
    (the order of ``info.json``'s basis)."""
    block = samples[:, rows]                                  # (q, h, W, 3)
    return np.ascontiguousarray(block.transpose(1, 2, 0, 3)).reshape(
        -1, samples.shape[0] * 3).astype(np.float64)


def _row_blocks(height: int, width: int) -> list[slice]:
    rows = max(1, _PCA_BLOCK // max(width, 1))
    return [slice(r, min(r + rows, height)) for r in range(0, height, rows)]


def pca_stride(height: int, width: int, max_pixels: int) -> int:
    """The step of the regular subsample (every ``stride``-th row and column) of at most
    about ``max_pixels`` pixels that the PCA's covariance is computed from."""
    return max(1, math.ceil(math.sqrt(height * width / max_pixels)))


class PixelMoments:
    """The sums the PCA's mean and covariance come from: of the pixel vectors, of their outer
    products and their count, added block by block (or tile by tile, :meth:`merge`)."""

    def __init__(self, dim: int) -> None:
        self.total, self.outer, self.count = np.zeros(dim), np.zeros((dim, dim)), 0

    @classmethod
    def of(cls, samples: np.ndarray) -> "PixelMoments":
        """The moments of every pixel of ``samples`` (q, h, w, 3), in blocks of rows."""
        moments = cls(samples.shape[0] * 3)
        for rows in _row_blocks(samples.shape[1], samples.shape[2]):
            x = _pixel_vectors(samples, rows)
            moments.total += x.sum(axis=0)
            moments.outer += x.T @ x
            moments.count += len(x)
        return moments

    def merge(self, other: "PixelMoments") -> None:
        """Add the moments of other pixels."""
        self.total += other.total
        self.outer += other.outer
        self.count += other.count

    def principal_components(self, planes: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean (D,) and the ``planes`` leading unit eigenvectors (planes, D) of the
        covariance, each with its largest component positive (a deterministic sign)."""
        mean = self.total / self.count
        covariance = self.outer / self.count - np.outer(mean, mean)
        values, vectors = np.linalg.eigh(covariance)
        order = np.argsort(values)[::-1][:planes]
        leading = vectors[:, order].T
        signs = np.sign(leading[np.arange(len(leading)), np.argmax(np.abs(leading), axis=1)])
        return mean, leading * np.where(signs == 0, 1.0, signs)[:, None]


def _principal_components(samples: np.ndarray, planes: int, max_pixels: int
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D,) and the ``planes`` leading unit eigenvectors (planes, D) of the covariance
    of the pixel vectors, from a regular subsample of at most ``max_pixels`` pixels."""
    _, h, w, _ = samples.shape
    stride = pca_stride(h, w, max_pixels)
    return PixelMoments.of(samples[:, ::stride, ::stride]).principal_components(planes)


def _quantise_basis(mean: np.ndarray, vectors: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bytes of the mean and basis vectors, their ranges, and what a reader decodes."""
    mean_bytes = np.clip(np.round(mean * 255.0), 0, 255)
    peak = np.abs(vectors).max(axis=1)
    ranges = 127.0 / np.where(peak > 0, peak, 1.0)
    vector_bytes = np.clip(np.round(127.0 + ranges[:, None] * vectors), 0, 255)
    basis_bytes = np.concatenate([mean_bytes, vector_bytes.ravel()]).astype(np.uint8)
    return basis_bytes, ranges, mean_bytes / 255.0, (vector_bytes - 127.0) / ranges[:, None]


def _fit_coefficients(samples: np.ndarray, mean: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Least-squares coefficients (H, W, planes) of every pixel against the decoded basis."""
    q, h, w, _ = samples.shape
    solve = np.linalg.pinv(vectors.T)                          # (planes, D)
    out = np.empty((h, w, len(vectors)), dtype=np.float64)
    for rows in _row_blocks(h, w):
        x = _pixel_vectors(samples, rows) - mean
        out[rows] = (x @ solve.T).reshape(rows.stop - rows.start, w, -1)
    return out


def _quantise_coefficients(coefficients: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """8-bit planes with ``r = (byte / 255 - bias) * scale`` over each coefficient's range."""
    scale, bias = coefficient_quantisation(coefficients.min(axis=(0, 1)),
                                           coefficients.max(axis=(0, 1)))
    return coefficient_bytes(coefficients, scale, bias), scale, bias


def coefficient_quantisation(low: np.ndarray, high: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
    """``scale`` and ``bias`` (planes,) of the 8-bit planes, from each coefficient's lowest
    and highest value over the image."""
    scale = np.where(high > low, high - low, 1e-6)
    return scale, -low / scale


def coefficient_bytes(coefficients: np.ndarray, scale: np.ndarray, bias: np.ndarray
                      ) -> np.ndarray:
    """The bytes of coefficients (..., planes) under :func:`coefficient_quantisation`."""
    return np.clip(np.round((coefficients / scale + bias) * 255.0), 0, 255).astype(np.uint8)


def fit_planes(samples: np.ndarray, planes: int = 18, max_pixels: int = 262144) -> PlaneFit:
    """The quantised PCA of a field sampled on the octahedral grid (module docstring).

    Parameters
    ----------
    samples : ndarray, shape (resolution^2, H, W, 3), float32
        sRGB values in [0, 1] at the grid's nodes (:func:`relume.export.sampling.sample_srgb`).
    planes : int, default 18
        Coefficient planes (``export.planes``); at most ``resolution^2 * 3``.
    max_pixels : int, default 262144
        Pixels of the covariance at most (``export.pca_pixels``).

    Returns
    -------
    PlaneFit
    """
    dim = samples.shape[0] * 3
    if planes > dim:
        raise ValueError(f"{planes} planes but only {dim} values per pixel: use fewer planes "
                         "or a finer grid")
    mean, vectors = _principal_components(samples, planes, max_pixels)
    basis_bytes, ranges, mean_decoded, vectors_decoded = _quantise_basis(mean, vectors)
    coefficients = _fit_coefficients(samples, mean_decoded, vectors_decoded)
    plane_bytes, scale, bias = _quantise_coefficients(coefficients)
    return PlaneFit(basis_bytes, ranges, plane_bytes, scale, bias)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """Baseline JPEG of an 8-bit (H, W, 3) image, 4:4:4, deterministic."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb), "RGB").save(
        buffer, "JPEG", quality=int(quality), subsampling=0, optimize=True)
    return buffer.getvalue()


def plane_images(fit: PlaneFit) -> list[np.ndarray]:
    """The (H, W, 3) uint8 images ``plane_0 ... plane_{n/3-1}``: coefficients 3j, 3j+1, 3j+2."""
    return [fit.planes[..., 3 * j:3 * j + 3] for j in range(fit.planes.shape[-1] // 3)]


def info_json(fit: PlaneFit, width: int, height: int, resolution: int, quality: int,
              lights: np.ndarray | None) -> dict:
    """``info.json`` as Relight's ``saveJSON`` writes it for ``bilinear`` / ``mrgb``."""
    info = {"width": int(width), "height": int(height), "format": "jpg", "type": "bilinear",
            "resolution": int(resolution), "colorspace": "mrgb"}
    if lights is not None:
        info["lights"] = [round(float(v), 3) for v in np.asarray(lights).ravel()]
    info.update({
        "nplanes": int(fit.planes.shape[-1]), "quality": int(quality),
        "basis": [int(v) for v in fit.basis_bytes],
        "materials": [{"range": [float(v) for v in fit.ranges],
                       "scale": [float(v) for v in fit.scale],
                       "bias": [float(v) for v in fit.bias]}],
    })
    return info


def write_openlime(folder: str | Path, samples: np.ndarray, resolution: int, *,
                   planes: int = 18, quality: int = 95, lights: np.ndarray | None = None,
                   normals: np.ndarray | None = None, deepzoom: bool = False,
                   tile_size: int = 256, max_pixels: int = 262144) -> PlaneFit:
    """Write an OpenLIME ``bilinear`` / ``mrgb`` export into an existing, empty ``folder``.

    Parameters
    ----------
    folder : path
        Written into directly; the caller makes the folder appear atomically
        (:func:`relume.export.export`).
    samples : ndarray, shape (resolution^2, H, W, 3)
        sRGB samples at :func:`relume.export.sampling.octahedral_directions`.
    resolution : int
    planes, quality, deepzoom, tile_size, max_pixels
        As in :class:`relume.config.ExportConfig`.
    lights : ndarray, shape (n, 3), optional
        The capture's light directions (``info.json``'s ``lights``).
    normals : ndarray, shape (H, W, 3), optional
        Unit normals, written as ``normals.jpg`` with ``(n + 1) / 2`` in RGB, quality 100, as
        Relight's normals task writes it (``src/normals/normalstask.cpp``).

    Returns
    -------
    PlaneFit
    """
    fit = fit_planes(samples, planes, max_pixels)
    write_planes(folder, fit, resolution, quality=quality, lights=lights, normals=normals,
                 deepzoom=deepzoom, tile_size=tile_size)
    return fit


def write_planes(folder: str | Path, fit: PlaneFit, resolution: int, *, quality: int = 95,
                 lights: np.ndarray | None = None, normals: np.ndarray | None = None,
                 deepzoom: bool = False, tile_size: int = 256) -> None:
    """Write the files of an OpenLIME export of the fitted planes ``fit`` into ``folder``
    (:func:`write_openlime`, whose parameters these are): ``plane_N.jpg``, the deepzoom
    tiles, ``normals.jpg`` and ``info.json``."""
    folder = Path(folder)
    h, w = fit.planes.shape[:2]
    if deepzoom and not deepzoom_levels(w, h, tile_size):
        warnings.warn(f"{w}x{h} is at most half a {tile_size}-px tile, too small for deepzoom: "
                      "only the plain plane images are written", stacklevel=2)
        deepzoom = False
    images = plane_images(fit)
    for j, image in enumerate(images):
        (folder / f"plane_{j}.jpg").write_bytes(encode_jpeg(image, quality))
        if deepzoom:
            write_deepzoom(folder, f"plane_{j}", image, tile_size, quality)
    if normals is not None:
        encoded = np.clip(np.round((np.asarray(normals) + 1.0) / 2.0 * 255.0), 0, 255)
        (folder / "normals.jpg").write_bytes(encode_jpeg(encoded.astype(np.uint8), 100))
    info = info_json(fit, w, h, resolution, quality, lights)
    (folder / INFO).write_text(json.dumps(info, separators=(",", ":")) + "\n")


def deepzoom_levels(width: int, height: int, tile_size: int) -> list[tuple[int, int]]:
    """Sizes of the deepzoom levels OpenLIME reads, level 0 (the coarsest) first.

    OpenLIME ``LayoutTiles.js`` ``initDeepzoom``: ``nlevels = ceil(log2(max(W, H) / tile)) +
    1``, level ``L`` of size ``W >> (nlevels - 1 - L)`` (Relight's ``DeepZoom::nLevels`` counts
    one level fewer when the largest side is just above a power of two times the tile, which
    OpenLIME would then miss). Empty when the image is at most half a tile: OpenLIME's layout
    has no level for it (the plain ``plane_N.jpg`` layout serves such an image).
    """
    levels = math.ceil(math.log2(max(width, height) / tile_size)) + 1
    return [(width >> (levels - 1 - level), height >> (levels - 1 - level))
            for level in range(max(levels, 0))]


def _half(image: np.ndarray) -> np.ndarray:
    """2x2 box average, odd last row/column dropped (Relight's ``scaleLines``)."""
    h, w = image.shape[0] >> 1, image.shape[1] >> 1
    quads = image[:2 * h, :2 * w].astype(np.uint16)
    total = quads[0::2, 0::2] + quads[1::2, 0::2] + quads[0::2, 1::2] + quads[1::2, 1::2]
    return (total // 4).astype(np.uint8)


def write_deepzoom(folder: Path, name: str, image: np.ndarray, tile_size: int,
                   quality: int) -> None:
    """``NAME.dzi`` and ``NAME_files/LEVEL/X_Y.jpg`` tiles (no overlap) of an 8-bit image, in
    Relight's layout (``src/deepzoom.cpp``), which OpenLIME's ``deepzoom`` layout reads."""
    h, w = image.shape[:2]
    levels = deepzoom_levels(w, h, tile_size)
    current = image
    for level in range(len(levels) - 1, -1, -1):
        target = folder / f"{name}_files" / str(level)
        target.mkdir(parents=True)
        lh, lw = current.shape[:2]
        for ty in range(0, lh, tile_size):
            for tx in range(0, lw, tile_size):
                tile = current[ty:ty + tile_size, tx:tx + tile_size]
                (target / f"{tx // tile_size}_{ty // tile_size}.jpg").write_bytes(
                    encode_jpeg(tile, quality))
        if level:
            current = _half(current)
    (folder / f"{name}.dzi").write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<Image xmlns="http://schemas.microsoft.com/deepzoom/2008"\n'
        f'  Format="jpg"\n  Overlap="0"\n  TileSize="{tile_size}">\n'
        f'  <Size Height="{h}" Width="{w}"/>\n</Image>\n')


# --------------------------------------------------------------------------------------------
# Reading an export back: a relighting model
# --------------------------------------------------------------------------------------------

class OpenLIMEModel(RelightingModel):
    """An OpenLIME ``bilinear`` / ``mrgb`` export as a relighting model: what OpenLIME shows.

    ``render(d)`` reconstructs each pixel's display colour as ``ShaderRTI.js`` does (module
    docstring), clips it to [0, 1] as the 8-bit canvas does, and decodes it to linear light;
    area and environment lights sum those decoded images (``space = "srgb"``).

    Parameters
    ----------
    folder : path
        A folder with ``info.json`` and ``plane_N.jpg``.
    """

    name = "openlime"
    space = "srgb"
    quadrature_spacing_deg = 3.0  # as the viewer (viewer.json "area")

    def __init__(self, folder: str | Path) -> None:
        folder = Path(folder)
        info = _read_info(folder)
        self.info = info
        self.resolution = int(info["resolution"])
        n = int(info["nplanes"])
        nodes = self.resolution ** 2
        raw = np.asarray(info["basis"], dtype=np.float64).reshape(n + 1, nodes, 3)
        ranges = np.asarray(info["materials"][0]["range"], dtype=np.float64)
        self.base = np.concatenate([raw[:1] / 255.0, (raw[1:] - 127.0) / ranges[:, None, None]])
        material = info["materials"][0]
        scale = np.asarray(material["scale"], dtype=np.float32)
        bias = np.asarray(material["bias"], dtype=np.float32)
        planes = np.concatenate([_read_plane(folder / f"plane_{j}.jpg", info)
                                 for j in range(math.ceil(n / 3))], axis=-1)[..., :n]
        self.coefficients = np.moveaxis((planes / np.float32(255.0) - bias) * scale, -1, 0)
        self.directions = np.zeros((0, 3))
        self.full_sphere = False
        self.zero_below_horizon = True

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.coefficients.shape[1:3]) + (3,)  # type: ignore[return-value]

    def colour_weights(self, directions: np.ndarray) -> np.ndarray:
        """``base_p(d)`` for each direction: (q, nplanes + 1, 3)."""
        nodes, weights = octahedral_lookup(directions, self.resolution)
        return np.einsum("qn,pqnc->qpc", weights, self.base[:, nodes])

    def render(self, direction: np.ndarray) -> np.ndarray:
        """Image under a point light from ``direction`` ((3,) or (q, 3)), linear float32."""
        d = np.asarray(direction, dtype=np.float64)
        q = np.atleast_2d(d)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        base = self.colour_weights(q).astype(np.float32)          # (q, P + 1, 3)
        colour = base[:, None, None, 0, :] + np.einsum(
            "phw,qpc->qhwc", self.coefficients, base[:, 1:, :])
        images = srgb_to_linear(np.clip(colour, 0.0, 1.0)).astype(np.float32)
        images[q[:, 2] <= 0] = 0.0
        return images[0] if d.ndim == 1 else images


def _read_info(folder: Path) -> dict:
    path = folder / INFO
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CaptureError("no info.json: not an OpenLIME export", folder,
                           fix="export one with 'relume export CAPTURE --to openlime -o OUT'") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CaptureError(f"cannot read info.json ({error})", path) from None
    if info.get("type") != "bilinear" or info.get("colorspace") != "mrgb":
        raise CaptureError(f"type {info.get('type')!r}, colorspace {info.get('colorspace')!r}: "
                           "relume reads OpenLIME exports of type 'bilinear' with colorspace "
                           "'mrgb' only", path)
    return info


def _read_plane(path: Path, info: dict) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as image:
            pixels = np.asarray(image.convert("RGB"))
    except (OSError, ValueError) as error:
        raise CaptureError(f"cannot read the plane ({error})", path) from None
    if pixels.shape[:2] != (info["height"], info["width"]):
        raise CaptureError(f"plane is {pixels.shape[1]}x{pixels.shape[0]}, info.json says "
                           f"{info['width']}x{info['height']}", path)
    return pixels.astype(np.float32)


def read_openlime(folder: str | Path) -> OpenLIMEModel:
    """The relighting model of an OpenLIME export folder (:class:`OpenLIMEModel`)."""
    return OpenLIMEModel(folder)
