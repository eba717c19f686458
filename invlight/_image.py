"""Reading and writing the images of an image set (DESIGN.md section 3).

In memory an image is float32 linear RGB of shape (H, W, 3), row 0 at the top.  EXR files
hold floats as they are; PNG and TIFF files hold 8- or 16-bit integers for [0, 1].  A view's
`encoding` says whether the stored values are linear or sRGB-encoded.

Libraries: OpenEXR for EXR, tifffile for TIFF, Pillow for 8-bit PNG (the last two are what
skimage.io calls, used directly because its plugin layer is deprecated), and a small codec
here for 16-bit PNG, which Pillow cannot write in colour and reads in colour as 8-bit.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import secrets
import struct
import sys
import tempfile
import zlib
from pathlib import Path

import numpy as np
import OpenEXR
import PIL.Image
import tifffile

from ._errors import InvlightError

__all__ = ["IMAGE_EXTENSIONS", "linear_to_srgb", "read_image", "srgb_to_linear", "write_image"]

IMAGE_EXTENSIONS = (".exr", ".png", ".tif", ".tiff")
_ENCODINGS = ("linear", "srgb")
_FORMAT_NAMES = {".exr": "EXR", ".png": "PNG", ".tif": "TIFF", ".tiff": "TIFF"}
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


def read_image(path, *, encoding: str = "linear", size: tuple[int, int] | None = None):
    """Read an image file as float32 linear RGB of shape (H, W, 3).

    `encoding` is how the file's values are stored ("linear" or "srgb"); `size`, when given,
    is the (width, height) the caller expects.  Raises InvlightError naming the file.
    """
    path = Path(path)
    ext = _extension(path)
    _check_encoding(path, encoding)
    if not path.is_file():
        raise InvlightError(f"{path}: {'is not a file' if path.exists() else 'no such file'}")
    try:
        image = _read_exr(path) if ext == ".exr" else _read_integer_image(path, ext)
    except _Unusable as e:
        raise InvlightError(f"{path}: {e}") from None
    except Exception as e:  # decoders fail in many ways (OSError, ValueError, KeyError, ...)
        fmt = _FORMAT_NAMES[ext]
        raise InvlightError(f"{path}: truncated, corrupt or unsupported {fmt} ({e})") from e
    height, width = image.shape[:2]
    if size is not None and (width, height) != tuple(size):
        raise InvlightError(f"{path}: is {width}x{height}, the scene says {size[0]}x{size[1]}")
    return srgb_to_linear(image) if encoding == "srgb" else image


def _read_exr(path: Path) -> np.ndarray:
    # separate_channels=True gives R, G and B as 2-D arrays for every file.  The default mode
    # presents them interleaved as one "RGB" array, but refuses files that mix half and float.
    with _library_output() as log:
        exr = OpenEXR.File(str(path), separate_channels=True)
    # A truncated file does not raise: it opens with no parts (and OpenEXR prints why).
    if not exr.parts:
        raise ValueError(_first_line(log, str(path)) or "no readable image part")
    header, channels = exr.header(), exr.channels()
    if not {"R", "G", "B"} <= channels.keys():
        raise _Unusable(f"has channels {sorted(channels)}, expected R, G and B (A is ignored)")
    # Pixels outside a smaller data window would be misplaced against the camera's pixel grid.
    data_window, display_window = header["dataWindow"], header["displayWindow"]
    if not all(np.array_equal(a, b) for a, b in zip(data_window, display_window)):
        raise _Unusable(
            f"data window {[w.tolist() for w in data_window]} differs from display window "
            f"{[w.tolist() for w in display_window]}; only full-frame images are supported"
        )
    planes = [channels[name].pixels for name in "RGB"]
    for name, plane in zip("RGB", planes):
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


def _read_integer_image(path: Path, ext: str) -> np.ndarray:
    if ext == ".png":
        data = path.read_bytes()
        if not data.startswith(_PNG_SIGNATURE):
            raise ValueError("no PNG signature")
        if data[24:25] == b"\x10":  # IHDR's bit depth: see _decode_png for why
            pixels = _decode_png(data)
        else:
            with PIL.Image.open(path) as png:
                # convert() expands gray and palette images, drops alpha, and reads 1-bit ones.
                pixels = np.asarray(png.convert("RGB"))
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
    rgb = pixels[..., [0, 0, 0]] if pixels.shape[2] < 3 else pixels[..., :3]
    return rgb.astype(np.float32) / np.float32(np.iinfo(pixels.dtype).max)


# --- writing -------------------------------------------------------------------------------


def write_image(path, image, *, encoding: str = "linear", bits: int | None = None) -> None:
    """Write linear RGB `image` (H, W, 3) to `path`, creating parent folders.

    EXR stores float32 as is; PNG and TIFF clip to [0, 1] and store `bits` (8 or 16; default
    8 for PNG, 16 for TIFF) per sample.  With encoding="srgb" the values are sRGB-encoded
    first.  The file appears complete or not at all: a failed write leaves any old file.
    """
    path = Path(path)
    ext = _extension(path)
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
        write_atomically(path, lambda tmp: tmp.write_bytes(_encode_png(pixels)))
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


# --- a minimal PNG codec for 16-bit images ---------------------------------------------------
# Pillow has no 16-bit RGB mode: it reads such files at 8 bits without a word and cannot
# write them.  This codec covers the non-interlaced gray, gray+alpha, RGB and RGBA images of
# the PNG specification at 8 or 16 bits; read_image sends it only the 16-bit ones.

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_SAMPLES = {0: 1, 4: 2, 2: 3, 6: 4}  # colour type -> samples per pixel


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _encode_png(pixels: np.ndarray) -> bytes:
    """PNG bytes for a uint8 or uint16 (H, W, 3) array."""
    height, width, _ = pixels.shape
    depth = 8 * pixels.dtype.itemsize
    rows = pixels.astype(pixels.dtype.newbyteorder(">")).reshape(height, -1).view(np.uint8)
    # Filter type 2 ("Up", each byte minus the one above) suits smooth renders and is one
    # vectorised subtraction; the first row's "above" is zero.
    up = np.diff(rows, axis=0, prepend=np.zeros((1, rows.shape[1]), np.uint8))
    filtered = np.concatenate([np.full((height, 1), 2, np.uint8), up], axis=1)
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 2, 0, 0, 0)
    return b"".join(
        [
            _PNG_SIGNATURE,
            _png_chunk(b"IHDR", ihdr),
            _png_chunk(b"IDAT", zlib.compress(filtered.tobytes(), 6)),
            _png_chunk(b"IEND", b""),
        ]
    )


def _png_chunks(data: bytes):
    pos = len(_PNG_SIGNATURE)
    while pos + 12 <= len(data):
        (length,) = struct.unpack_from(">I", data, pos)
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        crc = data[pos + 8 + length : pos + 12 + length]
        if len(crc) < 4 or zlib.crc32(kind + body) != int.from_bytes(crc, "big"):
            raise ValueError(f"{kind.decode('latin-1')} chunk cut short or damaged")
        if kind == b"IEND":
            return
        yield kind, body
        pos += 12 + length
    raise ValueError("file ends before its IEND chunk")


def _decode_png(data: bytes) -> np.ndarray:
    """The (H, W, samples) uint8 or uint16 array of a PNG file's bytes."""
    chunks = list(_png_chunks(data))
    if not chunks or chunks[0][0] != b"IHDR":
        raise ValueError("no IHDR chunk first")
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    if depth not in (8, 16) or colour not in _PNG_SAMPLES or interlace:
        raise _Unusable(
            f"is a {depth}-bit PNG of colour type {colour}{', interlaced' if interlace else ''}; "
            "16-bit PNGs must be non-interlaced gray, gray+alpha, RGB or RGBA"
        )
    samples = _PNG_SAMPLES[colour]
    bpp = samples * depth // 8  # bytes per pixel: the filters' "left" distance
    raw = zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"))
    if len(raw) != height * (1 + width * bpp):
        raise ValueError(f"pixel data holds {len(raw)} bytes, the header implies a different size")
    lines = np.frombuffer(raw, np.uint8).reshape(height, 1 + width * bpp)
    out = np.zeros((height + 1, width * bpp), np.uint8)  # row 0: the zeros above the image
    for y, (kind, line) in enumerate(zip(lines[:, 0], lines[:, 1:]), start=1):
        above = out[y - 1]
        if kind == 0:
            out[y] = line
        elif kind == 1:  # Sub: a running sum along each byte of the pixel, mod 256
            out[y] = np.cumsum(line.reshape(width, bpp), axis=0, dtype=np.uint8).ravel()
        elif kind == 2:
            out[y] = line + above
        elif kind in (3, 4):
            out[y] = _unfilter_sequential(kind, line, above, bpp)
        else:
            raise ValueError(f"row {y - 1} has unknown filter type {kind}")
    dtype = np.dtype(">u2") if depth == 16 else np.dtype(np.uint8)
    pixels = out[1:].view(dtype).reshape(height, width, samples)
    return pixels.astype(pixels.dtype.newbyteorder("="))


def _unfilter_sequential(kind: int, line: np.ndarray, above: np.ndarray, bpp: int) -> np.ndarray:
    # Average (3) and Paeth (4) predict each byte from the decoded byte to its left, which
    # rules out vectorising along the row; plain ints on a bytearray are the fastest way left.
    # The first pixel has no left neighbour (a = c = 0), so Paeth predicts b and Average b/2.
    cur, up = bytearray(line.tobytes()), above.tobytes()
    for i in range(bpp):
        cur[i] = (cur[i] + (up[i] >> 1 if kind == 3 else up[i])) & 0xFF
    if kind == 3:
        for i in range(bpp, len(cur)):
            cur[i] = (cur[i] + ((cur[i - bpp] + up[i]) >> 1)) & 0xFF
    else:
        for i in range(bpp, len(cur)):
            a, b, c = cur[i - bpp], up[i], up[i - bpp]
            pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
            cur[i] = (cur[i] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 0xFF
    return np.frombuffer(cur, np.uint8)
