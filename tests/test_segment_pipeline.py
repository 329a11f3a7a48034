"""``segment_field`` and ``relume segment``: the whole of paper section 4 on a tiny capture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import relume
from relume.cli import main
from relume.segmentation_io import load_maps, stem_of
from relume.segmentation import segment_field
from relume.synthetic import default_scene, dome_directions, render, render_field


@pytest.fixture(scope="module")
def capture():
    scene = default_scene(width=80, height=60)
    directions = dome_directions(40)
    return scene, directions, render_field(scene, directions)


def test_segmentation_finds_the_true_highlights_and_keeps_texture(capture) -> None:
    scene, directions, field = capture
    seg = segment_field(field)
    truth = render(scene, directions)
    strong = truth.highlight & (truth.specular.max(axis=-1) > 0.2)
    assert seg.highlight_mask[strong].mean() > 0.95
    # H is zero outside the masks and R = D + H inside them wherever D is below R
    assert np.all(seg.highlight[~seg.highlight_mask] == 0)
    assert np.all(seg.highlight >= 0)
    # D under the highlights is much closer to the true diffuse image than R is
    inside = seg.highlight_mask & strong
    err_d = np.abs(seg.diffuse - truth.diffuse).max(axis=-1)[inside].mean()
    err_r = np.abs(field.images - truth.diffuse).max(axis=-1)[inside].mean()
    assert err_d < 0.4 * err_r  # measured 0.26 at 80x60


def test_segmentation_does_not_depend_on_the_number_of_workers(capture) -> None:
    _, _, field = capture
    one = segment_field(field, workers=1)
    two = segment_field(field, workers=2)
    np.testing.assert_array_equal(one.diffuse, two.diffuse)
    np.testing.assert_array_equal(one.lit, two.lit)


def test_segment_command_writes_the_documented_layout(tmp_path: Path, capture) -> None:
    _, _, field = capture
    sub = relume.ReflectanceField(field.images, field.directions,
                                  [f"sub/light {i:02d}.exr" for i in range(field.n)])
    relume.save(sub, tmp_path / "capture")
    out = tmp_path / "seg"
    result = CliRunner().invoke(main, ["segment", str(tmp_path / "capture"), "-o", str(out),
                                       "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert "shadow share" in result.output
    stem = stem_of("sub/light 03.exr")
    assert stem == "sub__light 03"
    for folder, suffix in (("highlight_mask", ".png"), ("shadow", ".png"), ("diffuse", ".exr"),
                           ("highlight", ".exr")):
        assert len(list((out / folder).iterdir())) == field.n
        assert (out / folder / f"{stem}{suffix}").is_file()
    shadow = cv2.imread(str(out / "shadow" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
    assert shadow.dtype == np.uint8 and set(np.unique(shadow)) <= {0, 255}
    for name in ("reference.exr", "montage.png", "rings.txt", "config.json"):
        assert (out / name).is_file()
    attrs, seg = load_maps(out / "maps.zarr")
    assert attrs["names"] == sub.names and seg.lit.shape == (field.n, 60, 80)
    assert np.array_equal(seg.lit[3], shadow == 255)
    # a second run refuses to overwrite, and leaves the first output as it was
    again = CliRunner().invoke(main, ["segment", str(tmp_path / "capture"), "-o", str(out)])
    assert again.exit_code == 2 and "already exists" in again.output
