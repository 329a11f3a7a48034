"""Writing what the segmentation decided, in a layout other tools can read.

``relume segment CAPTURE -o OUTDIR`` writes (all at once: the folder appears complete or not at
all):

- ``reference.exr``: the reference image ``P`` (one channel ``Y``, linear luminance);
- ``highlight_mask/STEM.png`` and ``shadow/STEM.png``: 8-bit masks, 255 = highlight / lit;
- ``diffuse/STEM.exr`` (``D``) and ``highlight/STEM.exr`` (``H``): linear float EXR;
- ``maps.zarr``: the same maps as one zarr v3 store for the pipeline (``reference``,
  ``highlight_mask`` and ``lit`` bit-packed per image, ``diffuse``, ``highlight``, with the
  directions and names as attributes);
- ``montage.png``: a few light directions side by side (image, highlight mask, D, H, shadow map);
- ``rings.txt``: the share of pixels labelled shadow per elevation ring;
- ``config.json``: the configuration used (without its ``execution`` section, which changes
  nothing in the maps; :meth:`relume.config.Config.from_file` reads it back).

``STEM`` is the image name without extension, path separators replaced by ``__``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from relume.field import ReflectanceField
from relume.segmentation import (Segmentation, format_ring_report, pack_shadow_maps,
                                 shadow_share_per_ring, unpack_shadow_maps)

MAPS_TAG = "relume-segmentation"


def stem_of(name: str) -> str:
    """File stem for an image name: extension dropped, path separators replaced by ``__``."""
    return str(Path(name).with_suffix("").as_posix()).replace("/", "__").replace("\\", "__")


def write_segmentation(field: ReflectanceField, seg: Segmentation, outdir: str | Path,
                       config=None, overwrite: bool = False, montage_lights: int = 4) -> Path:
    """Write every map of ``seg`` to ``outdir`` in the layout of the module docstring."""
    from relume.capture import atomic_directory
    from relume.imageio import write_image
    from relume.outputs import check_output

    outdir = check_output(outdir, overwrite)
    with atomic_directory(outdir) as tmp:
        write_image(tmp / "reference.exr", seg.reference[..., None])
        for i, name in enumerate(field.names):
            stem = stem_of(name)
            _write_mask(tmp / "highlight_mask" / f"{stem}.png", seg.highlight_mask[i])
            _write_mask(tmp / "shadow" / f"{stem}.png", seg.lit[i])
            write_image(tmp / "diffuse" / f"{stem}.exr", seg.diffuse[i])
            write_image(tmp / "highlight" / f"{stem}.exr", seg.highlight[i])
        save_maps(field, seg, tmp / "maps.zarr")
        rings = format_ring_report(shadow_share_per_ring(seg.lit, field.directions))
        (tmp / "rings.txt").write_text(rings + "\n")
        if config is not None:
            (tmp / "config.json").write_text(
                json.dumps(config.method_dict(), indent=2, sort_keys=True) + "\n")
        write_montage(tmp / "montage.png", field, seg, montage_lights)
    return outdir


def _write_mask(path: Path, mask: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".png", np.where(mask, 255, 0).astype(np.uint8))
    if not ok:
        raise OSError(f"cannot encode {path}")
    data.tofile(str(path))


def save_maps(field: ReflectanceField, seg: Segmentation, path: Path) -> None:
    """The segmentation as one zarr v3 store (one chunk per light)."""
    import zarr

    root = zarr.open_group(str(path), mode="w")
    root.attrs.update({"format": MAPS_TAG, "version": 1, "names": field.names,
                       "directions": field.directions.tolist(),
                       "shape": list(seg.lit.shape)})
    root.create_array("reference", data=seg.reference)
    for key, masks in (("highlight_mask", seg.highlight_mask), ("lit", seg.lit)):
        packed, _ = pack_shadow_maps(masks)
        root.create_array(key, data=packed, chunks=(1, packed.shape[1]))
    for key, images in (("diffuse", seg.diffuse), ("highlight", seg.highlight)):
        array = root.create_array(key, shape=images.shape, dtype="float32",
                                  chunks=(1,) + images.shape[1:])
        for i in range(len(images)):
            array[i] = images[i]


def load_maps(path: str | Path) -> tuple[dict, Segmentation]:
    """Read a store written by :func:`save_maps`: (attributes, segmentation)."""
    import zarr

    root = zarr.open_group(str(path), mode="r")
    attrs = dict(root.attrs)
    if attrs.get("format") != MAPS_TAG:
        raise ValueError(f"{path}: not a relume segmentation store")
    shape = tuple(attrs["shape"])
    seg = Segmentation(
        reference=np.asarray(root["reference"][...]),
        highlight_mask=unpack_shadow_maps(np.asarray(root["highlight_mask"][...]), shape),
        diffuse=np.asarray(root["diffuse"][...]),
        highlight=np.asarray(root["highlight"][...]),
        lit=unpack_shadow_maps(np.asarray(root["lit"][...]), shape),
    )
    return attrs, seg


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
