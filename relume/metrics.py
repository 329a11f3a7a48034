"""Image-quality metrics of the evaluation protocol (METHOD.md, "Evaluation protocol").

- PSNR and SSIM on 8-bit sRGB (peak 255; SSIM as scikit-image computes it on the uint8 images
  with ``channel_axis=-1``), for comparability with the RTI literature.
- PSNR on linear values, with one peak for the whole test set: the 99.9th percentile of the
  ground-truth test images.
- FLIP (LDR, on the sRGB images, 67 pixels per degree), from the ``flip-evaluator`` package.
- Region PSNR pooled over all test images, and the temporal error on a light path.

A PSNR of identical images would be infinite; the squared error is floored at ``MSE_FLOOR`` so
that every number stays finite in JSON.
"""

from __future__ import annotations

import numpy as np

from relume.color import to_srgb8

MSE_FLOOR = 1e-10


def psnr_from_mse(mse: float, peak: float) -> float:
    """PSNR in dB for a mean squared error and a peak value."""
    return float(10.0 * np.log10(peak ** 2 / max(float(mse), MSE_FLOOR)))


def psnr_srgb8(predicted: np.ndarray, truth: np.ndarray) -> float:
    """PSNR on 8-bit sRGB (peak 255) of two linear images."""
    diff = to_srgb8(predicted).astype(np.float64) - to_srgb8(truth).astype(np.float64)
    return psnr_from_mse(np.mean(diff ** 2), 255.0)


def psnr_linear(predicted: np.ndarray, truth: np.ndarray, peak: float) -> float:
    """PSNR on linear values with the given peak (the test set's 99.9th percentile)."""
    diff = np.asarray(predicted, np.float64) - np.asarray(truth, np.float64)
    return psnr_from_mse(np.mean(diff ** 2), peak)


def ssim_srgb8(predicted: np.ndarray, truth: np.ndarray) -> float:
    """SSIM of the 8-bit sRGB images (scikit-image defaults, ``data_range=255``)."""
    from skimage.metrics import structural_similarity

    a, b = to_srgb8(predicted), to_srgb8(truth)
    if a.shape[-1] == 1:
        return float(structural_similarity(a[..., 0], b[..., 0], data_range=255))
    return float(structural_similarity(a, b, channel_axis=-1, data_range=255))


def flip_ldr(predicted: np.ndarray, truth: np.ndarray, return_map: bool = False):
    """Mean LDR-FLIP error of the sRGB images (67 pixels per degree, the default)."""
    import flip_evaluator

    a = to_srgb8(predicted).astype(np.float32) / 255.0
    b = to_srgb8(truth).astype(np.float32) / 255.0
    if a.shape[-1] == 1:
        a, b = np.repeat(a, 3, axis=-1), np.repeat(b, 3, axis=-1)
    error_map, mean, _ = flip_evaluator.evaluate(b, a, "LDR", inputsRGB=True, applyMagma=False)
    return (float(mean), np.asarray(error_map)) if return_map else float(mean)


def linear_peak(truth_images: np.ndarray, percentile: float = 99.9) -> float:
    """The linear PSNR peak of a test set: a high percentile of all ground-truth values."""
    return float(max(np.percentile(np.asarray(truth_images), percentile), 1e-6))


class PooledError:
    """Squared error accumulated over many images inside a region, for region PSNR."""

    def __init__(self) -> None:
        self.sum = 0.0
        self.count = 0

    def add(self, predicted: np.ndarray, truth: np.ndarray, region: np.ndarray) -> None:
        """Add the 8-bit sRGB squared error of the pixels where ``region`` (H, W) is True."""
        if not np.any(region):
            return
        diff = to_srgb8(predicted[region]).astype(np.float64) - to_srgb8(truth[region]).astype(np.float64)
        self.sum += float(np.sum(diff ** 2))
        self.count += diff.size

    def psnr(self) -> float | None:
        """Pooled PSNR (peak 255), or None for an empty region."""
        return None if self.count == 0 else psnr_from_mse(self.sum / self.count, 255.0)


def temporal_error(predicted: np.ndarray, truth: np.ndarray, peak: float) -> float:
    """Mean |(I[t+1] - I[t]) - (G[t+1] - G[t])| over t and pixels, on linear values divided by
    ``peak`` (METHOD.md): how much a method's motion along a light path differs from the truth."""
    p = np.diff(np.asarray(predicted, np.float64), axis=0)
    g = np.diff(np.asarray(truth, np.float64), axis=0)
    return float(np.mean(np.abs(p - g)) / peak)
