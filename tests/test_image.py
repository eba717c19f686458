"""Image files of an image set: formats, bit depths, sRGB, and the errors a user sees."""

import io
import struct
import zlib

import numpy as np
import OpenEXR
import PIL.Image
import pytest
import tifffile

from invlight import _image
from invlight._errors import InvlightError
from invlight._image import (
    linear_to_srgb,
    read_image,
    srgb_to_linear,
    write_image,
)


def _ramp(height=6, width=9, hi=1.0):
    """A float32 (H, W, 3) image whose every pixel and channel differs, spanning [0, hi]."""
    values = np.linspace(0.0, hi, height * width * 3, dtype=np.float32)
    return values.reshape(height, width, 3)


def _exr(path, channels):
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, channels).write(str(path))


# --- EXR -----------------------------------------------------------------------------------


def test_exr_round_trip_is_exact_and_keeps_values_outside_0_1(tmp_path):
    image = _ramp(hi=40.0)
    image[0, 0] = [0.0, -0.25, 1e-30]  # zero, negative and tiny values are kept as they are
    path = tmp_path / "lit.exr"
    write_image(path, image)
    back = read_image(path)
    assert back.dtype == np.float32 and back.shape == image.shape
    np.testing.assert_array_equal(back, image)
    # Other tools see the standard layout: separate float R, G, B channels.
    channels = OpenEXR.File(str(path), separate_channels=True).channels()
    assert sorted(channels) == ["B", "G", "R"]
    assert all(c.pixels.dtype == np.float32 for c in channels.values())


@pytest.mark.parametrize(
    "dtypes",
    [
        {"R": np.float16, "G": np.float16, "B": np.float16},
        # OpenEXR.File's default mode refuses to interleave channels of mixed types.
        {"R": np.float16, "G": np.float32, "B": np.float16, "A": np.float32},
    ],
    ids=["half", "mixed-with-alpha"],
)
def test_exr_with_separate_channels_written_by_openexr(tmp_path, dtypes):
    planes = dict(zip("RGB", np.moveaxis(_ramp(hi=3.0), -1, 0)))
    planes["A"] = np.full((6, 9), 0.5)
    channels = {name: planes[name].astype(dt) for name, dt in dtypes.items()}
    expected = np.stack([channels[c].astype(np.float32) for c in "RGB"], axis=-1)
    path = tmp_path / "render.exr"
    _exr(path, channels)  # note: OpenEXR.File replaces the dict's arrays with Channel objects
    np.testing.assert_array_equal(read_image(path), expected)


def test_exr_with_interleaved_rgba_drops_alpha(tmp_path):
    image = _ramp()
    rgba = np.concatenate([image, np.ones(image.shape[:2] + (1,), np.float32)], axis=-1)
    path = tmp_path / "rgba.exr"
    _exr(path, {"RGBA": rgba})
    np.testing.assert_array_equal(read_image(path), image)


# --- PNG and TIFF --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "bits"), [("a.png", 8), ("a.png", 16), ("a.tif", 16), ("a.tiff", 8)]
)
def test_integer_round_trip_within_half_a_step(tmp_path, name, bits):
    image = _ramp(hi=1.0)
    image[0, 0] = [-0.5, 1.5, 1.0]  # out-of-range values are clipped
    path = tmp_path / name
    write_image(path, image, bits=bits)
    back = read_image(path)
    assert back.dtype == np.float32 and back.shape == image.shape
    step = 1.0 / (2**bits - 1)
    assert np.abs(back - np.clip(image, 0, 1)).max() <= step / 2 + 1e-7


def test_default_bits_are_8_for_png_and_16_for_tiff(tmp_path):
    write_image(tmp_path / "a.png", _ramp())
    write_image(tmp_path / "a.tif", _ramp())
    with PIL.Image.open(tmp_path / "a.png") as png:
        assert png.mode == "RGB"
    assert tifffile.imread(tmp_path / "a.tif").dtype == np.uint16


def test_16_bit_png_opens_in_other_tools(tmp_path):
    image = _ramp(hi=1.0)
    path = tmp_path / "deep.png"
    write_image(path, image, bits=16)
    codes = np.rint(image * 65535).astype(np.uint16)
    # Pillow has no 16-bit RGB mode and keeps the high byte of each sample.
    with PIL.Image.open(path) as png:
        assert png.size == (9, 6)
        np.testing.assert_array_equal(np.asarray(png.convert("RGB")), codes >> 8)


def _png16(samples, filters):
    """An independent 16-bit PNG encoder that applies the given filter type row by row."""
    height, width, channels = samples.shape
    colour = {1: 0, 2: 4, 3: 2, 4: 6}[channels]
    rows = samples.astype(">u2").reshape(height, -1).view(np.uint8).astype(np.int32)
    bpp = 2 * channels
    out = b""
    for y in range(height):
        x = rows[y]
        up = rows[y - 1] if y else np.zeros_like(x)
        left = np.concatenate([np.zeros(bpp, np.int32), x[:-bpp]])
        up_left = np.concatenate([np.zeros(bpp, np.int32), up[:-bpp]])
        p = left + up - up_left
        pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - up_left)
        paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, up_left))
        pred = [0 * x, left, up, (left + up) // 2, paeth][filters[y]]
        out += bytes([filters[y]]) + ((x - pred) % 256).astype(np.uint8).tobytes()

    def chunk(kind, body):
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 16, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(out))
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize("channels", [1, 2, 3, 4], ids=["gray", "gray-alpha", "rgb", "rgba"])
def test_16_bit_png_from_other_encoders_with_every_filter_type(tmp_path, channels):
    rng = np.random.default_rng(channels)
    samples = rng.integers(0, 65536, size=(10, 7, channels)).astype(np.uint16)
    path = tmp_path / "other.png"
    path.write_bytes(_png16(samples, filters=[0, 1, 2, 3, 4, 4, 3, 2, 1, 0]))
    gray = channels < 3
    expected = samples[..., [0, 0, 0]] if gray else samples[..., :3]
    back = read_image(path, channels="gray" if gray else "rgb")
    np.testing.assert_array_equal(back, expected / np.float32(65535))
    if channels in (2, 4):
        with_alpha = read_image(path, channels="gray" if gray else "rgb", alpha=True)
        np.testing.assert_array_equal(with_alpha[..., 3], samples[..., -1] / np.float32(65535))


@pytest.mark.parametrize("mode", ["L", "I;16"])
def test_gray_png_is_an_error_unless_the_view_says_gray(tmp_path, mode):
    maximum = 255 if mode == "L" else 65535
    gray = np.arange(20, dtype=np.uint16).reshape(4, 5) * (maximum // 19)
    path = tmp_path / "gray.png"
    PIL.Image.fromarray(gray.astype(np.uint8 if mode == "L" else np.uint16)).save(path)
    with pytest.raises(InvlightError, match=r"gray.png: is a grayscale image.*\"channels\""):
        read_image(path)
    back = read_image(path, channels="gray")
    assert back.shape == (4, 5, 3)
    for c in range(3):
        np.testing.assert_allclose(back[..., c], gray / maximum, atol=1e-7)


def test_colour_file_for_a_gray_view_is_an_error(tmp_path):
    write_image(tmp_path / "c.png", _ramp())
    with pytest.raises(InvlightError, match="c.png: has 3 channels.*gray"):
        read_image(tmp_path / "c.png", channels="gray")


def test_gray_exr_needs_channels_gray(tmp_path):
    path = tmp_path / "luma.exr"
    luma = np.ascontiguousarray(_ramp()[..., 0])
    _exr(path, {"Y": luma})
    with pytest.raises(InvlightError, match="luma.exr: has channels \\['Y'\\].*gray"):
        read_image(path)
    np.testing.assert_array_equal(read_image(path, channels="gray")[..., 2], luma)


def test_rgba_png_gives_alpha_when_asked(tmp_path):
    rgba = np.zeros((3, 4, 4), np.uint8)
    rgba[..., 0], rgba[..., 3] = 255, 7
    rgba[0, 0, 3] = 0
    path = tmp_path / "rgba.png"
    PIL.Image.fromarray(rgba).save(path)
    assert read_image(path).shape == (3, 4, 3)
    np.testing.assert_array_equal(read_image(path)[..., 0], 1.0)
    np.testing.assert_array_equal(read_image(path)[..., 1:], 0.0)
    back = read_image(path, alpha=True, encoding="srgb")
    assert back.shape == (3, 4, 4)
    np.testing.assert_allclose(back[1:, :, 3], 7 / 255)  # alpha is never sRGB-decoded
    assert back[0, 0, 3] == 0.0
    # A file without alpha stays RGB.
    write_image(tmp_path / "rgb.png", _ramp())
    assert read_image(tmp_path / "rgb.png", alpha=True).shape == (6, 9, 3)


def test_exr_alpha_is_read_when_asked(tmp_path):
    path = tmp_path / "a.exr"
    alpha = np.linspace(0, 1, 54, dtype=np.float32).reshape(6, 9)
    image = _ramp()
    planes = {c: np.ascontiguousarray(image[..., k]) for k, c in enumerate("RGB")}
    _exr(path, {**planes, "A": alpha})
    back = read_image(path, alpha=True)
    np.testing.assert_array_equal(back[..., :3], image)
    np.testing.assert_array_equal(back[..., 3], alpha)


def test_rgba_tiff_gives_alpha(tmp_path):
    rgba = (np.arange(6 * 9 * 4).reshape(6, 9, 4) * 300).astype(np.uint16)
    tifffile.imwrite(tmp_path / "a.tif", rgba, photometric="rgb", extrasamples=["unassalpha"])
    back = read_image(tmp_path / "a.tif", alpha=True)
    np.testing.assert_array_equal(back[..., 3], rgba[..., 3] / np.float32(65535))


@pytest.mark.parametrize("mode", ["RGB", "L"])
def test_jpeg_is_read_as_8_bit(tmp_path, mode):
    rng = np.random.default_rng(0)
    # A smooth image: JPEG's loss stays within a few codes.
    codes = np.clip(np.linspace(20, 230, 32)[None, :, None] + 0 * rng.random((32, 32, 3)), 0, 255)
    codes = codes.astype(np.uint8)
    path = tmp_path / "photo.jpg"
    image = PIL.Image.fromarray(codes if mode == "RGB" else codes[..., 0])
    image.save(path, quality=95)
    if mode == "L":
        with pytest.raises(InvlightError, match="photo.jpg: is a grayscale image"):
            read_image(path)
    back = read_image(path, channels="gray" if mode == "L" else "rgb")
    assert back.shape == (32, 32, 3) and back.dtype == np.float32
    np.testing.assert_allclose(back, codes / 255.0, atol=4 / 255)
    assert _image.image_bits(path) == 8


def test_jpeg_is_not_written(tmp_path):
    with pytest.raises(InvlightError, match="a.jpg: JPEG is read, not written"):
        write_image(tmp_path / "a.jpg", _ramp())


@pytest.mark.parametrize(
    "name, bits", [("a.png", 8), ("b.png", 16), ("c.tiff", 8), ("d.tif", 16), ("e.exr", None)]
)
def test_round_trip_and_bit_depth(tmp_path, name, bits):
    image = _ramp(hi=1.0)
    write_image(tmp_path / name, image, bits=bits)
    back = read_image(tmp_path / name)
    step = 1.0 / (2**bits - 1) if bits else 0.0
    np.testing.assert_allclose(back, image, atol=step / 2 + 1e-7, rtol=0)
    assert _image.image_bits(tmp_path / name) == bits


def test_planar_tiff_is_read_as_rows_columns_channels(tmp_path):
    image = np.arange(3 * 4 * 5, dtype=np.uint16).reshape(4, 5, 3) * 1000
    path = tmp_path / "planar.tif"
    tifffile.imwrite(path, np.moveaxis(image, -1, 0), planarconfig="separate", photometric="rgb")
    np.testing.assert_array_equal(read_image(path), image / np.float32(65535))


def test_row_0_is_the_top_row(tmp_path):
    image = np.zeros((4, 3, 3), np.float32)
    image[0] = 1.0
    for name in ("top.exr", "top.png", "top.tif"):
        write_image(tmp_path / name, image)
        np.testing.assert_array_equal(read_image(tmp_path / name), image)
    with PIL.Image.open(tmp_path / "top.png") as png:
        assert png.getpixel((0, 0)) == (255, 255, 255) and png.getpixel((0, 3)) == (0, 0, 0)


# --- sRGB ----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_srgb_round_trip(dtype):
    x = np.linspace(0.0, 1.0, 10001, dtype=dtype)
    for f, g in ((srgb_to_linear, linear_to_srgb), (linear_to_srgb, srgb_to_linear)):
        y = f(g(x))
        assert y.dtype == dtype
        assert np.abs(y - x).max() <= 1e-6


def test_srgb_known_values():
    assert linear_to_srgb(0.5) == pytest.approx(0.735357, abs=1e-6)
    assert srgb_to_linear(0.5) == pytest.approx(0.214041, abs=1e-6)
    assert linear_to_srgb(0.0) == 0.0 and linear_to_srgb(1.0) == pytest.approx(1.0, abs=1e-12)
    assert srgb_to_linear(0.02) == pytest.approx(0.02 / 12.92)  # the linear segment


def test_srgb_is_continuous_at_the_thresholds():
    for f, t in ((srgb_to_linear, 0.04045), (linear_to_srgb, 0.0031308)):
        below, above = f(np.nextafter(t, 0.0)), f(np.nextafter(t, 1.0))
        assert abs(above - below) < 1e-7
        assert np.all(np.diff(f(np.linspace(t - 1e-3, t + 1e-3, 1001))) > 0)  # monotonic


def test_srgb_png_decodes_to_linear(tmp_path):
    codes = np.array([[[0, 188, 255], [10, 128, 250]]], np.uint8)
    path = tmp_path / "photo.png"
    PIL.Image.fromarray(codes).save(path)
    back = read_image(path, encoding="srgb")
    np.testing.assert_allclose(back, srgb_to_linear(codes / 255.0), rtol=1e-6, atol=1e-7)
    assert back[0, 0, 1] == pytest.approx(0.5029, abs=1e-4)  # code 188 is about linear 0.5


def test_srgb_write_stores_srgb_codes(tmp_path):
    image = np.full((2, 2, 3), 0.5, np.float32)
    path = tmp_path / "out.png"
    write_image(path, image, encoding="srgb")
    with PIL.Image.open(path) as png:
        assert png.getpixel((0, 0)) == (188, 188, 188)  # round(255 * 0.735357)
    np.testing.assert_allclose(
        read_image(path, encoding="srgb"), srgb_to_linear(188 / 255), rtol=1e-6
    )


# --- errors --------------------------------------------------------------------------------


def _valid_png_bytes():
    buffer = io.BytesIO()
    rng = np.random.default_rng(0)
    PIL.Image.fromarray(rng.integers(0, 256, (32, 32, 3)).astype(np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()


def _bad_files(tmp_path):
    """(file name, how to make it, words the message must contain) for each broken input."""
    half_png = _valid_png_bytes()[: len(_valid_png_bytes()) // 2]
    nan_image = _ramp()
    nan_image[2, 3, 1] = np.nan
    return [
        ("missing.png", None, "no such file"),
        ("half.png", lambda p: p.write_bytes(half_png), "corrupt or unsupported PNG"),
        (
            "garbage.exr",
            lambda p: p.write_bytes(b"this is not an image" * 20),
            "corrupt or unsupported EXR",
        ),
        ("garbage.tif", lambda p: p.write_bytes(b"\0" * 100), "corrupt or unsupported TIFF"),
        ("image.gif", lambda p: p.write_bytes(b""), "unsupported extension '.gif'"),
        ("image.jpg", lambda p: p.write_bytes(b"\xff\xd8 no"), "corrupt or unsupported JPEG"),
        ("nan.exr", lambda p: _exr(p, {"RGB": nan_image}), "1 NaN or infinite values"),
        ("luma.exr", lambda p: _exr(p, {"Y": _ramp()[..., 0]}), "has channels ['Y']"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_bad_input_files_raise_errors_naming_the_file(tmp_path, case):
    name, make, words = _bad_files(tmp_path)[case]
    path = tmp_path / name
    if make is not None:
        make(path)
    with pytest.raises(InvlightError, match="^" + str(path).replace("\\", "\\\\")) as info:
        read_image(path)
    assert words in str(info.value)


def test_truncated_exr_raises(tmp_path):
    # OpenEXR opens a cut file without raising; it is seen to have no parts.
    path = tmp_path / "cut.exr"
    write_image(path, np.random.default_rng(0).random((64, 64, 3)).astype(np.float32))
    path.write_bytes(path.read_bytes()[:-500])
    with pytest.raises(InvlightError, match="cut.exr: truncated, corrupt"):
        read_image(path)


def test_wrong_size_names_both_sizes(tmp_path):
    path = tmp_path / "view.png"
    write_image(path, _ramp(height=80, width=100))
    read_image(path, size=(100, 80))
    with pytest.raises(InvlightError, match=r"view.png: is 100x80, the scene says 128x96"):
        read_image(path, size=(128, 96))


def test_exr_data_window_smaller_than_display_window_is_refused(tmp_path):
    path = tmp_path / "crop.exr"
    windows = {
        "dataWindow": (np.array([1, 1], np.int32), np.array([3, 2], np.int32)),
        "displayWindow": (np.array([0, 0], np.int32), np.array([4, 4], np.int32)),
    }
    OpenEXR.File(windows, {"RGB": np.ones((2, 3, 3), np.float32)}).write(str(path))
    with pytest.raises(InvlightError, match="crop.exr: data window"):
        read_image(path)


def test_unknown_encoding_is_refused(tmp_path):
    with pytest.raises(InvlightError, match="a.png: unknown encoding 'sRGB'"):
        write_image(tmp_path / "a.png", _ramp(), encoding="sRGB")


def test_unwritable_output_raises_naming_the_path(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    target = tmp_path / "file" / "out.png"
    with pytest.raises(InvlightError, match="out.png: cannot write"):
        write_image(target, _ramp())


@pytest.mark.parametrize(
    ("image", "words"),
    [(np.zeros((4, 4)), "shape (4, 4)"), (np.full((2, 2, 3), np.inf), "NaN or infinite")],
)
def test_unwritable_images_are_refused(tmp_path, image, words):
    with pytest.raises(InvlightError, match="a.exr") as info:
        write_image(tmp_path / "a.exr", image)
    assert words in str(info.value)
    assert list(tmp_path.iterdir()) == []


# --- atomic writes -------------------------------------------------------------------------


@pytest.mark.parametrize("ext", _image.WRITABLE_EXTENSIONS)
def test_write_creates_folders_and_leaves_no_temporary_file(tmp_path, ext):
    path = tmp_path / "set" / "images" / f"000{ext}"
    write_image(path, _ramp())
    write_image(path, _ramp())  # overwriting works too
    assert list(path.parent.iterdir()) == [path]


def test_failed_write_keeps_the_old_file_and_cleans_up(tmp_path, monkeypatch):
    path = tmp_path / "000.exr"
    write_image(path, _ramp())
    before = path.read_bytes()
    seen = []

    def failing_writer(tmp, pixels):
        seen.append(tmp)
        tmp.write_bytes(b"half an image")
        raise RuntimeError("disk full")

    monkeypatch.setattr(_image, "_write_exr", failing_writer)
    with pytest.raises(InvlightError, match="000.exr: cannot write .*disk full"):
        write_image(path, _ramp(hi=2.0))
    assert path.read_bytes() == before
    assert list(tmp_path.iterdir()) == [path]
    # The temporary file sat beside the target, hidden, with the real extension last.
    (tmp,) = seen
    assert tmp.parent == tmp_path and tmp.name.startswith(".") and tmp.suffix == ".exr"
