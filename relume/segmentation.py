"""Segmentation of the input images into highlights and shadows (paper section 4).

This module starts with the reference image ``P``; the highlight and shadow maps build on it.
"""

from __future__ import annotations

import numpy as np

from relume.color import luminance

REFERENCE_QUANTILE = 0.9   # the paper's P_230 of 256 images


def reference_image(images: np.ndarray, quantile: float = REFERENCE_QUANTILE,
                    rows_per_chunk: int = 64) -> np.ndarray:
    """The reference image ``P`` of paper section 4: per pixel, the luminance at rank
    ``round(quantile * (n - 1))`` of its sorted luminances over all lights (METHOD.md).

    Computed in strips of ``rows_per_chunk`` image rows with a partial sort, so memory stays at
    one strip of luminances, never a sorted copy of the field.

    Parameters
    ----------
    images : (n, H, W, C) linear images (an array or any array-like indexable by rows).
    quantile : rank quantile in [0, 1]; 0.9 is the paper's choice (230 of 256).

    Returns
    -------
    (H, W) float32 luminance image.
    """
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    n, height, width = images.shape[:3]
    rank = int(round(quantile * (n - 1)))
    out = np.empty((height, width), dtype=np.float32)
    for top in range(0, height, rows_per_chunk):
        strip = luminance(np.asarray(images[:, top:top + rows_per_chunk]))
        out[top:top + rows_per_chunk] = np.partition(strip, rank, axis=0)[rank]
    return out
