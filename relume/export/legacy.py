"""RTIViewer's classic files: PTM_1.2 ``PTM_FORMAT_LRGB`` (``.ptm``) and HSH ``.rti``.

Both are fitted by least squares to a model's renderings at known directions (display-encoded
sRGB samples, :func:`relume.export.sampling.sample_srgb`) and quantised to bytes; the readers
give back relighting models that show what RTIViewer shows.

Sources, and which detail each one fixes
----------------------------------------
RTIViewer (CNR-ISTI / CHI, GPL; the copy ``bakulf/RTIViewer``, ``rtiviewer/src``) is the
viewer the files are for; Relight (``cnr-isti-vclab/relight``: ``src/legacy_rti.cpp`` /
``.h``, its reader and writer of both files, and ``src/cli/rtibuilder.cpp``, ``savePTM``,
``saveUniversal``, ``toPrincipal``) writes them the same way.

PTM (``.ptm``), PTM_1.2, PTM_FORMAT_LRGB, uncompressed:

* Header: six lines ending in ``\\n``: ``PTM_1.2``, ``PTM_FORMAT_LRGB``, the width, the height,
  six scales (floats, space separated), six biases (integers: RTIViewer parses them with
  ``toInt``) -- ``ptm.cpp`` ``LRGBPtm::load`` / ``loadData``; ``legacy_rti.cpp`` ``loadPTM``,
  ``LRti::encode``.
* Data: first the luminance block, 6 bytes per pixel in the order a0..a5, then the colour
  block, 3 bytes (R, G, B) per pixel; in both blocks the first row in the file is the *bottom*
  image row (RTIViewer reads into rows ``h - 1`` down to 0, ``ptm.cpp``; version 1.1 would
  instead interleave the 3 colour bytes after each 6) -- ``ptm.cpp`` ``LRGBPtm::loadData``,
  ``legacy_rti.cpp`` ``decodeRAW``.
* Coefficients: ``a_i = int((byte_i - bias_i) * scale_i)`` (C++ truncation to an int),
  ``L = a0 lu^2 + a1 lv^2 + a2 lu lv + a3 lu + a4 lv + a5`` with ``(lu, lv)`` the light's x and
  y (y up: ``lightControl.cpp`` ``setLight``) -- ``util.h`` ``evalPoly``; displayed colour
  ``tobyte(rgb_byte * L / 255)`` per channel, ``tobyte`` clamping to [0, 255] and truncating --
  ``defaultrendering.h`` ``applyPtmLRGB``, ``util.h`` ``tobyte``.

HSH (``.rti``), RTIViewer's universal RTI file, type 3:

* Header: comment lines starting with ``#`` (Relight writes ``#HSH1.2``), then ``3`` (HSH),
  ``W H 3`` (3 colours), ``TERMS 2 1`` (terms 9 or 4; basis type, ignored for HSH; 1 byte per
  element) -- ``universalrti.cpp`` ``UniversalRti::load``; ``rtibuilder.cpp``
  ``saveUniversal``; ``legacy_rti.cpp`` ``loadHSH``.
* Then TERMS float32 scales and TERMS float32 biases (little-endian, as written on x86),
  shared by the three colours -- ``hsh.cpp`` ``Hsh::loadData`` (it calls them ``gmin`` and
  ``gmax``); then per pixel TERMS bytes of red, TERMS of green, TERMS of blue, rows *top* first
  (RTIViewer reads row 0 first into row 0; Relight's ``loadHSH`` flips into its bottom-up store
  and ``encodeUniversal`` flips back, ``saveUniversal`` writes rows as it reads the images) --
  ``hsh.cpp`` ``loadData`` (the ``urti`` branch).
* Coefficients ``c = byte / 255 * scale + bias``; colour ``tobyte(255 * sum_k c_k H_k(d))``
  -- ``hsh.cpp`` ``loadData``, ``defaultrendering.h`` ``applyHSH``.
* Basis: ``util.h`` ``getHSH`` with ``phi = atan2(y, x)`` and ``theta = min(acos(z),
  pi/2 - 0.04)`` (``applyHSH``). Its nine functions and their order are those of
  :func:`relume.sphere.hsh` (which follows Relight's ``lightWeightsHsh``); only the clamp of
  theta differs (Relight clamps at ``pi/2 - 0.01``, :func:`relume.sphere.hsh` not at all), so
  :func:`rtiviewer_hsh` evaluates :func:`relume.sphere.hsh` at the clamped direction: the files
  are fitted with the basis RTIViewer renders them with.

Choices of this writer
----------------------
* Luminance (PTM): as Relight's ``toPrincipal`` for LRGB, from the sum ``R + G + B`` of the
  encoded samples; the per-pixel colour is then the least-squares chroma for that luminance,
  scaled so that its largest channel is 255 (the finest colour bytes; the luminance carries
  the brightness, in RTIViewer's integer units of 1/255), and the luminance is refitted to the
  quantised colour.
* Quantisation (PTM): each coefficient's scale is an *integer* (>= 1) and its bias an integer
  in [0, 255], so RTIViewer's ``int((byte - bias) * scale)`` is exact and every reader agrees;
  one coefficient step is ``max(1, ceil(range / 254))`` of RTIViewer's integer units (the
  range spans the coefficient's values over all pixels, and 0).
* Quantisation (HSH): per term, scale and bias span its values over all pixels and colours.
* RTIViewer truncates the displayed value to a byte; both fits aim half a level (0.5 / 255)
  above the samples so that the truncation rounds.

The readers (:func:`read_ptm`, :func:`read_rti`) decode the bytes as RTIViewer does, truncation
to bytes included, and decode that display colour to linear light.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from relume import sphere
from relume.color import srgb_to_linear
from relume.errors import CaptureError
from relume.imageio import atomic_path
from relume.relight import RelightingModel

__all__ = [
    "PTMFileModel",
    "RTIFileModel",
    "fit_lrgb_ptm",
    "fit_hsh",
    "ptm_basis",
    "ptm_bytes",
    "read_ptm",
    "read_rti",
    "rti_bytes",
    "rtiviewer_hsh",
    "write_ptm",
    "write_rti",
]

PTM_VERSION = "PTM_1.2"
PTM_FORMAT = "PTM_FORMAT_LRGB"
HSH_COMMENT = "#HSH1.2"
HSH_TYPE = 3
#: The HSH order an export writes (9 terms; 2 gives 4).
HSH_ORDER = 3
#: RTIViewer's largest polar angle for HSH (``defaultrendering.h`` ``applyHSH``)
RTIVIEWER_MAX_THETA = math.pi / 2 - 0.04
#: RTIViewer truncates to bytes: aim half a level up so that it rounds
HALF_LEVEL = 0.5 / 255.0
#: float64 values per block of pixels in the fits (~128 MB)
_BLOCK_VALUES = 1 << 24


# --------------------------------------------------------------------------------------------
# The bases, as RTIViewer evaluates them
# --------------------------------------------------------------------------------------------

def ptm_basis(directions: np.ndarray) -> np.ndarray:
    """The PTM polynomial terms ``lu^2, lv^2, lu lv, lu, lv, 1`` (RTIViewer ``util.h``
    ``evalPoly``) with ``(lu, lv)`` the x and y of each unit direction.

    Parameters
    ----------
    directions : array_like, shape (q, 3) or (3,)

    Returns
    -------
    ndarray, shape (q, 6), float64
    """
    d = sphere.normalize(np.atleast_2d(directions))
    lu, lv = d[:, 0], d[:, 1]
    return np.stack([lu * lu, lv * lv, lu * lv, lu, lv, np.ones_like(lu)], axis=-1)


def rtiviewer_hsh(directions: np.ndarray, order: int = HSH_ORDER) -> np.ndarray:
    """Hemispherical harmonics as RTIViewer renders an ``.rti`` (``util.h`` ``getHSH``).

    :func:`relume.sphere.hsh` at the direction whose polar angle is clamped to
    ``pi/2 - 0.04`` (``defaultrendering.h`` ``applyHSH``), same azimuth.

    Parameters
    ----------
    directions : array_like, shape (q, 3) or (3,)
    order : int, default 3
        2 (4 terms) or 3 (9 terms).

    Returns
    -------
    ndarray, shape (q, order ** 2), float64
    """
    d = sphere.normalize(np.atleast_2d(directions))
    lowest = math.cos(RTIVIEWER_MAX_THETA)
    low = d[:, 2] < lowest
    if np.any(low):
        d = d.copy()
        planar = np.hypot(d[low, 0], d[low, 1])
        planar[planar == 0] = 1.0
        ring = math.sin(RTIVIEWER_MAX_THETA)
        d[low, 0] *= ring / planar
        d[low, 1] *= ring / planar
        d[low, 2] = lowest
    return sphere.hsh(d, order)


# --------------------------------------------------------------------------------------------
# Fitting
# --------------------------------------------------------------------------------------------

def _check_inputs(directions: np.ndarray, samples: np.ndarray, design: np.ndarray,
                  what: str) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``samples`` (q, H, W, 3) and the design's pseudo-inverse (k, q)."""
    d = np.asarray(directions, dtype=np.float64)
    s = np.asarray(samples)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must have shape (q, 3), got {d.shape}")
    if s.ndim != 4 or s.shape[0] != len(d) or s.shape[3] != 3:
        raise ValueError(f"samples must have shape ({len(d)}, H, W, 3) for {len(d)} "
                         f"directions, got {s.shape}")
    if np.any(sphere.normalize(d)[:, 2] < -1e-9):
        raise ValueError(f"{what} is hemispherical: every direction needs z >= 0")
    if np.linalg.matrix_rank(design) < design.shape[1]:
        raise ValueError(f"{what} has {design.shape[1]} terms; these {len(d)} directions do "
                         "not determine them (too few or degenerate)")
    return s, np.linalg.pinv(design)


def _row_blocks(samples: np.ndarray) -> list[slice]:
    """Row ranges whose float64 samples stay near :data:`_BLOCK_VALUES` values."""
    q, height, width, _ = samples.shape
    rows = max(1, _BLOCK_VALUES // max(1, q * width * 3))
    return [slice(r, min(r + rows, height)) for r in range(0, height, rows)]


def _targets(samples: np.ndarray, rows: slice) -> np.ndarray:
    """Encoded samples of a block of rows, half a level up, as (q, pixels, 3) float64."""
    block = np.clip(samples[:, rows].astype(np.float64), 0.0, 1.0) + HALF_LEVEL
    return block.reshape(len(samples), -1, 3)


def _lrgb_block(design: np.ndarray, pinv: np.ndarray, target: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """LRGB fit of one block: luminance coefficients (6, n) in units of colour 1, RGB bytes."""
    luma = target.mean(axis=2)                                   # (q, n): (R + G + B) / 3
    fitted = design @ (pinv @ luma)                              # the luminance's shape
    energy = np.sum(fitted * fitted, axis=0)
    chroma = np.einsum("qnc,qn->nc", target, fitted)
    chroma = np.clip(np.divide(chroma, energy[:, None], out=np.ones_like(chroma),
                               where=energy[:, None] > 1e-12), 0.0, None)
    peak = chroma.max(axis=1, keepdims=True)
    chroma = np.divide(chroma, peak, out=np.ones_like(chroma), where=peak > 1e-12)
    rgb = np.rint(chroma * 255.0).astype(np.uint8)
    colour = rgb.astype(np.float64) / 255.0                      # max channel exactly 1
    luminance = np.einsum("qnc,nc->qn", target, colour) / np.sum(colour * colour, axis=1)
    return pinv @ luminance, rgb


def fit_lrgb_ptm(directions: np.ndarray, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares LRGB PTM (Malzbender et al. 2001) of display-encoded samples.

    Per pixel: the luminance ``(R + G + B) / 3`` fitted by the biquadratic of :func:`ptm_basis`,
    the least-squares chroma for it scaled to a largest channel of 255, and the luminance
    refitted to the quantised colour (module docstring, "Choices of this writer").

    Parameters
    ----------
    directions : array_like, shape (q, 3)
        Unit light directions, z >= 0, at least 6 well spread.
    samples : array_like, shape (q, H, W, 3)
        Display-encoded sRGB values in [0, 1] at those directions.

    Returns
    -------
    luminance : ndarray, shape (6, H, W), float64
        ``a0 .. a5`` in RTIViewer's integer units (255 = colour 1), not yet quantised.
    rgb : ndarray, shape (H, W, 3), uint8
        The colour bytes: displayed colour = ``rgb * L / 255``.
    """
    design = ptm_basis(directions)
    s, pinv = _check_inputs(directions, samples, design, "a PTM")
    _, height, width, _ = s.shape
    luminance = np.empty((6, height, width))
    rgb = np.empty((height, width, 3), dtype=np.uint8)
    for rows in _row_blocks(s):
        coefficients, colour = _lrgb_block(design, pinv, _targets(s, rows))
        luminance[:, rows] = 255.0 * coefficients.reshape(6, -1, width)
        rgb[rows] = colour.reshape(-1, width, 3)
    return luminance, rgb


def fit_hsh(directions: np.ndarray, samples: np.ndarray, order: int = HSH_ORDER) -> np.ndarray:
    """Least-squares HSH of display-encoded samples, per channel, in RTIViewer's basis
    (:func:`rtiviewer_hsh`).

    Parameters
    ----------
    directions : array_like, shape (q, 3)
        Unit light directions, z >= 0, at least ``order ** 2`` well spread.
    samples : array_like, shape (q, H, W, 3)
        Display-encoded sRGB values in [0, 1].
    order : int, default 3
        2 (4 terms) or 3 (9 terms).

    Returns
    -------
    ndarray, shape (order ** 2, H, W, 3), float64
        Coefficients in colour units (a displayed colour of 1 is white), half a level up.
    """
    if order not in (2, 3):
        raise ValueError(f"HSH order must be 2 or 3, got {order}")
    design = rtiviewer_hsh(directions, order)
    s, pinv = _check_inputs(directions, samples, design, f"an order-{order} HSH")
    _, height, width, _ = s.shape
    out = np.empty((len(pinv), height, width, 3))
    for rows in _row_blocks(s):
        target = _targets(s, rows)
        out[:, rows] = np.tensordot(pinv, target, axes=(1, 0)).reshape(len(pinv), -1, width, 3)
    return out


# --------------------------------------------------------------------------------------------
# Quantisation
# --------------------------------------------------------------------------------------------

def _quantise_ptm(luminance: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bytes (H, W, 6), integer scales (6,) and integer biases (6,) for RTIViewer's
    ``int((byte - bias) * scale)`` (module docstring)."""
    scales, biases = ptm_quantisation(luminance.min(axis=(1, 2)), luminance.max(axis=(1, 2)))
    return ptm_codes(np.moveaxis(luminance, 0, -1), scales, biases), scales, biases


def ptm_quantisation(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer scales and biases (6,) of the luminance coefficients, from each one's lowest
    and highest value over the image (the range always holds 0)."""
    scales = np.empty(6, dtype=np.int64)
    biases = np.empty(6, dtype=np.int64)
    for i in range(6):
        lowest, highest = min(0.0, float(low[i])), max(0.0, float(high[i]))
        scales[i] = max(1, math.ceil((highest - lowest) / 254.0))
        biases[i] = math.ceil(-lowest / scales[i])
    return scales, biases


def ptm_codes(luminance: np.ndarray, scales: np.ndarray, biases: np.ndarray) -> np.ndarray:
    """Bytes (..., 6) of luminance coefficients (..., 6) under :func:`ptm_quantisation`."""
    return np.clip(np.rint(luminance / scales) + biases, 0, 255).astype(np.uint8)


def _quantise_hsh(coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bytes (H, W, 3, k), float32 scales (k,) and biases (k,) for RTIViewer's
    ``byte / 255 * scale + bias``."""
    axes = tuple(range(1, coefficients.ndim))
    scales, biases = hsh_quantisation(coefficients.min(axis=axes), coefficients.max(axis=axes))
    return hsh_codes(np.moveaxis(coefficients, 0, -1), scales, biases), scales, biases


def hsh_quantisation(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 scales and biases (k,) of the HSH terms, from each one's lowest and highest
    value over the image and the colours."""
    biases = np.asarray(low, dtype=np.float64).astype(np.float32)
    scales = np.maximum(np.asarray(high, np.float64) - np.asarray(low, np.float64),
                        1e-6).astype(np.float32)
    return scales, biases


def hsh_codes(coefficients: np.ndarray, scales: np.ndarray, biases: np.ndarray) -> np.ndarray:
    """Bytes (..., k) of HSH coefficients (..., k) under :func:`hsh_quantisation`."""
    level = (coefficients - biases.astype(np.float64)) / scales.astype(np.float64) * 255.0
    return np.clip(np.rint(level), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

def _write_atomically(path: Path, content: bytes) -> int:
    """Write ``content`` to ``path`` through a temporary file (:class:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(content)
    return len(content)


def ptm_bytes(codes: np.ndarray, scales: np.ndarray, biases: np.ndarray,
              rgb: np.ndarray) -> bytes:
    """The bytes of a PTM_1.2 PTM_FORMAT_LRGB file (module docstring).

    Parameters
    ----------
    codes : ndarray, shape (H, W, 6), uint8
        Luminance coefficient bytes a0..a5, row 0 at the top of the image.
    scales : array_like, shape (6,)
    biases : array_like of int, shape (6,)
    rgb : ndarray, shape (H, W, 3), uint8
        Colour bytes, row 0 at the top.
    """
    height, width = rgb.shape[:2]
    header = "\n".join([PTM_VERSION, PTM_FORMAT, str(width), str(height),
                        " ".join(f"{float(s):.6f}" for s in scales),
                        " ".join(str(int(b)) for b in biases)]) + "\n"
    return (header.encode("ascii") + np.ascontiguousarray(codes[::-1]).tobytes()
            + np.ascontiguousarray(rgb[::-1]).tobytes())


def write_ptm(path: str | Path, directions: np.ndarray, samples: np.ndarray) -> int:
    """Write RTIViewer's PTM_1.2 ``PTM_FORMAT_LRGB`` file fitted to ``samples``.

    :func:`fit_lrgb_ptm`, integer scale/bias quantisation and the layout of the module
    docstring; written atomically; the same inputs give the same bytes.

    Parameters
    ----------
    path : str or Path
        The ``.ptm`` file (replaced if it exists).
    directions : array_like, shape (q, 3)
        Unit light directions of the samples (z >= 0).
    samples : array_like, shape (q, H, W, 3)
        Display-encoded sRGB values in [0, 1] (:func:`relume.export.sampling.sample_srgb`).

    Returns
    -------
    int
        The file's size in bytes.
    """
    luminance, rgb = fit_lrgb_ptm(directions, samples)
    codes, scales, biases = _quantise_ptm(luminance)
    return _write_atomically(Path(path), ptm_bytes(codes, scales, biases, rgb))


def rti_bytes(codes: np.ndarray, scales: np.ndarray, biases: np.ndarray) -> bytes:
    """The bytes of an HSH ``.rti`` file (module docstring).

    Parameters
    ----------
    codes : ndarray, shape (H, W, 3, k), uint8
        Per pixel and colour the k term bytes; row 0 at the top (written first).
    scales, biases : array_like, shape (k,)
        Written as little-endian float32.
    """
    height, width, _, k = codes.shape
    header = f"{HSH_COMMENT}\n{HSH_TYPE}\n{width} {height} 3\n{k} 2 1\n".encode("ascii")
    return (header + np.asarray(scales, dtype="<f4").tobytes()
            + np.asarray(biases, dtype="<f4").tobytes() + np.ascontiguousarray(codes).tobytes())


def write_rti(path: str | Path, directions: np.ndarray, samples: np.ndarray, *,
              order: int = HSH_ORDER) -> int:
    """Write RTIViewer's HSH ``.rti`` file fitted to ``samples``.

    :func:`fit_hsh` per channel, per-term float scale/bias quantisation and the layout of the
    module docstring; written atomically; the same inputs give the same bytes.

    Parameters
    ----------
    path : str or Path
        The ``.rti`` file (replaced if it exists).
    directions : array_like, shape (q, 3)
        Unit light directions of the samples (z >= 0).
    samples : array_like, shape (q, H, W, 3)
        Display-encoded sRGB values in [0, 1].
    order : int, default 3
        3 (9 terms) or 2 (4 terms).

    Returns
    -------
    int
        The file's size in bytes.
    """
    codes, scales, biases = _quantise_hsh(fit_hsh(directions, samples, order))
    return _write_atomically(Path(path), rti_bytes(codes, scales, biases))


# --------------------------------------------------------------------------------------------
# Reading: relighting models of the files
# --------------------------------------------------------------------------------------------

class _FileModel(RelightingModel):
    """A relighting model read from an RTIViewer file: ``k`` coefficient images of encoded
    colour and a basis; ``render`` truncates to bytes and clamps as RTIViewer's ``tobyte``
    does, then decodes to linear light (``space = "srgb"``)."""

    hemispherical = True
    space = "srgb"
    quadrature_spacing_deg = 3.0

    def __init__(self, path: Path, coefficients: np.ndarray) -> None:
        self.path = path
        self.coefficients = coefficients.astype(np.float32)
        self.directions = np.zeros((0, 3))
        self.full_sphere = False
        self.zero_below_horizon = True

    @property
    def width(self) -> int:
        return self.shape[1]

    @property
    def height(self) -> int:
        return self.shape[0]

    def render(self, direction: np.ndarray) -> np.ndarray:
        """Image under a point light from ``direction`` ((3,) or (q, 3)): the colour RTIViewer
        displays, decoded to linear float32; black below the horizon."""
        d = np.asarray(direction, dtype=np.float64)
        weights = self.basis(d).astype(np.float32)
        encoded = np.tensordot(weights, self.coefficients, axes=(1, 0))
        shown = np.floor(np.clip(encoded * np.float32(255.0), 0.0, 255.0)) / np.float32(255.0)
        images = srgb_to_linear(shown.astype(np.float32))
        return images[0] if d.ndim == 1 else images

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.path}: {self.width}x{self.height}, {self.k} terms>"


class PTMFileModel(_FileModel):
    """An LRGB PTM file as a relighting model (what RTIViewer shows).

    Coefficient image ``i`` holds ``a_i * rgb / 255^2`` (per channel), so that the encoded
    colour is ``ptm_basis(d) @ coefficients`` (``defaultrendering.h`` ``applyPtmLRGB``).

    Attributes
    ----------
    scale : ndarray, shape (6,) ; bias : ndarray, shape (6,)
        The header's values.
    luminance : ndarray, shape (6, H, W), float64
        RTIViewer's integer coefficients ``int((byte - bias) * scale)``.
    rgb : ndarray, shape (H, W, 3), uint8
        The colour bytes, row 0 at the top.
    """

    name = "ptm-lrgb"

    def __init__(self, path: Path, scale: np.ndarray, bias: np.ndarray, codes: np.ndarray,
                 rgb: np.ndarray) -> None:
        self.scale, self.bias, self.rgb = scale, bias, rgb
        self.luminance = np.trunc((np.moveaxis(codes, -1, 0).astype(np.float64)
                                   - bias[:, None, None]) * scale[:, None, None])
        colour = rgb.astype(np.float64) / (255.0 * 255.0)
        super().__init__(path, self.luminance[..., None] * colour[None])

    def _basis(self, q: np.ndarray) -> np.ndarray:
        return ptm_basis(q)


class RTIFileModel(_FileModel):
    """An HSH ``.rti`` file as a relighting model (what RTIViewer shows).

    Coefficient image ``k`` holds ``byte / 255 * scale_k + bias_k`` per channel; the basis is
    :func:`rtiviewer_hsh` (``hsh.cpp``, ``defaultrendering.h`` ``applyHSH``).

    Attributes
    ----------
    order : int
        2 or 3.
    scale, bias : ndarray, shape (order ** 2,), float32
        The file's values.
    """

    def __init__(self, path: Path, scale: np.ndarray, bias: np.ndarray,
                 codes: np.ndarray) -> None:
        self.scale, self.bias = scale, bias
        self.order = int(round(math.sqrt(len(scale))))
        self.name = f"rti-hsh{self.order}"
        values = (np.moveaxis(codes, -1, 0).astype(np.float64) / 255.0
                  * scale.astype(np.float64)[:, None, None, None]
                  + bias.astype(np.float64)[:, None, None, None])
        super().__init__(path, values)

    def _basis(self, q: np.ndarray) -> np.ndarray:
        return rtiviewer_hsh(q, self.order)


class _Header:
    """Lines of an ASCII header followed by binary data, read from the file's bytes."""

    def __init__(self, path: Path, data: bytes) -> None:
        self.path, self.data, self.offset, self.line = path, data, 0, 0

    def error(self, problem: str) -> CaptureError:
        return CaptureError(problem, self.path, line=self.line or None,
                            fix="write the file again (relume export ... --to ptm|rti)")

    def next_line(self, what: str) -> str:
        end = self.data.find(b"\n", self.offset)
        if end < 0:
            self.line += 1
            raise self.error(f"truncated: the header ends before its {what}")
        raw = self.data[self.offset:end]
        self.offset, self.line = end + 1, self.line + 1
        try:
            return raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise self.error(f"not a text line where the header's {what} should be") from None

    def numbers(self, what: str, count: int, kind=float) -> list:
        text = self.next_line(what)
        try:
            values = [kind(v) for v in text.split()]
        except ValueError:
            values = []
        if len(values) != count:
            raise self.error(f"expected {count} number{'s' if count > 1 else ''} "
                             f"({what}), found {text[:60]!r}")
        return values

    def rest(self, size: int, what: str) -> bytes:
        available = len(self.data) - self.offset
        if available < size:
            raise CaptureError(f"truncated: {what} needs {size} bytes after the header, the "
                               f"file has {available}", self.path,
                               fix="write the file again (the copy is incomplete)")
        return self.data[self.offset:self.offset + size]


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as error:
        raise CaptureError(f"cannot read the file ({error.strerror or error})", path) from None


def _dimensions(header: _Header, width: int, height: int) -> tuple[int, int]:
    if width <= 0 or height <= 0:
        raise header.error(f"image size {width} x {height} is not positive")
    return width, height


def read_ptm(path: str | Path) -> PTMFileModel:
    """Read a PTM_1.2 ``PTM_FORMAT_LRGB`` file (module docstring) as a relighting model.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    PTMFileModel

    Raises
    ------
    CaptureError
        The file cannot be read, is not an uncompressed LRGB PTM_1.2, or is truncated or
        malformed (the message names the file and the header line).
    """
    path = Path(path)
    header = _Header(path, _read_bytes(path))
    version = header.next_line("version")
    if version != PTM_VERSION:
        raise header.error(f"not a {PTM_VERSION} file (first line {version[:40]!r})")
    form = header.next_line("format")
    if form != PTM_FORMAT:
        raise header.error(f"format {form[:40]!r}: relume reads {PTM_FORMAT} (uncompressed) "
                           "PTM files only")
    width, height = _dimensions(header, *header.numbers("width", 1, int),
                                *header.numbers("height", 1, int))
    scale = np.asarray(header.numbers("scales", 6), dtype=np.float64)
    bias = np.asarray(header.numbers("biases", 6), dtype=np.float64)
    pixels = width * height
    data = np.frombuffer(header.rest(9 * pixels, f"a {width} x {height} LRGB PTM"), np.uint8)
    codes = data[:6 * pixels].reshape(height, width, 6)[::-1]
    rgb = data[6 * pixels:].reshape(height, width, 3)[::-1]
    return PTMFileModel(path, scale, bias, np.ascontiguousarray(codes),
                        np.ascontiguousarray(rgb))


def _hsh_terms(header: _Header, terms: int) -> int:
    terms = {1: 4, 2: 9}.get(terms, terms)  # RTIViewer's universalrti.cpp maps 1, 2 too
    if terms not in (4, 9):
        raise header.error(f"{terms} HSH terms: relume reads orders 2 and 3 (4 or 9 terms)")
    return terms


def read_rti(path: str | Path) -> RTIFileModel:
    """Read an HSH ``.rti`` file (module docstring) as a relighting model.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    RTIFileModel

    Raises
    ------
    CaptureError
        The file cannot be read, is not an HSH ``.rti`` with 3 colours and byte elements, or
        is truncated or malformed (the message names the file and the header line).
    """
    path = Path(path)
    header = _Header(path, _read_bytes(path))
    line = header.next_line("RTI type")
    while line.startswith("#"):
        line = header.next_line("RTI type")
    if line != str(HSH_TYPE):
        raise header.error(f"RTI type {line[:40]!r}: relume reads HSH .rti files (type 3) only")
    width, height, colours = header.numbers("width, height and colours", 3, int)
    width, height = _dimensions(header, width, height)
    if colours != 3:
        raise header.error(f"{colours} colours per pixel: relume reads RGB (3) only")
    terms, _, element = header.numbers("terms, basis type and element size", 3, int)
    terms = _hsh_terms(header, terms)
    if element != 1:
        raise header.error(f"element size {element}: relume reads 1-byte coefficients only")
    size = 8 * terms + 3 * terms * width * height
    data = header.rest(size, f"a {width} x {height} HSH with {terms} terms")
    scale = np.frombuffer(data[:4 * terms], dtype="<f4").astype(np.float32)
    bias = np.frombuffer(data[4 * terms:8 * terms], dtype="<f4").astype(np.float32)
    if not (np.all(np.isfinite(scale)) and np.all(np.isfinite(bias))):
        raise header.error("the scales or biases are not finite numbers")
    codes = np.frombuffer(data[8 * terms:], dtype=np.uint8).reshape(height, width, 3, terms)
    return RTIFileModel(path, scale, bias, np.ascontiguousarray(codes))
