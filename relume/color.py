"""Colour: the sRGB transfer function and luminance.

All arithmetic in relume happens on linear values (METHOD.md, "Data model"); these functions
are the only places where encoded values are produced or consumed.
"""

from __future__ import annotations

import numpy as np

# Rec. 709 / sRGB primaries: relative luminance of linear RGB.
LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values in [0, 1] to linear light (IEC 61966-2-1), float64."""
    v = np.asarray(values, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """Encode linear values to sRGB in [0, 1] (clipped to [0, 1] first), float64."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * v ** (1 / 2.4) - 0.055)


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


def srgb_encode_extended(values: np.ndarray) -> np.ndarray:
    """The sRGB curve extended to all reals (odd, power law above 1), float64.

    Used where encoded values are modelled rather than stored: the RTI models fit encoded
    pixels, and an HDR capture must not be clipped at 1 on the way.
    """
    v = np.asarray(values, dtype=np.float64)
    a = np.abs(v)
    return np.sign(v) * np.where(a <= 0.0031308, a * 12.92, 1.055 * a ** (1 / 2.4) - 0.055)


def srgb_decode_extended(values: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_encode_extended`, float64."""
    v = np.asarray(values, dtype=np.float64)
    a = np.abs(v)
    return np.sign(v) * np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)
