"""The evaluation bench, its metrics and the built-in demo, on tiny synthetic captures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import relume
from relume import metrics
from relume.cli import main
from relume.evaluate import evaluate, format_table, highlight_regions, shadow_edge_regions
from relume.synthetic import default_scene, dome_directions, midpoint_directions, path_directions, render_field


@pytest.fixture(scope="module")
def scene_fields():
    scene = default_scene(width=64, height=48)
    train_dirs = dome_directions(60)
    train = render_field(scene, train_dirs)
    test = render_field(scene, midpoint_directions(train_dirs, 8, seed=1))
    return scene, train, test


def test_psnr_and_ssim_definitions() -> None:
    truth = np.full((8, 8, 3), 0.2, np.float32)
    assert metrics.psnr_srgb8(truth, truth) > 99  # identical: floored, finite
    shifted = truth.copy()
    shifted[0, 0, 0] = 0.3
    codes = metrics.to_srgb8(np.stack([truth, shifted])).astype(float)
    mse = np.mean((codes[0] - codes[1]) ** 2)
    assert metrics.psnr_srgb8(shifted, truth) == pytest.approx(10 * np.log10(255 ** 2 / mse))
    assert metrics.psnr_linear(shifted, truth, peak=1.0) == pytest.approx(
        10 * np.log10(1 / np.mean((shifted - truth) ** 2)), rel=1e-6)
    assert metrics.ssim_srgb8(truth, truth) == pytest.approx(1.0)
    assert metrics.flip_ldr(truth, truth) == pytest.approx(0.0, abs=1e-6)


def test_temporal_error_is_zero_for_the_truth_and_penalises_jumps() -> None:
    truth = np.linspace(0, 1, 5)[:, None, None, None] * np.ones((5, 2, 2, 1))
    assert metrics.temporal_error(truth, truth, 1.0) == 0.0
    steps = truth.copy()
    steps[1:3] = steps[0]  # a method that holds, then jumps
    assert metrics.temporal_error(steps, truth, 1.0) > 0.1


def test_bench_reports_every_metric_in_the_documented_shape(scene_fields, tmp_path: Path) -> None:
    _, train, test = scene_fields
    report = evaluate(train, test, ["nearest", "linear", "ptm"], figures=tmp_path)
    for name in ("nearest", "linear", "ptm"):
        result = report["methods"][name]
        for key in ("psnr", "ssim", "psnr_linear", "flip", "psnr_highlights", "psnr_shadow_edges"):
            assert key in result
        assert len(result["per_image"]) == test.n
        assert set(result["per_image"][0]) == {"name", "psnr", "ssim", "psnr_linear", "flip"}
    # blending beats picking the nearest light on in-between directions
    assert report["methods"]["linear"]["psnr"] > report["methods"]["nearest"]["psnr"]
    assert (tmp_path / "error_maps.png").stat().st_size > 10_000
    assert "linear" in format_table(report)
    json.dumps(report)  # serialisable


def test_region_masks_are_where_they_should_be(scene_fields) -> None:
    scene, train, test = scene_fields
    from relume.synthetic import render

    truth = render(scene, test.directions)
    from relume.color import luminance

    highlights = highlight_regions(test.images, train)
    # the near-mirror's highlights are inside (on the glossy spheres the broad lobe lifts P too)
    mirror = truth.surface_id == scene.sphere_index("mirror")
    strong = (luminance(truth.specular) > 1.0) & mirror[None]
    assert strong.any() and highlights[strong].mean() > 0.9
    assert highlights.mean() < 0.05
    edges = shadow_edge_regions(train, test.directions)
    # shadow boundaries are inside, and far more often than other pixels (at 64x48 the 3 px
    # dilation covers much of the image)
    assert edges[truth.penumbra].mean() > 0.9
    assert edges[truth.penumbra].mean() > edges[~truth.penumbra].mean() + 0.25


def test_empty_region_is_null(scene_fields) -> None:
    _, train, test = scene_fields
    flat = relume.ReflectanceField(np.full_like(train.images, 0.3), train.directions, train.names)
    flat_test = relume.ReflectanceField(np.full_like(test.images, 0.3), test.directions, test.names)
    report = evaluate(flat, flat_test, ["linear"])
    assert report["methods"]["linear"]["psnr_highlights"] is None
    assert report["methods"]["linear"]["psnr_shadow_edges"] is None


def test_path_reports_temporal_error(scene_fields) -> None:
    scene, train, _ = scene_fields
    path = render_field(scene, path_directions([0.8, 0.0, 0.6], [-0.8, 0.0, 0.6], 12))
    report = evaluate(train, path, ["nearest", "linear"], path=True)
    nearest, linear = (report["methods"][m]["temporal_error"] for m in ("nearest", "linear"))
    assert linear < nearest  # nearest jumps between lights


def test_evaluate_cli_with_holdout_writes_json(tmp_path: Path, scene_fields) -> None:
    _, train, _ = scene_fields
    relume.save(train, tmp_path / "capture")
    out = tmp_path / "r.json"
    result = CliRunner().invoke(main, ["evaluate", str(tmp_path / "capture"), "--holdout", "5",
                                       "--methods", "nearest,linear", "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["test"]["count"] == 12 and report["test"]["train_count"] == 48
    assert "PSNR" in result.output


def test_holdout_split_by_index() -> None:
    field = relume.ReflectanceField(np.zeros((10, 2, 2, 1), np.float32), dome_directions(10),
                                    [str(i) for i in range(10)])
    train, test = field.holdout(4)
    assert test.names == ["0", "4", "8"] and len(train.names) == 7


def test_relight_cli_point_area_and_envmap(tmp_path: Path, scene_fields) -> None:
    from relume.imageio import read_image, write_image

    _, train, _ = scene_fields
    relume.save(train, tmp_path / "capture")
    env = np.ones((16, 32, 3), np.float32)
    write_image(tmp_path / "env.exr", env)
    for extra, name in (([], "point.exr"), (["--area-radius", "10"], "area.exr"),
                        (["--envmap", str(tmp_path / "env.exr"), "--rotate", "30"], "env_out.exr")):
        result = CliRunner().invoke(main, ["relight", str(tmp_path / "capture"), "--light", "0.3,0.2,0.9",
                                           *extra, "-o", str(tmp_path / name)])
        assert result.exit_code == 0, result.output
        image, _ = read_image(tmp_path / name)
        assert image.shape == train.shape and np.all(np.isfinite(image)) and image.max() > 0
        assert json.loads((tmp_path / name).with_suffix(".json").read_text())["command"] == "relight"


def test_demo_writes_its_outputs(tmp_path: Path) -> None:
    import imageio_ffmpeg
    from PIL import Image

    from relume.demo import run_demo

    out = tmp_path / "demo"
    report = run_demo(out, lights=30, test_lights=4, width=40, height=30, levels=1,
                      sweep_frames=4, methods=("superres", "linear"), echo=lambda _: None)
    assert list(report["methods"]) == ["superres", "linear"]
    assert set(json.loads((out / "results.json").read_text())["methods"]) == {"superres", "linear"}
    assert report["methods"]["superres"]["fit_seconds"] > 0
    for name in ("comparison.png", "error_maps.png", "table.txt", "directions.png", "config.json",
                 "sweep.mp4", "sweep.gif"):
        assert (out / name).is_file(), name
    assert "superres" in (out / "table.txt").read_text()
    frames = imageio_ffmpeg.read_frames(str(out / "sweep.mp4"))
    assert next(frames)["size"] == (3 * 40, 30)   # superres | linear | ground truth
    assert sum(1 for _ in frames) == 4
    with Image.open(out / "sweep.gif") as gif:
        assert gif.size == (3 * 40, 30)
    assert relume.load(out / "capture").n == 30


def test_worst_window_counts_only_the_region() -> None:
    from relume.demo import worst_window

    errors = np.zeros((3, 20, 30))
    region = np.zeros((3, 20, 30), bool)
    errors[0, 2:6, 3:7] = 100.0          # large, but outside the region
    errors[2, 12:16, 20:24] = 10.0       # smaller, inside it
    region[2, 10:18, 18:26] = True
    assert worst_window(errors, region, 4) == (2, 12, 20)
    errors[2, 17:20, 27:30] = 50.0       # at the corner: windows stay inside the image
    region[2, 17:20, 27:30] = True
    light, top, left = worst_window(errors, region, 4)
    assert light == 2 and top + 4 <= 20 and left + 4 <= 30 and (top, left) == (16, 26)
