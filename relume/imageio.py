"""Image files in and out: decoding to linear float32, encoding on save.

Internally every pixel is linear float32 (METHOD.md, "Data model"). 8- and 16-bit files are
sRGB-encoded unless told otherwise (``encoding="linear"`` or ``"gamma:2.2"``); OpenEXR,
Radiance HDR and floating-point TIFF are linear.

Readers: simplejpeg (libjpeg-turbo in strict mode) for JPEG, because OpenCV hides libjpeg's
warnings about corrupt scan data and returns garbage pixels; OpenCV for PNG (8 and 16 bit: PIL
would reduce 16-bit PNG to 8 bit), CMYK JPEG and Radiance ``.hdr``; tifffile for TIFF (8/16-bit and float); the ``OpenEXR`` package for EXR (every standard
compression, DWAB included). Pillow only reads the EXIF orientation tag and the embedded colour
profile, so that orientation is applied the same way for every image and non-sRGB profiles are
reported instead of being silently misread.
"""

from __future__ import annotations

import io
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from relume.color import linear_to_srgb, srgb_to_linear
from relume.errors import CaptureError
from relume.outputs import (output_error, remove_if_empty, sync_file, sync_folder, work_folder,
                            writing)

READABLE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".hdr")
LINEAR_EXTENSIONS = (".exr", ".hdr")
ENCODING_HELP = "use --encoding srgb|linear|gamma:G (e.g. gamma:2.2)"

# EXIF orientation tag values -> (rotate 90 deg counter-clockwise k times, then flip left-right)
_EXIF_ORIENTATIONS = {
    1: (0, False), 2: (0, True), 3: (2, False), 4: (2, True),
    5: (3, True), 6: (3, False), 7: (1, True), 8: (1, False),
}


# ---------------------------------------------------------------------------------------------
# Transfer functions
# ---------------------------------------------------------------------------------------------

def parse_encoding(encoding: str) -> tuple[str, float]:
    """Split an encoding name into (kind, gamma): ``srgb``, ``linear`` or ``gamma:G``."""
    text = encoding.strip().lower()
    if text in ("srgb", "linear"):
        return text, 1.0
    if text.startswith("gamma:"):
        try:
            gamma = float(text.split(":", 1)[1])
        except ValueError:
            gamma = -1.0
        if gamma > 0:
            return "gamma", gamma
    raise CaptureError(f"unknown encoding {encoding!r}", fix=ENCODING_HELP)


def decode(values: np.ndarray, encoding: str) -> np.ndarray:
    """Decode values in [0, 1] from ``encoding`` to linear float32."""
    kind, gamma = parse_encoding(encoding)
    if kind == "srgb":
        out = srgb_to_linear(values)
    elif kind == "gamma":
        out = np.clip(np.asarray(values, dtype=np.float64), 0, None) ** gamma
    else:
        out = np.asarray(values, dtype=np.float64)
    return out.astype(np.float32)


def decode_codes(codes: np.ndarray, bit_depth: str, encoding: str) -> np.ndarray:
    """Decode the integer codes of an 8- or 16-bit image (``bit_depth`` ``"8"`` or ``"16"``)
    from ``encoding`` to linear float32: :func:`decode` of ``codes / (2**bits - 1)``, the same
    values, through a table of every code. Decoding the whole image in float64 held about ten
    times the image's float32 size (3 GB for a 24 MP photograph) and took 3.6 s; the table
    holds none of that."""
    levels = 256 if bit_depth == "8" else 65536
    table = decode(np.arange(levels, dtype=np.float64) / (levels - 1), encoding)
    return table[codes]


def encode(values: np.ndarray, encoding: str) -> np.ndarray:
    """Encode linear values to ``encoding`` in [0, 1] (float64)."""
    kind, gamma = parse_encoding(encoding)
    if kind == "srgb":
        return linear_to_srgb(values)
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    return v ** (1.0 / gamma) if kind == "gamma" else v


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

@dataclass
class ImageInfo:
    """What reading one file found out, besides its pixels."""

    bit_depth: str            # "8", "16", "float"
    encoding: str             # the encoding the pixels were decoded from
    orientation: int = 1      # EXIF orientation tag that was applied (1 = none)
    notes: list[str] = field(default_factory=list)


def read_image(path: str | Path, encoding: str | None = None,
               allow_corrupt: bool = False) -> tuple[np.ndarray, ImageInfo]:
    """Read one image file as linear float32 ``(H, W, C)``.

    Parameters
    ----------
    path : path of a JPEG, PNG, TIFF, OpenEXR or Radiance HDR file.
    encoding : encoding of 8/16-bit files (``srgb`` when None). Ignored for float files,
        which are linear by definition.
    allow_corrupt : decode a JPEG whose decoder reports corrupt data anyway, with a warning
        (``--allow-corrupt``); by default it is an error.

    Raises
    ------
    CaptureError naming the file when it is missing, cannot be decoded, or (JPEG) its decoder
    reports corrupt data.
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError("image file not found", path,
                           fix="check the file name in the light file and the folder contents")
    suffix = path.suffix.lower()
    try:
        if suffix == ".exr":
            raw, depth = _read_exr(path), "float"
        elif suffix in (".tif", ".tiff"):
            raw, depth = _read_tiff(path)
        elif suffix in (".jpg", ".jpeg"):
            raw, depth = _read_jpeg(path, allow_corrupt)
        else:
            raw, depth = _read_with_opencv(path)
    except CaptureError:
        raise
    except Exception as exc:  # codecs raise many kinds of errors
        raise CaptureError(f"cannot decode image ({exc.__class__.__name__}: {exc})", path,
                           fix="re-export the file, or remove it and its line from the light file")
    if raw.ndim == 2:
        raw = raw[..., None]
    info = ImageInfo(bit_depth=depth, encoding="linear")
    if raw.shape[2] == 4:
        raw = raw[..., :3]
        info.notes.append("alpha channel ignored")
    elif raw.shape[2] == 2:
        raw = raw[..., :1]
        info.notes.append("alpha channel ignored")
    if depth == "16" and raw.size and int(raw.max()) <= 255:
        note = ("16-bit image holds only values 0..255 (an 8-bit image stored as 16 bits?); "
                "decoded as 16-bit, so it is nearly black")
        info.notes.append(note)
        warnings.warn(f"{path}: {note}", stacklevel=3)
    if depth == "float":
        pixels = raw.astype(np.float32)
    else:
        info.encoding = encoding or "srgb"
        pixels = decode_codes(raw, depth, info.encoding)
    if suffix in (".jpg", ".jpeg", ".png", ".tif", ".tiff"):
        pixels = _apply_exif_orientation(path, pixels, info)
        _check_colour_profile(path, info)
    return np.ascontiguousarray(pixels), info


def _read_with_opencv(path: Path) -> tuple[np.ndarray, str]:
    flags = cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION
    data = np.fromfile(str(path), dtype=np.uint8)  # np.fromfile copes with non-ASCII paths
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise CaptureError("cannot decode image (not a valid image file, or truncated)", path,
                           fix="re-export the file, or remove it and its line from the light file")
    if image.ndim == 3:
        image = image[..., ::-1] if image.shape[2] == 3 else image[..., [2, 1, 0, 3]]
    return np.ascontiguousarray(image), _depth_of(image, path)


def image_shape(path: str | Path) -> tuple[int, int, int] | None:
    """``(height, width, channels)`` of an image file from its header alone, without decoding
    its pixels (for the memory estimate); None where the header cannot be read. EXR files are
    counted as 3 channels."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".exr":
            import OpenEXR

            with OpenEXR.File(str(path), header_only=True) as exr:
                low, high = exr.header()["dataWindow"]
            return int(high[1] - low[1] + 1), int(high[0] - low[0] + 1), 3
        from PIL import Image

        with Image.open(path) as image:
            bands = len(image.getbands())
            return image.height, image.width, {2: 1, 4: 3}.get(bands, bands)
    except Exception:  # an unreadable header is reported when the pixels are read
        return None


def _read_jpeg(path: Path, allow_corrupt: bool) -> tuple[np.ndarray, str]:
    """Decode a JPEG with libjpeg-turbo in strict mode: libjpeg's warnings ("Corrupt JPEG data:
    premature end of data segment", "N extraneous bytes before marker", "Premature end of JPEG
    file") are errors naming the file, or with ``allow_corrupt`` warnings. Its pixels equal
    OpenCV's (all 72 of gilded-icon compared). CMYK JPEGs are checked the same way, then
    decoded by OpenCV, which converts them to RGB."""
    import simplejpeg

    data = path.read_bytes()
    try:
        _, _, colorspace, _ = simplejpeg.decode_jpeg_header(data, strict=False)
    except ValueError:
        return _read_with_opencv(path)  # not a JPEG inside: OpenCV names what it is, or fails
    target = {"Gray": "GRAY", "CMYK": "CMYK", "YCCK": "CMYK"}.get(colorspace, "RGB")
    try:
        image = simplejpeg.decode_jpeg(data, colorspace=target, strict=True)
    except ValueError as exc:
        image = _decode_corrupt_jpeg(data, target, path, str(exc), allow_corrupt)
    if target == "CMYK":
        return _read_with_opencv(path)
    return np.ascontiguousarray(image), "8"


def _decode_corrupt_jpeg(data: bytes, target: str, path: Path, problem: str,
                         allow_corrupt: bool) -> np.ndarray:
    import simplejpeg

    try:
        image = simplejpeg.decode_jpeg(data, colorspace=target, strict=False)
    except ValueError:  # some warnings stay errors without strict: OpenCV decodes through them
        image = _read_with_opencv(path)[0]
    if not allow_corrupt:
        raise CaptureError(f"the JPEG decoder reports corrupt data ({problem}): its pixels "
                           "would be partly garbage", path,
                           fix="copy the file again from the camera, or pass --allow-corrupt "
                               "to use it anyway")
    warnings.warn(f"{path}: the JPEG decoder reports corrupt data ({problem}); used anyway "
                  "(--allow-corrupt)", stacklevel=4)
    return image


def _read_tiff(path: Path) -> tuple[np.ndarray, str]:
    import tifffile

    image = tifffile.imread(str(path))
    if image.ndim == 3 and image.shape[0] in (1, 3, 4) and image.shape[2] not in (1, 3, 4):
        image = np.moveaxis(image, 0, -1)  # planar configuration
    return image, _depth_of(image, path)


def _depth_of(image: np.ndarray, path: Path) -> str:
    if image.dtype == np.uint8:
        return "8"
    if image.dtype == np.uint16:
        return "16"
    if image.dtype.kind == "f":
        return "float"
    raise CaptureError(f"unsupported pixel type {image.dtype}", path,
                       fix="save the images as 8- or 16-bit integers or 32-bit float")


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as exr:
        channels = {name: ch.pixels for name, ch in exr.channels().items()}
    order = [c for c in ("R", "G", "B") if c in channels]
    if len(order) == 3:
        planes = [channels[c] for c in order]
    elif "Y" in channels:
        planes = [channels["Y"]]
    elif len(channels) == 1:
        planes = list(channels.values())
    else:
        raise CaptureError(f"EXR channels {sorted(channels)} are not R,G,B or Y", path,
                           fix="write the image with R, G, B (or a single Y) channel")
    return np.stack([np.asarray(p, dtype=np.float32) for p in planes], axis=-1)


def _open_with_pillow(path: Path):
    from PIL import Image

    try:
        return Image.open(path)
    except Exception:  # Pillow cannot parse every TIFF; metadata is then unknown
        return None


def _apply_exif_orientation(path: Path, pixels: np.ndarray, info: ImageInfo) -> np.ndarray:
    pil = _open_with_pillow(path)
    if pil is None:
        return pixels
    with pil:
        orientation = int(pil.getexif().get(0x0112, 1) or 1)
    if orientation not in _EXIF_ORIENTATIONS or orientation == 1:
        return pixels
    turns, flip = _EXIF_ORIENTATIONS[orientation]
    info.orientation = orientation
    info.notes.append(f"EXIF orientation {orientation} applied")
    out = np.rot90(pixels, k=turns, axes=(0, 1))
    return out[:, ::-1] if flip else out


def _check_colour_profile(path: Path, info: ImageInfo) -> None:
    pil = _open_with_pillow(path)
    if pil is None:
        return
    with pil:
        icc = pil.info.get("icc_profile")
    if not icc:
        return
    description = _profile_description(icc)
    if "srgb" in description.lower().replace(" ", "").replace("-", ""):
        return
    note = (f"embedded colour profile {description!r} is not sRGB; pixels were decoded as "
            f"{info.encoding} and the profile's primaries were ignored")
    info.notes.append(note)
    warnings.warn(f"{path}: {note}", stacklevel=3)


def _profile_description(icc: bytes) -> str:
    try:
        from PIL import ImageCms

        return ImageCms.getProfileDescription(ImageCms.ImageCmsProfile(io.BytesIO(icc))).strip()
    except Exception:
        return "unreadable profile"


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------

WRITE_FORMATS = {"exr": ".exr", "png16": ".png", "png": ".png", "jpg": ".jpg", "tiff": ".tif"}


def write_image(path: str | Path, image: np.ndarray, encoding: str = "srgb",
                exr_half: bool = False, jpeg_quality: int = 95,
                temp_dir: str | Path | None = None) -> None:
    """Write a linear image atomically (:class:`atomic_path`, its temporary file in
    ``temp_dir`` when given); the format follows the file extension.

    ``.exr`` (linear; float32 uncompressed, half ZIP compressed) and ``.tif`` (linear
    float32) keep the values exactly; ``.png`` (16-bit) and ``.jpg`` (8-bit) are encoded with
    ``encoding`` and clipped to [0, 1].
    """
    path = Path(path)
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[..., None]
    suffix = path.suffix.lower()
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, temp_dir) as tmp:
        if suffix == ".exr":
            _write_exr(tmp, image, half=exr_half)
        elif suffix in (".tif", ".tiff"):
            import tifffile

            if image.shape[2] == 3:
                tifffile.imwrite(str(tmp), image, photometric="rgb")
            else:
                tifffile.imwrite(str(tmp), image[..., 0] if image.shape[2] == 1 else image,
                                 photometric="minisblack")
        elif suffix in (".png", ".jpg", ".jpeg"):
            _write_with_opencv(tmp, image, encoding, suffix, jpeg_quality)
        else:
            raise CaptureError(f"cannot write {suffix!r} files", path,
                               fix="use .exr, .png, .jpg or .tif")


#: zlib level of the 16-bit PNGs written. The low bits of 16-bit codes are noise to zlib: a
#: 24 MP frame from a model took 7.9 s to write at level 6 (27.8 MB) and 4.9 s at level 1
#: (31.2 MB), the sRGB encoding about 2 s of either, against 1.0 s for its EXR; the zlib
#: step alone of a 6 MP frame, 1.85 s against 0.79 s.
PNG_COMPRESSION = 1


def _write_with_opencv(tmp: Path, image: np.ndarray, encoding: str, suffix: str,
                       jpeg_quality: int) -> None:
    encoded = encode(image, encoding)
    if suffix == ".png":
        codes = np.round(encoded * 65535.0).astype(np.uint16)
        params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    else:
        codes = np.round(encoded * 255.0).astype(np.uint8)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    if codes.shape[2] == 3:
        codes = codes[..., ::-1]
    ok, buffer = cv2.imencode(suffix, np.ascontiguousarray(codes), params)
    if not ok:
        raise CaptureError("image encoder failed", tmp)
    buffer.tofile(str(tmp))


def _write_exr(tmp: Path, image: np.ndarray, half: bool) -> None:
    import OpenEXR

    dtype = np.float16 if half else np.float32
    names = ("R", "G", "B") if image.shape[2] == 3 else ("Y",) if image.shape[2] == 1 else \
        tuple(f"C{i}" for i in range(image.shape[2]))
    channels = {name: np.ascontiguousarray(image[..., i].astype(dtype))
                for i, name in enumerate(names)}
    # The low mantissa bits of float32 pixels are noise to zlib: ZIP saved 5 % of the size of
    # a synthesised image at 9x the write time (1.09 vs 1.15 MB, 20.7 vs 2.3 ms, 453x211).
    # Half floats do compress, so they keep ZIP.
    compression = OpenEXR.ZIP_COMPRESSION if half else OpenEXR.NO_COMPRESSION
    header = {"compression": compression, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as exr:
        exr.write(str(tmp))


class atomic_path:
    """Context manager: yields a temporary path in ``temp_dir`` (default the work folder of
    ``path``, :func:`relume.outputs.work_folder`, removed again when empty); on success the
    file is synced to disk and renamed into place, on failure it is removed, so a reader never
    sees a half-written file. The operating system's refusals to write (no permission, disk
    full, ...) are reported as an :class:`~relume.errors.OutputError` naming ``path``.

    A ``temp_dir`` must be on the file system of ``path``; it is left in place (tasks writing in
    parallel share it), so its owner clears it (``relume upsample`` uses its work folder's
    ``tmp/``)."""

    def __init__(self, path: str | Path, temp_dir: str | Path | None = None) -> None:
        self.path = Path(path)
        self.own_temp_dir = temp_dir is None
        self.temp_dir = work_folder(self.path) if temp_dir is None else Path(temp_dir)

    def __enter__(self) -> Path:
        with writing(self.path):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.temp_dir.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=self.path.suffix,
                                        dir=self.temp_dir)
        os.close(fd)
        self.tmp = Path(name)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                with writing(self.path):
                    os.chmod(self.tmp, 0o644)
                    sync_file(self.tmp)
                    os.replace(self.tmp, self.path)
                    sync_folder(self.path.parent)
        finally:
            self.tmp.unlink(missing_ok=True)
            if self.own_temp_dir:
                remove_if_empty(self.temp_dir)
        if isinstance(exc, OSError) and (error := output_error(exc, self.path)) is not None:
            raise error from exc


def read_envmap(path: str | Path) -> np.ndarray:
    """Read a lat-long HDR environment map as linear float32 ``(H, W, 3)``.

    Negative pixels (some compressed probes have them) are clamped to zero with a warning
    (METHOD.md, "Output and relighting").
    """
    image, _ = read_image(path, encoding="linear")
    if not np.all(np.isfinite(image)):
        raise CaptureError("environment map has NaN or Inf pixels", path,
                           fix="repair the map in an HDR editor")
    negative = int(np.count_nonzero(image < 0))
    if negative:
        warnings.warn(f"{path}: {negative} negative pixel values clamped to zero", stacklevel=2)
        image = np.maximum(image, 0)
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    return image
