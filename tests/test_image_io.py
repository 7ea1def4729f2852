import os
import struct
import zlib

import numpy as np
import OpenImageIO as oiio
import pytest

from diffphong._atomic import atomic_write, check_writable_output, write_text_atomic
from diffphong import _image_io
from diffphong._errors import DiffPhongError, ImageError
from diffphong._image_io import (
    linear_to_srgb,
    read_image,
    read_image_info,
    srgb_to_linear,
    write_image,
)


def _ramp(h=16, w=24):
    """A smooth linear image in [0, 1] with distinct channels."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x / (w - 1), y / (h - 1), (x + y) / (w + h - 2)], axis=-1)


def _write_oiio(path, pixels, typedesc, unassociated=False):
    """Write `pixels` (H, W, C) as stored values with OpenImageIO directly."""
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], typedesc)
    if unassociated:
        spec.attribute("oiio:UnassociatedAlpha", 1)
    assert out.open(str(path), spec)
    assert out.write_image(pixels)
    out.close()


def _png_header(width, height):
    """A PNG with a valid signature and IHDR (correct CRCs) but no real pixel data."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"") + chunk(b"IEND", b"")


def _folder_names(folder):
    return sorted(os.listdir(folder))


# sRGB curves


def test_srgb_hand_values():
    assert linear_to_srgb(0.5) == pytest.approx(0.735356983052449, abs=1e-15)
    assert linear_to_srgb(0.002) == pytest.approx(0.02584, abs=1e-15)
    assert srgb_to_linear(0.735356983052449) == pytest.approx(0.5, abs=1e-14)
    assert srgb_to_linear(0.02) == pytest.approx(0.02 / 12.92, abs=1e-17)
    np.testing.assert_allclose(linear_to_srgb(np.array([0.0, 1.0])), [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(srgb_to_linear(np.array([0.0, 1.0])), [0.0, 1.0], atol=1e-15)


def test_srgb_round_trip():
    x = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12)
    assert isinstance(linear_to_srgb(x), np.ndarray)
    assert linear_to_srgb(x.astype(np.float32)).dtype == np.float32


# round trips


def test_exr_float_exact(tmp_path):
    image = _ramp().astype(np.float32) * 7.5  # values above 1 survive
    path = write_image(tmp_path / "a.exr", image)
    info = read_image_info(path)
    assert info.image.dtype == np.float32 and info.image.shape == image.shape
    np.testing.assert_array_equal(info.image, image)
    assert (info.format, info.bits, info.ldr, info.alpha) == ("openexr", 32, False, False)
    assert not info.saturated.any()


def test_exr_half(tmp_path):
    image = _ramp() * 3.0
    read = read_image(write_image(tmp_path / "h.exr", image, bits=16))
    np.testing.assert_allclose(read, image, rtol=2**-11, atol=2**-24)
    assert read_image_info(tmp_path / "h.exr").bits == 16


def test_tiff_float_exact(tmp_path):
    image = _ramp().astype(np.float32) - 0.25  # negative values too
    np.testing.assert_array_equal(read_image(write_image(tmp_path / "a.tif", image)), image)


def test_hdr_rgbe(tmp_path):
    image = _ramp() * 4.0 + 0.05
    read = read_image(write_image(tmp_path / "a.hdr", image))
    # RGBE shares one exponent per pixel: error relative to the pixel's largest channel.
    scale = image.max(axis=-1, keepdims=True)
    assert np.all(np.abs(read - image) <= 0.01 * scale)


@pytest.mark.parametrize("ext, bits", [(".png", 8), (".png", 16), (".tif", 8), (".tiff", 16)])
def test_integer_within_one_code(tmp_path, ext, bits):
    image = _ramp()
    info = read_image_info(write_image(tmp_path / f"a{ext}", image, bits=bits))
    assert info.ldr and info.bits == bits
    top = 2**bits - 1
    codes = linear_to_srgb(info.image.astype(np.float64)) * top
    np.testing.assert_allclose(codes, linear_to_srgb(image) * top, atol=1.0)


def test_png_codes_are_rounded_srgb(tmp_path):
    image = np.array([[[0.5, 0.002, 0.0], [1.0, 2.0, -1.0]]])
    write_image(tmp_path / "c.png", image)
    inp = oiio.ImageInput.open(str(tmp_path / "c.png"))
    codes = inp.read_image(format="uint8")
    inp.close()
    # 0.7354 * 255 = 187.5 -> 188; 0.02584 * 255 = 6.59 -> 7; clipped to [0, 1].
    np.testing.assert_array_equal(codes, [[[188, 7, 0], [255, 255, 0]]])


def test_jpeg_smooth(tmp_path):
    image = _ramp(32, 32)
    info = read_image_info(write_image(tmp_path / "a.jpg", image))
    assert info.format == "jpeg" and info.ldr
    error = np.abs(linear_to_srgb(info.image) - linear_to_srgb(image))
    assert error.max() < 0.04 and error.mean() < 0.01


def test_jpeg_quality(tmp_path):
    # Measured on this noisy 32x32 image: sRGB rms error 0.0033 at quality 100, 0.017 at 95 (the
    # default, byte-identical), 0.031 at 90, 0.042 at 75, 0.065 at 1; files 3117 to 678 bytes.
    image = np.clip(0.3 + 0.05 * np.random.default_rng(0).standard_normal((32, 32, 3)), 0, 1)
    errors, sizes = [], []
    for q in (100, 95, 90, 75, 1):
        path = write_image(tmp_path / f"q{q}.jpg", image, quality=q)
        errors.append(np.sqrt(np.mean((linear_to_srgb(read_image(path)) - linear_to_srgb(image)) ** 2)))
        sizes.append(path.stat().st_size)
    assert np.all(np.diff(errors) > 0) and np.all(np.diff(sizes) < 0)
    assert errors[0] < 0.006 and 0.01 < errors[1] < 0.025 and errors[-1] > 0.05
    default = write_image(tmp_path / "default.jpg", image)
    assert default.read_bytes() == (tmp_path / "q95.jpg").read_bytes()


@pytest.mark.parametrize("name, quality, match", [
    ("a.jpg", 0, "1 to 100"), ("a.jpg", 101, "1 to 100"), ("a.jpeg", 90.0, "1 to 100"), ("a.jpg", True, "1 to 100"),
    ("a.jpg", "90", "1 to 100"), ("a.png", 90, "JPEG files only"), ("a.exr", 90, "JPEG files only"),
])
def test_invalid_quality(tmp_path, name, quality, match):
    with pytest.raises(ImageError, match=match):
        write_image(tmp_path / name, np.zeros((2, 2, 3)), quality=quality)
    assert not (tmp_path / name).exists()


@pytest.mark.parametrize("shape", [(8, 9), (8, 9, 1)])
def test_gray_written_as_rgb(tmp_path, shape):
    gray = np.linspace(0, 2, 72).reshape(shape)
    read = read_image(write_image(tmp_path / "g.exr", gray))
    assert read.shape == (8, 9, 3)
    for c in range(3):
        np.testing.assert_array_equal(read[..., c], gray.reshape(8, 9).astype(np.float32))


def test_jax_array_and_float32(tmp_path):
    jnp = pytest.importorskip("jax.numpy")
    image = jnp.asarray(_ramp(), dtype=jnp.float32)
    read = read_image(write_image(tmp_path / "j.exr", image))
    np.testing.assert_array_equal(read, np.asarray(image))


def test_write_replaces_existing_and_leaves_no_temporaries(tmp_path):
    path = tmp_path / "a.png"
    write_image(path, np.zeros((4, 4, 3)))
    write_image(path, np.ones((4, 4, 3)))
    np.testing.assert_allclose(read_image(path), 1.0)
    assert _folder_names(tmp_path) == ["a.png"]


# saturation and channels


def test_png_saturation_8bit(tmp_path):
    codes = np.full((2, 3, 3), 100, np.uint8)
    codes[0, 0, 1] = 255
    codes[1, 2, :] = 254
    _write_oiio(tmp_path / "s.png", codes, "uint8")
    saturated = read_image_info(tmp_path / "s.png").saturated
    assert saturated.shape == (2, 3) and saturated.dtype == bool
    np.testing.assert_array_equal(saturated, [[True, False, False], [False, False, False]])


def test_png_saturation_16bit(tmp_path):
    codes = np.full((2, 2, 3), 1000, np.uint16)
    codes[1, 1, 2] = 65535
    codes[0, 1, 0] = 65534
    _write_oiio(tmp_path / "s16.png", codes, "uint16")
    info = read_image_info(tmp_path / "s16.png")
    assert info.bits == 16
    np.testing.assert_array_equal(info.saturated, [[False, False], [False, True]])


def test_float_formats_never_saturated(tmp_path):
    write_image(tmp_path / "f.exr", np.ones((3, 3, 3)))
    assert not read_image_info(tmp_path / "f.exr").saturated.any()


def test_one_channel(tmp_path):
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4, 1) * 20
    _write_oiio(tmp_path / "g1.png", gray, "uint8")
    info = read_image_info(tmp_path / "g1.png")
    expected = srgb_to_linear(gray[..., 0] / 255.0)
    for c in range(3):
        np.testing.assert_allclose(info.image[..., c], expected, rtol=1e-6)
    assert not info.alpha


def test_two_channels_gray_alpha(tmp_path):
    ga = np.zeros((3, 4, 2), np.uint8)
    ga[..., 0] = 200
    ga[..., 1] = 0  # fully transparent: the stored gray must still come back
    _write_oiio(tmp_path / "g2.png", ga, "uint8", unassociated=True)
    info = read_image_info(tmp_path / "g2.png")
    assert info.alpha and info.image.shape == (3, 4, 3)
    np.testing.assert_allclose(info.image, srgb_to_linear(200 / 255.0), rtol=1e-6)


def test_four_channels_rgba(tmp_path):
    rgba = np.zeros((3, 4, 4), np.uint8)
    rgba[..., :3] = [10, 120, 250]
    rgba[..., 3] = 128
    _write_oiio(tmp_path / "c4.png", rgba, "uint8", unassociated=True)
    info = read_image_info(tmp_path / "c4.png")
    assert info.alpha and info.image.shape == (3, 4, 3)
    expected = srgb_to_linear(np.array([10, 120, 250]) / 255.0)
    np.testing.assert_allclose(info.image, np.broadcast_to(expected, (3, 4, 3)), rtol=1e-6)


def test_four_channels_exr(tmp_path):
    rgba = np.random.default_rng(0).random((3, 4, 4)).astype(np.float32)
    _write_oiio(tmp_path / "c4.exr", rgba, "float")
    info = read_image_info(tmp_path / "c4.exr")
    assert info.alpha
    np.testing.assert_array_equal(info.image, rgba[..., :3])


def test_five_channels_refused(tmp_path):
    _write_oiio(tmp_path / "c5.tif", np.zeros((2, 2, 5), np.uint8), "uint8")
    with pytest.raises(ImageError, match="5 channels"):
        read_image(tmp_path / "c5.tif")


# reading errors


def test_missing_file(tmp_path):
    with pytest.raises(ImageError, match="no such file"):
        read_image(tmp_path / "missing.png")


def test_folder_instead_of_file(tmp_path):
    (tmp_path / "d.png").mkdir()
    with pytest.raises(ImageError, match="folder"):
        read_image(tmp_path / "d.png")


def test_zero_byte_file(tmp_path):
    (tmp_path / "z.png").write_bytes(b"")
    with pytest.raises(ImageError, match="empty"):
        read_image(tmp_path / "z.png")


def test_garbage_png(tmp_path):
    (tmp_path / "g.png").write_bytes(b"this is not an image" * 50)
    with pytest.raises(ImageError, match="g.png"):
        read_image(tmp_path / "g.png")


@pytest.mark.parametrize("name", ["t.png", "t.exr", "t.jpg", "t.tif", "t.hdr"])
def test_truncated(tmp_path, name):
    image = np.random.default_rng(1).random((64, 64, 3))
    full = tmp_path / f"full_{name}"
    write_image(full, image)
    data = full.read_bytes()
    (tmp_path / name).write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match=name):
        read_image(tmp_path / name)


def test_unsupported_extension_read(tmp_path):
    (tmp_path / "a.bmp").write_bytes(b"BM")
    with pytest.raises(ImageError, match=r"supported: .exr, .hdr, .tif, .tiff, .png, .jpg, .jpeg"):
        read_image(tmp_path / "a.bmp")


def test_huge_png_header(tmp_path):
    (tmp_path / "huge.png").write_bytes(_png_header(100000, 100000))
    with pytest.raises(ImageError, match="huge.png"):
        read_image(tmp_path / "huge.png")


def test_pixel_limit_checked_before_reading(tmp_path, monkeypatch):
    write_image(tmp_path / "a.exr", np.zeros((16, 24, 3)))
    monkeypatch.setattr(_image_io, "MAX_PIXELS", 16 * 24 - 1)
    with pytest.raises(ImageError, match="24x16 pixels, more than the limit"):
        read_image(tmp_path / "a.exr")


# writing errors


def test_unsupported_extension_write(tmp_path):
    with pytest.raises(ImageError, match="supported"):
        write_image(tmp_path / "a.bmp", np.zeros((2, 2, 3)))
    with pytest.raises(ImageError, match="none"):
        write_image(tmp_path / "noext", np.zeros((2, 2, 3)))


@pytest.mark.parametrize("name, bits", [("a.png", 32), ("a.jpg", 16), ("a.exr", 8), ("a.hdr", 16)])
def test_invalid_bits(tmp_path, name, bits):
    with pytest.raises(ImageError, match="valid"):
        write_image(tmp_path / name, np.zeros((2, 2, 3)), bits=bits)


@pytest.mark.parametrize("shape", [(2, 2, 4), (2, 2, 2), (4,), (2, 2, 3, 1), (0, 4, 3), (4, 0)])
def test_bad_shapes(tmp_path, shape):
    with pytest.raises(ImageError):
        write_image(tmp_path / "a.exr", np.zeros(shape))
    assert _folder_names(tmp_path) == []


def test_integer_array_refused(tmp_path):
    with pytest.raises(ImageError, match="float"):
        write_image(tmp_path / "a.png", np.zeros((2, 2, 3), np.uint8))


@pytest.mark.parametrize("name", ["a.png", "a.jpg", "a.hdr"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_to_ldr(tmp_path, name, bad):
    image = np.zeros((2, 2, 3))
    image[0, 1, 2] = bad
    with pytest.raises(ImageError, match="NaN or Inf"):
        write_image(tmp_path / name, image)


def test_missing_output_folder(tmp_path):
    with pytest.raises(ImageError, match="does not exist"):
        write_image(tmp_path / "nope" / "a.png", np.zeros((2, 2, 3)))


# atomic behaviour


def test_failed_write_keeps_existing_file(tmp_path):
    path = tmp_path / "keep.png"
    write_image(path, np.full((4, 4, 3), 0.25))
    before = path.read_bytes()
    with pytest.raises(ImageError):
        write_image(path, np.full((4, 4, 3), np.nan))
    assert path.read_bytes() == before
    assert _folder_names(tmp_path) == ["keep.png"]


def test_atomic_write_exception_leaves_file_and_no_temporary(tmp_path):
    path = tmp_path / "out.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_write(path) as tmp:
            assert tmp.parent == tmp_path and tmp.name.startswith(".out.tmp-")
            assert tmp.suffix == ".txt"
            tmp.write_text("new, half written")
            raise RuntimeError("boom")
    assert path.read_text() == "old"
    assert _folder_names(tmp_path) == ["out.txt"]


def test_atomic_write_success(tmp_path):
    path = tmp_path / "out.json"
    with atomic_write(path, suffix=".part") as tmp:
        assert tmp.suffix == ".part"
        tmp.write_text("{}")
    assert path.read_text() == "{}"
    write_text_atomic(path, "[1]\n")
    assert path.read_text() == "[1]\n"
    assert _folder_names(tmp_path) == ["out.json"]


def test_check_writable_output(tmp_path):
    inp = tmp_path / "in.png"
    inp.write_bytes(b"x")
    with pytest.raises(DiffPhongError, match="refusing to overwrite input"):
        check_writable_output(tmp_path / "sub" / ".." / "in.png", force=True, inputs=[inp])
    with pytest.raises(DiffPhongError, match="exists; pass --force to overwrite"):
        check_writable_output(inp, force=False)
    assert check_writable_output(inp, force=True) == inp
    with pytest.raises(DiffPhongError, match="does not exist"):
        check_writable_output(tmp_path / "nope" / "out.png", force=False)
    new = tmp_path / "new.png"
    assert check_writable_output(new, force=False, inputs=[inp]) == new
