"""Will a command fit in memory? An estimate made before any image is decoded.

A command's working set is, to a good approximation, a fixed multiple of the float32 size of the
field it loads (``n * H * W * C * 4`` bytes). The multiples below were measured as the peak
resident memory of one command minus that of the same command on a 16x16 crop (the interpreter,
numba and the libraries), divided by the field's size (``WORKING_SET_FACTORS``). A load whose
estimate exceeds the memory the system has available fails with a
:class:`~relume.errors.CaptureError` that suggests ``--scale`` or ``--crop``, instead of a
``MemoryError`` (or the kernel's OOM killer) after minutes of work.
"""

from __future__ import annotations

import os
from pathlib import Path

from relume.errors import CaptureError

GIB = 2.0 ** 30

# Peak memory of each command as a multiple of its field's float32 size, measured as
#   /usr/bin/time -f %M relume CMD gilded-icon --scale 0.5 ...  minus the same with --crop 0,0,16,16
# (72 lights of 201x198x3: 32.8 MiB of float32; --executor serial; peak RSS in MiB):
#   info                                  153.8 - 118.2 = 35.6  -> 1.09
#   relight --method linear               154.3 - 118.2 = 36.1  -> 1.10
#   relight --method rbf (hsh3 alike)     276.3 - 118.2 = 158.1 -> 4.8
#   evaluate --holdout 4 (six classic)    439.9 - 222.9 = 217.1 -> 6.6
#   segment                               433.9 - 301.5 = 132.4 -> 4.0
#   upsample --levels 1 --no-priors       432.5 - 267.9 = 164.6 -> 5.0
# upsample with its defaults (2 levels, priors) peaks at about 7x on gilded-icon, the factor
# used. Process workers each hold their task's inputs besides; the factors are for one process.
WORKING_SET_FACTORS = {
    "load": 1.1,
    "info": 1.1,
    "convert": 1.1,
    "relight": 4.8,
    "evaluate": 6.6,
    "segment": 4.0,
    "upsample": 7.0,
}

#: Images of a capture the whole-image stage of a tiled run holds at once (the image, its
#: luminance, the reference strip, the mask and the component labels; relume.tiling): a
#: capture decoded into a store must fit this many images in memory, not all of them.
TILED_IMAGES_AT_ONCE = 4


def available_bytes() -> int | None:
    """Memory the system can give without swapping (``MemAvailable`` of ``/proc/meminfo``, else
    the free physical pages); None where neither is known."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def field_bytes(count: int, height: int, width: int, channels: int) -> int:
    """The float32 size of a field of ``count`` images of ``height x width x channels``."""
    return int(count) * int(height) * int(width) * int(channels) * 4


def check_fits(count: int, height: int, width: int, channels: int, factor: float,
               source: str | Path | None) -> None:
    """Refuse a field whose working set (``factor`` times its float32 size) exceeds the
    available memory, naming the capture ``source``, the sizes and the fix."""
    size = field_bytes(count, height, width, channels)
    need = size * factor
    available = available_bytes()
    if available is None or need <= available:
        return
    raise CaptureError(
        f"needs about {need / GIB:.1f} GiB of memory ({count} images of {width}x{height}x"
        f"{channels} float32 = {size / GIB:.2f} GiB, x{factor:g} working set) but "
        f"{available / GIB:.1f} GiB are available", source,
        fix="load a part with --crop X,Y,W,H or a smaller --scale (e.g. --scale 0.5), or use "
            "fewer lights")
