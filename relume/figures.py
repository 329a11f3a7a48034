"""Figures and summaries of the segmentation and of the upsampled maps, for people: the montage
of ``relume segment`` (:func:`write_montage`), the edge strip of ``relume segment --strip``
(:func:`write_strip`) and the command line's summary of a segmentation (:func:`describe`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relume.field import ReflectanceField
from relume.segmentation import Segmentation, format_ring_report, shadow_share_per_ring

__all__ = ["describe", "montage_indices", "write_montage", "write_strip"]


def montage_indices(directions: np.ndarray, highlight_share: np.ndarray, count: int = 4) -> list[int]:
    """Lights for the montage: half spread over elevation, half the images with the largest
    highlight share (so the highlight separation is visible), shown lowest to highest."""
    order = np.argsort(directions[:, 2])
    spread = order[np.linspace(0, len(order) - 1, max(1, count - count // 2)).round().astype(int)]
    bright = [i for i in np.argsort(-highlight_share) if highlight_share[i] > 0][:count // 2]
    picks = list(dict.fromkeys(int(i) for i in list(spread) + list(bright)))
    return sorted(picks, key=lambda i: directions[i, 2])


def write_montage(path: Path, field: ReflectanceField, seg: Segmentation, count: int = 4) -> None:
    """A figure of a few light directions: image with the highlight mask outlined in yellow,
    highlight-free ``D``, highlight layer ``H`` (brightened), and the shadow map (white lit)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from relume.color import to_srgb8

    picks = montage_indices(field.directions, seg.highlight_mask.mean(axis=(1, 2)), count)
    columns = ("image + highlight mask", "diffuse D", "highlight H (x4)", "shadow map (white = lit)")
    h, w = field.shape[:2]
    fig, axes = plt.subplots(len(picks), 4, squeeze=False,
                             figsize=(4 * 2.6 * w / max(h, w) + 0.4, len(picks) * 2.6 * h / max(h, w) + 0.6))
    for row, i in enumerate(picks):
        elevation = np.degrees(np.arcsin(np.clip(field.directions[i, 2], -1, 1)))
        image = to_srgb8(field.images[i])
        overlay = image.copy()
        overlay[seg.highlight_mask[i]] = (0.5 * overlay[seg.highlight_mask[i]] + [127, 127, 0]).astype(np.uint8)
        panels = (overlay, to_srgb8(seg.diffuse[i]), to_srgb8(4 * seg.highlight[i]),
                  np.where(seg.lit[i], 255, 0).astype(np.uint8))
        for col, panel in enumerate(panels):
            ax = axes[row, col]
            ax.imshow(panel, cmap="gray" if panel.ndim == 2 else None, vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(columns[col], fontsize=8)
        axes[row, 0].set_ylabel(f"{field.names[i]}\nelev. {elevation:.0f} deg", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def describe(seg: Segmentation, field: ReflectanceField) -> str:
    """A summary of a segmentation for the command line."""
    lines = [f"highlight pixels  {100 * seg.highlight_mask.mean():.2f}% of all pixels "
             f"({int(np.count_nonzero(seg.highlight_mask.any(axis=(1, 2))))} of {field.n} images have some)",
             f"shadow pixels     {100 * (1 - seg.lit.mean()):.2f}% of all pixels",
             "shadow share per elevation ring:",
             format_ring_report(shadow_share_per_ring(seg.lit, field.directions))]
    return "\n".join(lines)


def write_strip(path: Path, t: np.ndarray, lit: np.ndarray, highlight: np.ndarray,
                title: str = "") -> None:
    """A figure of synthesised maps along one edge: shadow maps above, highlight layers
    (brightened 4x) below, one column per position ``t`` from one end (0) to the other (1);
    the measured ends are framed in green."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from relume.color import to_srgb8
    from relume.imageio import atomic_path

    h, w = lit.shape[1:3]
    fig, axes = plt.subplots(2, len(t), squeeze=False, figsize=(1.9 * len(t) * w / max(h, w) + 0.3,
                                                               2 * 1.9 * h / max(h, w) + 0.8))
    for k in range(len(t)):
        axes[0, k].imshow(np.where(lit[k], 255, 0).astype(np.uint8), cmap="gray", vmin=0, vmax=255)
        axes[1, k].imshow(to_srgb8(4 * highlight[k]))
        axes[0, k].set_title(f"t = {t[k]:.3f}" + (" (measured)" if k in (0, len(t) - 1) else ""),
                             fontsize=7)
        for row in range(2):
            ax = axes[row, k]
            ax.set_xticks([])
            ax.set_yticks([])
            if k in (0, len(t) - 1):
                for spine in ax.spines.values():
                    spine.set_color("tab:green")
                    spine.set_linewidth(2)
    axes[0, 0].set_ylabel("shadow S", fontsize=8)
    axes[1, 0].set_ylabel("highlight H x4", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
