"""Colour: the sRGB transfer function, luminance, and tests over a pixel's channels.

All arithmetic in relume happens on linear values (METHOD.md, "Data model"); these functions
are the only places where encoded values are produced or consumed.
"""

from __future__ import annotations

import numpy as np

# Rec. 709 / sRGB primaries: relative luminance of linear RGB.
LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


def _encode_curve(a: np.ndarray) -> np.ndarray:
    """The sRGB encoding curve on non-negative values (no clipping), same float dtype."""
    out = np.atleast_1d(a * np.asarray(12.92, a.dtype))
    high = np.atleast_1d(a > 0.0031308)
    out[high] = 1.055 * np.power(np.atleast_1d(a)[high], 1 / 2.4) - 0.055
    return out.reshape(np.shape(a))


def _decode_curve(a: np.ndarray) -> np.ndarray:
    """The sRGB decoding curve on non-negative values (no clipping), same float dtype."""
    out = np.atleast_1d(a / np.asarray(12.92, a.dtype))
    high = np.atleast_1d(a > 0.04045)
    out[high] = np.power((np.atleast_1d(a)[high] + 0.055) / 1.055, 2.4)
    return out.reshape(np.shape(a))


def _as_float(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values)
    return v if v.dtype in (np.float32, np.float64) else v.astype(np.float64)


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values in [0, 1] to linear light (IEC 61966-2-1).

    Float32 input stays float32; anything else is computed in float64."""
    return _decode_curve(np.clip(_as_float(values), 0.0, 1.0))


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """Encode linear values to sRGB in [0, 1] (clipped to [0, 1] first).

    Float32 input stays float32; anything else is computed in float64."""
    return _encode_curve(np.clip(_as_float(values), 0.0, 1.0))


def to_srgb8(image: np.ndarray) -> np.ndarray:
    """Linear image to 8-bit sRGB, as the RTI literature measures PSNR and SSIM."""
    return np.round(linear_to_srgb(image) * 255.0).astype(np.uint8)


def luminance(images: np.ndarray) -> np.ndarray:
    """Relative luminance of linear images ``(..., C)``: Rec. 709 weights for RGB, the single
    channel itself for grey images, the channel mean otherwise. Returns float32 ``(...)``."""
    images = np.asarray(images)
    channels = images.shape[-1]
    if channels == 3:
        return np.tensordot(images, LUMINANCE_WEIGHTS, axes=([-1], [0])).astype(np.float32)
    if channels == 1:
        return images[..., 0].astype(np.float32)
    return images.mean(axis=-1, dtype=np.float32)


def all_channels(test: np.ndarray) -> np.ndarray:
    """``test.all(axis=-1)`` of a bool ``(..., C)`` array, computed channel by channel: numpy's
    reduction over a short last axis is about six times slower (0.46 against 0.08 s on a
    24 MP RGB image)."""
    test = np.asarray(test, dtype=bool)
    every = test[..., 0].copy()
    for c in range(1, test.shape[-1]):
        every &= test[..., c]
    return every


def srgb_encode_extended(values: np.ndarray) -> np.ndarray:
    """The sRGB curve extended to all reals (odd, power law above 1).

    Used where encoded values are modelled rather than stored: the RTI models fit encoded
    pixels, and an HDR capture must not be clipped at 1 on the way.
    """
    v = _as_float(values)
    return np.copysign(_encode_curve(np.abs(v)), v)


def srgb_decode_extended(values: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_encode_extended`."""
    v = _as_float(values)
    return np.copysign(_decode_curve(np.abs(v)), v)
