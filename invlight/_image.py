"""Reading and writing the images of an image set (docs/scene-format.md).

In memory an image is float32 linear RGB of shape (H, W, 3), row 0 at the top, or RGBA
(H, W, 4) when asked for alpha and the file has it (alpha is coverage in [0, 1], never
sRGB-decoded).  EXR files hold floats as they are; PNG and TIFF files hold 8- or 16-bit
integers for [0, 1]; JPEG files (read only) hold 8-bit ones.  A view's `encoding` says
whether the stored values are linear or sRGB-encoded.  A grayscale file is an error unless
the caller says the view is gray (`channels="gray"`): a gray image where colour was meant
would otherwise fit silently as three equal channels.

Libraries: OpenEXR for EXR, tifffile for TIFF, imagecodecs (libpng, libjpeg) for PNG at 8
and 16 bits and for JPEG.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import secrets
import sys
import tempfile
from pathlib import Path

import imagecodecs
import numpy as np
import OpenEXR
import tifffile

from ._errors import InvlightError

__all__ = [
    "CHANNELS",
    "IMAGE_EXTENSIONS",
    "JPEG_EXTENSIONS",
    "image_bits",
    "linear_to_srgb",
    "read_image",
    "srgb_to_linear",
    "write_image",
]

JPEG_EXTENSIONS = (".jpg", ".jpeg")
IMAGE_EXTENSIONS = (".exr", ".png", ".tif", ".tiff", *JPEG_EXTENSIONS)
WRITABLE_EXTENSIONS = (".exr", ".png", ".tif", ".tiff")
CHANNELS = ("rgb", "gray")  # what a view's image holds: colour, or one gray channel
_ENCODINGS = ("linear", "srgb")
_FORMAT_NAMES = {
    ".exr": "EXR",
    ".png": "PNG",
    ".tif": "TIFF",
    ".tiff": "TIFF",
    ".jpg": "JPEG",
    ".jpeg": "JPEG",
}
try:
    _LIBC = ctypes.CDLL(None)  # the process's C library, for fflush
except (OSError, TypeError):  # not on this platform
    _LIBC = None


class _Unusable(Exception):
    """The file was read but its content is not an image we accept; the message says why."""


# --- sRGB transfer functions (IEC 61966-2-1) ---------------------------------------------


def _float_array(x) -> np.ndarray:
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def srgb_to_linear(x):
    """Decode sRGB-encoded values to linear ones; keeps the float dtype (ints become float64)."""
    x = _float_array(x)
    # The power branch sees only inputs above the threshold, so negatives raise no warning.
    power = ((np.maximum(x, 0.04045) + 0.055) / 1.055) ** 2.4
    return np.where(x <= 0.04045, x / 12.92, power).astype(x.dtype, copy=False)[()]


def linear_to_srgb(x):
    """Encode linear values as sRGB; keeps the float dtype (ints become float64)."""
    x = _float_array(x)
    power = 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055
    return np.where(x <= 0.0031308, x * 12.92, power).astype(x.dtype, copy=False)[()]


# --- reading -------------------------------------------------------------------------------


def read_image(
    path,
    *,
    encoding: str = "linear",
    size: tuple[int, int] | None = None,
    channels: str = "rgb",
    alpha: bool = False,
):
    """Read an image file as float32 linear RGB of shape (H, W, 3).

    `encoding` is how the file's values are stored ("linear" or "srgb"); `size`, when given,
    is the (width, height) the caller expects.  `channels` is what the file must hold:
    "rgb" (colour; a gray file is an error) or "gray" (one channel, returned as three
    equal ones; a colour file is an error).  With `alpha=True` a file that has an alpha
    channel gives (H, W, 4), the fourth channel its alpha in [0, 1] as stored (linear
    whatever the encoding); without one, or with `alpha=False`, (H, W, 3).  Raises
    InvlightError naming the file.
    """
    path = Path(path)
    ext = _extension(path)
    _check_encoding(path, encoding)
    if channels not in CHANNELS:
        raise InvlightError(f"{path}: unknown channels {channels!r}, expected 'rgb' or 'gray'")
    if not path.is_file():
        raise InvlightError(f"{path}: {'is not a file' if path.exists() else 'no such file'}")
    try:
        if ext == ".exr":
            image = _read_exr(path, channels)
        else:
            image = _from_samples(_read_integer_samples(path, ext), channels)
    except _Unusable as e:
        raise InvlightError(f"{path}: {e}") from None
    except Exception as e:  # decoders fail in many ways (OSError, ValueError, KeyError, ...)
        fmt = _FORMAT_NAMES[ext]
        raise InvlightError(f"{path}: truncated, corrupt or unsupported {fmt} ({e})") from e
    height, width = image.shape[:2]
    if size is not None and (width, height) != tuple(size):
        raise InvlightError(f"{path}: is {width}x{height}, the scene says {size[0]}x{size[1]}")
    rgb = srgb_to_linear(image[..., :3]) if encoding == "srgb" else image[..., :3]
    if alpha and image.shape[2] == 4:
        return np.concatenate([rgb, image[..., 3:]], axis=2)
    return np.ascontiguousarray(rgb)


def image_bits(path) -> int | None:
    """Bits per integer sample of an image file (8 or 16), or None for EXR (floats).

    Reads only the header; raises InvlightError naming the file when it cannot.
    """
    path = Path(path)
    ext = _extension(path)
    if ext == ".exr":
        return None
    if ext in JPEG_EXTENSIONS:
        return 8
    try:
        if ext == ".png":
            with open(path, "rb") as f:
                head = f.read(25)
            if not head.startswith(_PNG_SIGNATURE) or len(head) < 25:
                raise ValueError("no PNG header")
            return 16 if head[24] == 16 else 8
        with _quiet_logger("tifffile"), tifffile.TiffFile(path) as tif:
            bits = tif.pages[0].bitspersample
        return 16 if bits == 16 else 8
    except Exception as e:
        raise InvlightError(f"{path}: cannot read the header ({e})") from e


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _read_exr(path: Path, want: str) -> np.ndarray:
    # separate_channels=True gives R, G and B as 2-D arrays for every file.  The default mode
    # presents them interleaved as one "RGB" array, but refuses files that mix half and float.
    with _library_output() as log:
        exr = OpenEXR.File(str(path), separate_channels=True)
    # A truncated file does not raise: it opens with no parts (and OpenEXR prints why).
    if not exr.parts:
        raise ValueError(_first_line(log, str(path)) or "no readable image part")
    header, channels = exr.header(), exr.channels()
    names = "RGB"
    if want == "gray":
        if "Y" not in channels:
            raise _Unusable(
                f"has channels {sorted(channels)}; the scene says gray, which needs a Y channel"
            )
        names = "YYY"
    elif not {"R", "G", "B"} <= channels.keys():
        hint = (
            '; a gray image needs "channels": "gray" in its view'
            if "Y" in channels
            else ""
        )
        raise _Unusable(f"has channels {sorted(channels)}, expected R, G and B{hint}")
    if "A" in channels:
        names += "A"
    # Pixels outside a smaller data window would be misplaced against the camera's pixel grid.
    data_window, display_window = header["dataWindow"], header["displayWindow"]
    if not all(np.array_equal(a, b) for a, b in zip(data_window, display_window)):
        raise _Unusable(
            f"data window {[w.tolist() for w in data_window]} differs from display window "
            f"{[w.tolist() for w in display_window]}; only full-frame images are supported"
        )
    planes = [channels[name].pixels for name in names]
    for name, plane in zip(names, planes):
        if plane.dtype.kind != "f":
            raise _Unusable(f"channel {name} holds {plane.dtype} values, expected half or float")
    image = np.stack(planes, axis=-1).astype(np.float32)
    bad = ~np.isfinite(image)
    if bad.any():
        row, col, _ = np.argwhere(bad)[0]
        raise _Unusable(
            f"has {int(bad.sum())} NaN or infinite values (the first at row {row}, column {col})"
        )
    return image


@contextlib.contextmanager
def _library_output():
    """Catch what C and C++ libraries write to the process's stdout and stderr meanwhile.

    OpenEXR reports a damaged file there (several lines, from its C core and C++ layer)
    besides failing; read_image raises one clear error instead, so the lines are kept in
    the yielded list of strings (filled on exit) rather than shown.  Other threads' output
    to file descriptors 1 and 2 is caught too while this runs.
    """
    lines: list[str] = []
    sys.stdout.flush()
    sys.stderr.flush()
    with tempfile.TemporaryFile() as log:
        saved = []
        try:
            for fd in (1, 2):
                saved.append((fd, os.dup(fd)))
                os.dup2(log.fileno(), fd)
        except OSError:  # no such descriptor (a daemon): nothing to catch there
            pass
        try:
            yield lines
        finally:
            if _LIBC is not None:
                _LIBC.fflush(None)  # C++ streams and C stdio buffer what they print
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)
            log.seek(0)
            lines += log.read().decode("utf-8", "replace").splitlines()


@contextlib.contextmanager
def _quiet_logger(name: str):
    """Keep a library's log records from reaching stderr meanwhile.

    tifffile logs each damaged tag it meets as a warning (which Python shows on stderr
    when logging is not configured) and reads on: the read then fails, and read_image
    raises one clear error, or gives pixels that are checked like any others.  Handlers
    attached to the logger itself still see the records.
    """
    logger = logging.getLogger(name)
    propagate, logger.propagate = logger.propagate, False
    handler = logging.NullHandler()  # a handler, so that logging's last resort stays quiet
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _first_line(lines: list[str], prefix: str) -> str:
    """The first non-empty line, without a leading "<prefix>: " (the file's name)."""
    for line in lines:
        line = line.strip().removeprefix(f"{prefix}: ")
        if line:
            return line
    return ""


def _read_integer_samples(path: Path, ext: str) -> np.ndarray:
    """The file's samples as stored: (H, W, S) uint8 or uint16, S = 1 to 4."""
    if ext == ".png":
        data = path.read_bytes()
        if not data.startswith(_PNG_SIGNATURE):
            raise ValueError("no PNG signature")
        # libpng expands palette images to RGB(A) and bit depths below 8 to 8.
        pixels = imagecodecs.png_decode(data)
    elif ext in JPEG_EXTENSIONS:
        pixels = imagecodecs.jpeg8_decode(path.read_bytes())
    else:
        with _quiet_logger("tifffile"), tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            pixels = page.asarray()
            if page.axes.startswith("S"):  # planar: one plane per sample
                pixels = np.moveaxis(pixels, 0, -1)
    if pixels.dtype not in (np.uint8, np.uint16):
        raise _Unusable(f"holds {pixels.dtype} samples, expected 8- or 16-bit integers")
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if pixels.ndim != 3 or pixels.shape[2] > 4:
        raise _Unusable(f"has shape {pixels.shape}, expected gray, gray+alpha, RGB or RGBA")
    return pixels


def _from_samples(pixels: np.ndarray, want: str) -> np.ndarray:
    """Float32 (H, W, 3) or, with alpha, (H, W, 4) in [0, 1] from integer samples."""
    samples = pixels.shape[2]
    gray = samples < 3
    if gray and want == "rgb":
        raise _Unusable(
            f"is a grayscale image ({'gray+alpha' if samples == 2 else 'one channel'}); "
            'colour (RGB) was expected: if the view is gray, say "channels": "gray" in it'
        )
    if not gray and want == "gray":
        raise _Unusable(f"has {samples} channels (colour); the scene says the view is gray")
    index = [0, 0, 0] if gray else [0, 1, 2]
    if samples in (2, 4):  # the last sample is alpha
        index.append(samples - 1)
    return pixels[..., index].astype(np.float32) / np.float32(np.iinfo(pixels.dtype).max)


# --- writing -------------------------------------------------------------------------------


def write_image(path, image, *, encoding: str = "linear", bits: int | None = None) -> None:
    """Write linear RGB `image` (H, W, 3) to `path`, creating parent folders.

    EXR stores float32 as is; PNG and TIFF clip to [0, 1] and store `bits` (8 or 16; default
    8 for PNG, 16 for TIFF) per sample.  With encoding="srgb" the values are sRGB-encoded
    first.  The file appears complete or not at all: a failed write leaves any old file.
    """
    path = Path(path)
    ext = _extension(path)
    if ext not in WRITABLE_EXTENSIONS:
        raise InvlightError(
            f"{path}: JPEG is read, not written (lossy); write one of "
            f"{', '.join(WRITABLE_EXTENSIONS)}"
        )
    _check_encoding(path, encoding)
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvlightError(f"{path}: image has shape {image.shape}, expected (H, W, 3)")
    if not np.isfinite(image).all():
        raise InvlightError(f"{path}: image has NaN or infinite values")
    image = image.astype(np.float32)
    if ext == ".exr":
        if bits not in (None, 32):
            raise InvlightError(f"{path}: EXR images are written as 32-bit float, not {bits}-bit")
        pixels = linear_to_srgb(image) if encoding == "srgb" else image
        write_atomically(path, lambda tmp: _write_exr(tmp, pixels))
        return
    bits = bits or (8 if ext == ".png" else 16)
    if bits not in (8, 16):
        raise InvlightError(f"{path}: bits must be 8 or 16, not {bits}")
    clipped = np.clip(image, 0.0, 1.0)
    if encoding == "srgb":
        clipped = linear_to_srgb(clipped)
    dtype = np.uint8 if bits == 8 else np.uint16
    pixels = np.rint(clipped * np.float32(np.iinfo(dtype).max)).astype(dtype)
    if ext == ".png":
        write_atomically(path, lambda tmp: tmp.write_bytes(imagecodecs.png_encode(pixels)))
    else:
        write_atomically(path, lambda tmp: tifffile.imwrite(tmp, pixels, photometric="rgb"))


def _write_exr(path: Path, pixels: np.ndarray) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    # The interleaved "RGB" array is stored as the standard separate R, G, B channels.
    OpenEXR.File(header, {"RGB": np.ascontiguousarray(pixels)}).write(str(path))


def write_atomically(path: Path, write) -> None:
    # Readers (and a fit running beside `invlight synth`) must never see half a file, so the
    # file is written under a temporary name in the same folder and renamed over the target.
    # The temporary name keeps the real extension last, for writers that go by it.
    tmp = path.with_name(f".{path.name}.tmp{secrets.token_hex(4)}{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # O_EXCL claims the name; mode 0o666 lets the umask set permissions, as open() would.
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        try:
            write(tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    except (OSError, RuntimeError) as e:  # OpenEXR reports I/O failures as RuntimeError
        raise InvlightError(f"{path}: cannot write ({e})") from e


# --- helpers -------------------------------------------------------------------------------


def _extension(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in IMAGE_EXTENSIONS:
        raise InvlightError(
            f"{path}: unsupported extension {ext or '(none)'!r}, "
            f"expected one of {', '.join(IMAGE_EXTENSIONS)}"
        )
    return ext


def _check_encoding(path: Path, encoding: str) -> None:
    if encoding not in _ENCODINGS:
        raise InvlightError(f"{path}: unknown encoding {encoding!r}, expected 'linear' or 'srgb'")
