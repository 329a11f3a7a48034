"""Writing what the segmentation decided, in a layout other tools can read.

``relume segment CAPTURE -o OUTDIR`` writes (all at once: the folder appears complete or not at
all):

- ``reference.exr``: the reference image ``P`` (one channel ``Y``, linear luminance);
- ``highlight_mask/STEM.png`` and ``shadow/STEM.png``: 8-bit masks, 255 = highlight / lit;
- ``diffuse/STEM.exr`` (``D``) and ``highlight/STEM.exr`` (``H``): linear float EXR;
- ``maps.zarr``: the same maps as one zarr v3 store for the pipeline (``reference``,
  ``highlight_mask`` and ``lit`` bit-packed per image, ``diffuse``, ``highlight``, with the
  directions and names as attributes);
- ``montage.png``: a few light directions side by side (image, highlight mask, D, H, shadow map;
  :func:`relume.figures.write_montage`);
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

__all__ = ["MAPS_TAG", "load_maps", "save_maps", "stem_of", "write_segmentation"]

MAPS_TAG = "relume-segmentation"


def stem_of(name: str) -> str:
    """File stem for an image name: extension dropped, path separators replaced by ``__``."""
    return str(Path(name).with_suffix("").as_posix()).replace("/", "__").replace("\\", "__")


def write_segmentation(field: ReflectanceField, seg: Segmentation, outdir: str | Path,
                       config=None, overwrite: bool = False, montage_lights: int = 4) -> Path:
    """Write every map of ``seg`` to ``outdir`` in the layout of the module docstring."""
    from relume.capture import atomic_directory
    from relume.figures import write_montage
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
