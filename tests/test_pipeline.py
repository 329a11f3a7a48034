"""``relume upsample`` end to end: outputs, determinism, resume, bounded memory, the bench."""

from __future__ import annotations

import hashlib
import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import relume
from relume.cli import main
from relume.config import DEFAULTS, Config
from relume.errors import CaptureError
from relume.pipeline import predict_superres, synthesise_all, upsample
from relume.synthetic import default_scene, dome_directions, midpoint_directions, render_field


@pytest.fixture(scope="module")
def capture():
    return render_field(default_scene(width=48, height=36), dome_directions(30))


ONE_LEVEL = DEFAULTS.with_overrides({"levels": 1})


def folder_digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def full_run(capture, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "dense"
    upsample(capture, out, ONE_LEVEL, workers=1)
    return out


def test_output_is_a_capture_with_its_description(capture, full_run) -> None:
    dense = relume.load(full_run)
    description = json.loads((full_run / "field.json").read_text())
    assert dense.n == description["counts"]["measured"] + description["counts"]["synthesised"]
    assert description["counts"]["measured"] == capture.n and dense.n > 2 * capture.n
    lights = description["lights"]
    assert [l["measured"] for l in lights[:capture.n]] == [True] * capture.n
    assert lights[capture.n]["name"] == "sr_00001.exr" and not lights[capture.n]["measured"]
    assert description["encoding"] == "linear" and description["input"]["hash"]
    assert "seconds" not in json.dumps(description)  # timings only in the log
    assert 0.0 <= description["highlight_flow_trust"] <= 1.0
    assert 0.0 <= description["sharp_shadow_trust"] <= 1.0
    # the configuration, once, with output.format "auto" as it was resolved: exr for one tile
    assert Config.from_dict(description["config"]) == ONE_LEVEL.for_image(*capture.shape[:2])
    assert description["config"]["output"]["format"] == "exr"
    assert "levels" not in description and "priors" not in description
    assert "execution" not in description["config"]
    np.testing.assert_array_equal(dense.images[:capture.n], capture.images)  # measured kept exactly
    assert np.all(np.isfinite(dense.images)) and dense.images.min() >= 0
    assert not any(p.name.startswith(".") for p in full_run.parent.iterdir())  # work folder gone


def test_rerun_is_byte_identical(capture, full_run, tmp_path: Path) -> None:
    again = tmp_path / "dense"
    upsample(capture, again, ONE_LEVEL, workers=2)
    assert folder_digest(again) == folder_digest(full_run)


@pytest.mark.parametrize("stop", ["segmentation", "maps", "synthesis-partial"])
def test_killed_run_resumes_to_the_same_result(capture, full_run, tmp_path: Path, stop: str) -> None:
    out = tmp_path / "dense"
    upsample(capture, out, ONE_LEVEL, stop_after=stop)
    assert not out.exists()  # nothing half-written where the output goes
    summary = upsample(capture, out, ONE_LEVEL, resume=True)
    assert summary.resumed  # the finished stages were reused
    assert folder_digest(out) == folder_digest(full_run)


def test_resume_refuses_changed_inputs_or_configuration(capture, tmp_path: Path) -> None:
    out = tmp_path / "dense"
    upsample(capture, out, ONE_LEVEL, stop_after="maps")
    with pytest.raises(CaptureError, match="configuration changed"):
        upsample(capture, out, ONE_LEVEL.with_overrides({"shadows.f_lit": 0.8}), resume=True)
    changed = relume.ReflectanceField(capture.images * 1.01, capture.directions, capture.names)
    with pytest.raises(CaptureError, match="input capture changed"):
        upsample(changed, out, ONE_LEVEL, resume=True)


def test_synthesis_streams_images_to_disk(capture, tmp_path: Path) -> None:
    """The dense field never sits in memory: synthesis holds a few images at a time."""
    from relume.segmentation import segment_field
    from relume.upsampling import upsample_maps

    seg = segment_field(capture)
    maps = upsample_maps(capture.directions, seg.lit, seg.highlight, levels=2)
    dense_bytes = len(maps.directions) * capture.images[0].nbytes
    folder = tmp_path / "images"
    folder.mkdir()
    tracemalloc.start()
    synthesise_all(capture, seg, maps, folder, DEFAULTS.with_overrides({"priors.enabled": False}),
                   progress=False)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(list(folder.iterdir())) == len(maps.directions)
    assert peak < 0.25 * dense_bytes, (peak, dense_bytes)


def test_bench_superres_equals_the_full_run(capture, full_run) -> None:
    """The bench synthesises only the dense corners the test lights need: same images."""
    from relume.relight import fit

    queries = midpoint_directions(capture.directions, 5, seed=3)
    predicted, info = predict_superres(capture, queries, config=ONE_LEVEL, workers=1)
    dense = relume.load(full_run)
    expected = fit(dense, "linear").render(queries)
    np.testing.assert_allclose(predicted, expected, rtol=1e-5, atol=1e-6)
    assert 0 <= info["extrapolated_share"] <= 1 and info["synthesised_images"] > 0


def test_upsample_command(capture, tmp_path: Path) -> None:
    relume.save(capture, tmp_path / "capture")
    out = tmp_path / "dense"
    result = CliRunner().invoke(main, ["upsample", str(tmp_path / "capture"), "-o", str(out),
                                       "--levels", "1", "--no-priors", "--format", "png16",
                                       "--workers", "1"])
    assert result.exit_code == 0, result.output
    dense = relume.load(out)
    assert dense.metadata["encoding"] == "srgb" and dense.n > capture.n
    again = CliRunner().invoke(main, ["upsample", str(tmp_path / "capture"), "-o", str(out)])
    assert again.exit_code == 2 and "already exists" in again.output
