"""Reading and writing captures: the tolerant parts of the .lp format, photometric-stereo
folders, the image codecs, and lossless round trips."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

import relume
from conftest import make_rti_folder, ring_directions, write_png8
from relume.capture import save
from relume.cli import main
from relume.color import linear_to_srgb, srgb_to_linear
from relume.errors import OutputError
from relume.imageio import decode, read_image, write_image


def test_lp_tolerates_spaces_tabs_crlf_bom_and_blank_lines(tmp_path: Path) -> None:
    directions = ring_directions(4, zenith=False)
    names = ["my image 1.png", "sub/dir/img2.png", "IMG3.PNG", "img4.png"]
    folder = make_rti_folder(tmp_path / "c", directions, names=names)
    text = "\ufeff4\r\n" + "".join(
        f"{n}\t{x:.6f}  {y:.6f}\t{z:.6f}\r\n" for n, (x, y, z) in zip(names, directions)) + "\r\n\r\n"
    (folder / "dirs.lp").write_bytes(text.encode("utf-8"))
    field = relume.load(folder)
    assert field.n == 4
    assert field.names == names
    np.testing.assert_allclose(field.directions, directions, atol=1e-6)


def test_lp_matches_case_insensitively_and_by_base_name(tmp_path: Path) -> None:
    directions = ring_directions(3, zenith=False)
    folder = make_rti_folder(tmp_path / "c", directions, names=["a.png", "B.png", "c.png"])
    (folder / "dirs.lp").write_text(
        "3\nA.PNG 0.766 0 0.643\nb.png -0.383 0.663 0.643\nC:\\dome\\capture\\c.png -0.383 -0.663 0.643\n")
    field = relume.load(folder)
    assert field.names == ["a.png", "B.png", "c.png"]


def test_folder_order_is_explicit(tmp_path: Path) -> None:
    directions = ring_directions(3, zenith=False)
    folder = make_rti_folder(tmp_path / "c", directions, names=["x1.png", "x2.png", "x10.png"])
    (folder / "dirs.lp").write_text(
        "3\np.png 0.766 0 0.643\nq.png -0.383 0.663 0.643\nr.png -0.383 -0.663 0.643\n")
    with pytest.raises(relume.CaptureError, match="--folder-order"):
        relume.load(folder)
    field = relume.load(folder, folder_order=True)
    assert field.names == ["x1.png", "x2.png", "x10.png"]  # natural order, not x1, x10, x2


def test_non_unit_directions_warn_and_are_normalised(tmp_path: Path) -> None:
    folder = make_rti_folder(tmp_path / "c", ring_directions(2, zenith=False) * 2.0)
    with pytest.warns(UserWarning, match="not unit length"):
        field = relume.load(folder)
    np.testing.assert_allclose(np.linalg.norm(field.directions, axis=1), 1.0)


def test_full_sphere_accepts_lights_below_the_horizon(tmp_path: Path) -> None:
    directions = np.vstack([ring_directions(4, 30, zenith=False), ring_directions(4, -30, zenith=False)])
    folder = make_rti_folder(tmp_path / "c", directions)
    with pytest.raises(relume.CaptureError, match="horizon"):
        relume.load(folder)
    field = relume.load(folder, full_sphere=True)
    assert field.full_sphere and field.n == 8


def test_photometric_stereo_folder(tmp_path: Path) -> None:
    folder = tmp_path / "ps"
    folder.mkdir()
    directions = ring_directions(4, 45, zenith=False)
    intensities = np.array([[1.0, 2.0, 4.0], [2.0, 2.0, 2.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    value = 20000
    names = []
    for i in range(4):
        names.append(f"{i + 1:03d}.png")
        cv2.imwrite(str(folder / names[-1]), np.full((5, 7, 3), value, np.uint16))
    np.savetxt(folder / "light_directions.txt", directions)
    np.savetxt(folder / "light_intensities.txt", intensities)
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    mask = np.zeros((5, 7), np.uint8)
    mask[1:4, 2:5] = 255
    cv2.imwrite(str(folder / "mask.png"), mask)
    field = relume.load(folder)
    assert field.metadata["encoding"] == "linear"
    expected = value / 65535.0 / intensities  # linear, intensities divided out
    np.testing.assert_allclose(field.images[:, 0, 0, :], expected, rtol=1e-6)
    assert field.mask.sum() == 9


def test_sixteen_bit_png_keeps_sixteen_bits(tmp_path: Path) -> None:
    codes = np.arange(0, 65535, 997, dtype=np.uint16)[:60].reshape(6, 10)
    cv2.imwrite(str(tmp_path / "deep.png"), codes)
    image, info = read_image(tmp_path / "deep.png", encoding="linear")
    assert info.bit_depth == "16"
    np.testing.assert_allclose(image[..., 0], codes / 65535.0, rtol=1e-6)


def test_gamma_and_srgb_decoding(tmp_path: Path) -> None:
    write_png8(tmp_path / "grey.png", np.full((2, 2), 128, np.uint8))
    srgb, _ = read_image(tmp_path / "grey.png")
    gamma, _ = read_image(tmp_path / "grey.png", encoding="gamma:2.2")
    assert srgb[0, 0, 0] == pytest.approx(srgb_to_linear(128 / 255), rel=1e-6)
    assert gamma[0, 0, 0] == pytest.approx((128 / 255) ** 2.2, rel=1e-6)
    codes = np.arange(256) / 255.0
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(codes)), codes, atol=1e-12)


def test_integer_images_decode_every_code_as_the_float64_curve_does(tmp_path: Path) -> None:
    """read_image decodes 8- and 16-bit codes through a table: bit for bit the float32 of the
    curve computed in float64, for every 8-bit code and 16-bit codes across the range."""
    eight = np.arange(256, dtype=np.uint8).reshape(16, 16)
    sixteen = np.concatenate([np.arange(0, 65536, 61), [65535]]).astype(np.uint16)
    sixteen = sixteen.reshape(4, 269)  # 1076 codes, 0 and 65535 among them
    for codes, top, name in ((eight, 255.0, "eight.png"), (sixteen, 65535.0, "sixteen.png")):
        cv2.imwrite(str(tmp_path / name), codes)
        for encoding in ("srgb", "linear", "gamma:2.2"):
            image, _ = read_image(tmp_path / name, encoding=encoding)
            expected = decode(codes.astype(np.float64) / top, encoding)
            assert image.dtype == np.float32
            assert np.array_equal(image[..., 0], expected), (name, encoding)


def test_exif_orientation_is_applied_and_reported(tmp_path: Path) -> None:
    pixels = np.zeros((4, 6, 3), np.uint8)
    pixels[0, 0] = 255  # top-left marker
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    Image.fromarray(pixels).save(tmp_path / "turned.jpg", exif=exif.tobytes(), quality=100)
    image, info = read_image(tmp_path / "turned.jpg")
    assert image.shape[:2] == (6, 4)
    assert info.orientation == 6 and "EXIF orientation 6" in info.notes[0]
    assert image[0, -1].sum() > image[-1, 0].sum()  # marker moved to the top-right corner


def test_non_srgb_colour_profile_warns(tmp_path: Path) -> None:
    from PIL import ImageCms

    profile = ImageCms.createProfile("LAB")
    data = ImageCms.ImageCmsProfile(profile).tobytes()
    Image.fromarray(np.zeros((2, 2, 3), np.uint8)).save(tmp_path / "lab.png", icc_profile=data)
    with pytest.warns(UserWarning, match="not sRGB"):
        read_image(tmp_path / "lab.png")


def test_exr_half_and_float_and_hdr(tmp_path: Path) -> None:
    image = np.random.default_rng(1).random((5, 4, 3)).astype(np.float32) * 8
    write_image(tmp_path / "f.exr", image)
    write_image(tmp_path / "h.exr", image, exr_half=True)
    np.testing.assert_array_equal(read_image(tmp_path / "f.exr")[0], image)
    np.testing.assert_allclose(read_image(tmp_path / "h.exr")[0], image, rtol=1e-3)
    cv2.imwrite(str(tmp_path / "r.hdr"), image[..., ::-1])
    rgbe = read_image(tmp_path / "r.hdr")[0]  # RGBE shares one exponent: error ~ brightest / 128
    assert np.all(np.abs(rgbe - image) <= image.max(axis=-1, keepdims=True) / 64)


def test_scale_and_crop_on_load(rti_folder: Path) -> None:
    full = relume.load(rti_folder)
    cropped = relume.load(rti_folder, crop="2,1,4,4")
    np.testing.assert_array_equal(cropped.images, full.images[:, 1:5, 2:6])
    half = relume.load(rti_folder, crop="2,1,4,4", scale=0.5)
    assert half.shape == (2, 2, 3)
    np.testing.assert_allclose(half.images[:, 0, 0], cropped.images[:, :2, :2].mean(axis=(1, 2)), rtol=1e-5)


@pytest.mark.parametrize("fmt", ["exr", "tiff", "zarr"])
def test_lossless_round_trip_of_float_formats(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(2)
    directions = ring_directions()
    field = relume.ReflectanceField(rng.random((9, 6, 8, 3)).astype(np.float32) * 3, directions,
                                    [f"l{i}.exr" for i in range(9)], mask=rng.random((6, 8)) > 0.5)
    save(field, tmp_path / "out", format=fmt)
    back = relume.load(tmp_path / "out")
    np.testing.assert_array_equal(back.images, field.images)
    np.testing.assert_array_equal(back.directions, field.directions)
    np.testing.assert_array_equal(back.mask, field.mask)


@pytest.mark.parametrize("encoding", ["srgb", "linear"])
def test_png16_round_trip_is_lossless_after_quantisation(tmp_path: Path, rti_folder: Path,
                                                          encoding: str) -> None:
    field = relume.load(rti_folder)
    save(field, tmp_path / "a", format="png16", encoding=encoding)
    first = relume.load(tmp_path / "a")
    save(first, tmp_path / "b", format="png16", encoding=encoding)
    second = relume.load(tmp_path / "b")
    assert first.metadata["encoding"] == encoding
    np.testing.assert_array_equal(first.images, second.images)
    np.testing.assert_allclose(first.images, field.images, atol=2e-4)


def test_save_refuses_to_overwrite_and_replaces_atomically(tmp_path: Path, rti_folder: Path) -> None:
    field = relume.load(rti_folder)
    save(field, tmp_path / "out")
    with pytest.raises(OutputError, match="already exists"):
        save(field, tmp_path / "out")
    save(field.subset([0, 1]), tmp_path / "out", overwrite=True)
    assert relume.load(tmp_path / "out").n == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture", "out"]


def test_convert_command(tmp_path: Path, rti_folder: Path) -> None:
    result = CliRunner().invoke(main, ["convert", str(rti_folder), str(tmp_path / "z"), "--format", "zarr"])
    assert result.exit_code == 0, result.output
    np.testing.assert_array_equal(relume.load(tmp_path / "z").images, relume.load(rti_folder).images)


def test_info_command_prints_summary_and_plot(tmp_path: Path, rti_folder: Path) -> None:
    plot = tmp_path / "dirs.png"
    result = CliRunner().invoke(main, ["info", str(rti_folder), "--plot", str(plot)])
    assert result.exit_code == 0, result.output
    assert "lights      9" in result.output and "8 x 6" in result.output and "srgb" in result.output
    assert "o" in result.output and plot.stat().st_size > 1000
