"""The reflectance field: images of one static view, each lit by one distant light.

This is the data model of METHOD.md ("Data model"): ``n`` images ``R[i]`` of shape
``(H, W, C)``, linear float32 radiance, each with a unit light direction ``d[i]``
(x to the image right, y to the image top, z towards the camera; z > 0 is the upper
hemisphere).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from relume.errors import OptionError

MIN_HOLDOUT_LIGHTS = 3   # a holdout split needs this many training and this many test lights


@dataclass
class ReflectanceField:
    """A sampled 4D reflectance field (paper section 3).

    Parameters
    ----------
    images : ndarray, shape (n, H, W, C), float32
        Linear radiance, one image per light. All lights are of equal power: per-light
        intensity factors have already been divided out.
    directions : ndarray, shape (n, 3), float64
        Unit vectors from the object towards each light.
    names : list of str
        One name per image (the file name relative to the capture folder, or a
        generated name), in the same order as ``images``.
    mask : ndarray, shape (H, W), bool, optional
        Pixels that belong to the object (True) when the capture defines one.
    metadata : dict
        Free-form facts about the capture: ``source`` (path), ``encoding`` of the files it
        was decoded from, ``full_sphere`` (lights on both hemispheres), and so on.
    """

    images: np.ndarray
    directions: np.ndarray
    names: list[str]
    mask: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.directions = np.asarray(self.directions, dtype=np.float64).reshape(-1, 3)
        if self.images.ndim == 3:
            self.images = self.images[..., None]
        if self.images.ndim != 4:
            raise ValueError(f"images must be (n, H, W, C), got shape {self.images.shape}")
        # shape[0], not len(): a lazy zarr array has no len()
        if self.images.shape[0] != len(self.directions) or len(self.names) != len(self.directions):
            raise ValueError(
                f"{self.images.shape[0]} images, {len(self.directions)} directions and "
                f"{len(self.names)} names: they must agree"
            )
        self.names = list(self.names)

    @property
    def n(self) -> int:
        """Number of lights (images)."""
        return len(self.directions)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Image shape ``(H, W, C)``."""
        return tuple(self.images.shape[1:])  # type: ignore[return-value]

    @property
    def full_sphere(self) -> bool:
        """True when the lights cover both hemispheres (a light stage), see METHOD.md."""
        return bool(self.metadata.get("full_sphere", False))

    def subset(self, indices: Sequence[int] | np.ndarray) -> "ReflectanceField":
        """The field restricted to the lights ``indices`` (in that order)."""
        idx = np.asarray(indices, dtype=np.int64)
        return ReflectanceField(
            images=np.asarray(self.images[idx]),
            directions=self.directions[idx].copy(),
            names=[self.names[i] for i in idx],
            mask=None if self.mask is None else self.mask.copy(),
            metadata=dict(self.metadata),
        )

    def holdout(self, every: int) -> tuple["ReflectanceField", "ReflectanceField"]:
        """Split into (training, held-out): lights with 0-based index ``i % every == 0``
        are held out (METHOD.md, "Evaluation protocol")."""
        if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 2:
            raise OptionError(f"--holdout {every!r}: holding out every K-th light needs a whole "
                              "K >= 2 (e.g. --holdout 4)")
        index = np.arange(self.n)
        test = index[index % every == 0]
        train = index[index % every != 0]
        if min(len(test), len(train)) < MIN_HOLDOUT_LIGHTS:
            largest = (self.n - 1) // (MIN_HOLDOUT_LIGHTS - 1)  # ceil(n / K) >= 3
            fix = (f"e.g. --holdout {min(4, largest)}; at most {largest} for this capture"
                   if largest >= 2 else "give a separate --test capture")
            raise OptionError(f"--holdout {every} on {self.n} lights leaves {len(train)} training "
                              f"and {len(test)} test lights; each needs at least "
                              f"{MIN_HOLDOUT_LIGHTS} ({fix})")
        return self.subset(train), self.subset(test)


def window_length(part: slice) -> int:
    """Pixels along one axis that a window's slice keeps (explicit start and stop; a step of
    1 or more, so a window may take every s-th pixel)."""
    return len(range(part.start, part.stop, part.step or 1))


def window_within(outer: slice, inner: slice) -> slice:
    """The slice of the whole axis that ``inner`` (counted in ``outer``'s pixels) picks out of
    the window ``outer``: a window of a window."""
    step = outer.step or 1
    return slice(outer.start + inner.start * step, outer.start + inner.stop * step,
                 step * (inner.step or 1))


class StoredImages:
    """An (n, h, w, C) float32 stack of images left in a zarr array (optionally a ``crop`` of
    it), read one image at a time on first use and then kept: a render reads only the lights
    it needs (a point light a few of the ``D`` of one tile, the SH fit's candidates). Indexed
    with one light, a slice or a sequence of lights; its images are read-only."""

    def __init__(self, array, crop: tuple[slice, slice] | None = None) -> None:
        self.array = array
        self.crop = crop or (slice(0, array.shape[1]), slice(0, array.shape[2]))
        rows, cols = self.crop
        self.shape = (array.shape[0], window_length(rows), window_length(cols), array.shape[3])
        self.ndim, self.dtype = 4, np.dtype(np.float32)
        self._read: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return np.asarray(self[:], dtype)

    def __getitem__(self, key) -> np.ndarray:
        if isinstance(key, (int, np.integer)):
            return self._image(int(key))
        if isinstance(key, slice):
            return np.asarray(self.array[(key,) + self.crop], np.float32)
        if isinstance(key, tuple):
            raise TypeError("StoredImages reads whole images: index with lights, not pixels")
        lights = np.asarray(key)
        if lights.dtype.kind not in "iu":
            raise TypeError(f"StoredImages: lights must be integers, got {lights.dtype}")
        stack = np.empty((lights.size,) + self.shape[1:], np.float32)
        for row, light in enumerate(lights.ravel()):
            stack[row] = self._image(int(light))
        return stack.reshape(lights.shape + self.shape[1:])

    def window(self, rows: slice, cols: slice) -> "StoredImages":
        """The stack of the pixels ``[rows, cols]`` of these images (slices with explicit
        bounds, relative to this stack, steps allowed), still read as needed; the images read
        so far are kept, cut to the window."""
        out = StoredImages(self.array, (window_within(self.crop[0], rows),
                                        window_within(self.crop[1], cols)))
        out._read = {light: image[rows, cols] for light, image in self._read.items()}
        return out

    def _image(self, light: int) -> np.ndarray:
        if not -self.shape[0] <= light < self.shape[0]:
            raise IndexError(f"light {light} out of range for {self.shape[0]} images")
        light %= self.shape[0]
        if light not in self._read:
            image = np.asarray(self.array[(light,) + self.crop], np.float32)
            image.setflags(write=False)
            self._read[light] = image
        return self._read[light]
