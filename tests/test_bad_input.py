"""Bad input: every case gives a clear message (file, line where there is one, the fix), a
non-zero exit of the CLI, and nothing half-written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import make_rti_folder, ring_directions, write_png8
from relume.cli import EXIT_BAD_INPUT, main
from relume.imageio import write_image


def run_cli(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args])


def lp_with_lines(folder: Path, lines: list[str], count: int | None = None) -> Path:
    make_rti_folder(folder)
    header = [] if count is None else [str(count)]
    (folder / "dirs.lp").write_text("\n".join(header + lines) + "\n")
    return folder


def valid_lines(n: int = 9) -> list[str]:
    return [f"image{i + 1:02d}.png {x:.6f} {y:.6f} {z:.6f}"
            for i, (x, y, z) in enumerate(ring_directions()[:n])]


def assert_bad(result, *fragments: str) -> None:
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    text = result.output
    assert text.startswith("error:"), text
    for fragment in fragments:
        assert fragment in text, f"{fragment!r} not in {text!r}"
    assert "fix:" in text, text


CASES = {
    "missing count line": (lambda f: lp_with_lines(f, valid_lines()),
                           ["dirs.lp, line 1", "number of lights"]),
    "count disagrees": (lambda f: lp_with_lines(f, valid_lines(), count=12),
                        ["dirs.lp, line 1", "says 12 lights but 9"]),
    "comma decimals": (lambda f: lp_with_lines(f, valid_lines(8) + ["image09.png 0,0 0,0 1,0"], 9),
                       ["dirs.lp, line 10", "comma"]),
    "non-numeric": (lambda f: lp_with_lines(f, valid_lines(8) + ["image09.png 0.1 up 0.9"], 9),
                    ["dirs.lp, line 10", "not a number"]),
    "too few fields": (lambda f: lp_with_lines(f, valid_lines(8) + ["image09.png 0.1"], 9),
                       ["dirs.lp, line 10", "filename x y z"]),
    "zero vector": (lambda f: lp_with_lines(f, valid_lines(8) + ["image09.png 0 0 0"], 9),
                    ["dirs.lp, line 10", "zero or not finite"]),
    "nan vector": (lambda f: lp_with_lines(f, valid_lines(8) + ["image09.png nan 0 1"], 9),
                   ["dirs.lp, line 10"]),
    "below horizon": (lambda f: lp_with_lines(f, valid_lines(8) + ["image09.png 0.6 0 -0.8"], 9),
                      ["dirs.lp, line 10", "below the horizon", "--full-sphere"]),
    "duplicate lights": (lambda f: lp_with_lines(f, valid_lines(8) + [valid_lines(1)[0].replace(
        "image01", "image09")], 9), ["dirs.lp, line 10", "same direction", "image01.png"]),
    "missing image": (lambda f: lp_with_lines(f, valid_lines(8) + ["nothere.png 0 0 1"], 9),
                      ["dirs.lp, line 10", "'nothere.png' not found"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_light_file_errors(tmp_path: Path, case: str) -> None:
    build, fragments = CASES[case]
    folder = build(tmp_path / "capture")
    assert_bad(run_cli("info", folder), *fragments)


def test_unreadable_image(rti_folder: Path) -> None:
    (rti_folder / "image03.png").write_bytes(b"this is not a png")
    assert_bad(run_cli("info", rti_folder), "image03.png", "cannot decode")


def test_images_of_different_sizes(rti_folder: Path) -> None:
    write_png8(rti_folder / "image04.png", np.zeros((7, 8, 3), np.uint8))
    assert_bad(run_cli("info", rti_folder), "image04.png", "8x7", "8x6", "same size")


def test_images_with_different_channels(rti_folder: Path) -> None:
    write_png8(rti_folder / "image05.png", np.zeros((6, 8), np.uint8))
    assert_bad(run_cli("info", rti_folder), "image05.png", "1 channel(s)", "3 channel(s)")


def test_nan_and_inf_pixels(tmp_path: Path) -> None:
    folder = tmp_path / "capture"
    names = [f"image{i + 1:02d}.exr" for i in range(9)]
    make_rti_folder(folder, names=[n.replace(".exr", ".png") for n in names])
    for path in folder.glob("*.png"):
        path.unlink()
    for name in names:
        write_image(folder / name, np.full((6, 8, 3), 0.5, np.float32))
    bad = np.full((6, 8, 3), 0.5, np.float32)
    bad[2, 3, 1] = np.nan
    bad[0, 0, 0] = np.inf
    write_image(folder / "image07.exr", bad)
    lines = (folder / "dirs.lp").read_text().replace(".png", ".exr")
    (folder / "dirs.lp").write_text(lines)
    assert_bad(run_cli("info", folder), "image07.exr", "2 NaN or Inf")


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    assert_bad(run_cli("info", tmp_path / "empty"), "empty")


def test_folder_without_light_file(rti_folder: Path) -> None:
    (rti_folder / "dirs.lp").unlink()
    assert_bad(run_cli("info", rti_folder), "no light file")


def test_several_light_files(rti_folder: Path) -> None:
    text = (rti_folder / "dirs.lp").read_text()
    (rti_folder / "dirs.lp").rename(rti_folder / "a.lp")
    (rti_folder / "b.lp").write_text(text)
    assert_bad(run_cli("info", rti_folder), "a.lp, b.lp")


def test_missing_path(tmp_path: Path) -> None:
    assert_bad(run_cli("info", tmp_path / "nowhere"), "no such file")


def test_empty_light_file(rti_folder: Path) -> None:
    (rti_folder / "dirs.lp").write_text("\n\n")
    assert_bad(run_cli("info", rti_folder), "dirs.lp", "empty")


def test_crop_outside_image(rti_folder: Path) -> None:
    assert_bad(run_cli("info", rti_folder, "--crop", "4,4,10,10"), "outside")


def test_unknown_encoding(rti_folder: Path) -> None:
    assert_bad(run_cli("info", rti_folder, "--encoding", "rec2020"), "unknown encoding")


def test_folder_order_count_mismatch(rti_folder: Path) -> None:
    write_png8(rti_folder / "zz_extra.png", np.zeros((6, 8, 3), np.uint8))
    assert_bad(run_cli("info", rti_folder, "--folder-order"), "10 images")


def test_bad_input_writes_nothing(rti_folder: Path, tmp_path: Path) -> None:
    """A conversion that fails on the last image leaves no output folder behind."""
    (rti_folder / "image09.png").write_bytes(b"broken")
    out = tmp_path / "converted"
    result = run_cli("convert", rti_folder, out)
    assert result.exit_code == EXIT_BAD_INPUT
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".converted")]


def test_relight_rejects_bad_light(rti_folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.png"
    result = run_cli("relight", rti_folder, "--light", "1,2", "-o", out)
    assert result.exit_code == EXIT_BAD_INPUT and "--light" in result.output
    assert not out.exists()


def test_evaluate_needs_a_test_set(rti_folder: Path) -> None:
    result = run_cli("evaluate", rti_folder)
    assert result.exit_code == EXIT_BAD_INPUT and "--holdout" in result.output
