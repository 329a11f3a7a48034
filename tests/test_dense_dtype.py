"""``output.dtype = "float16"`` (issue 14, item 2): half-size dense fields, the error printed
before any work, a field float16 cannot hold refused before any work."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import relume
from conftest import run_cli, save_scene_capture
from relume.config import Config
from relume.dense_output import float16_error
from relume.errors import ConfigError


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    return save_scene_capture(tmp_path_factory.mktemp("dtype") / "capture", 24, 18, 20)


@pytest.fixture(scope="module")
def dense(capture, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("dense")
    runs = {}
    for dtype in ("float32", "float16"):
        out = root / f"{dtype}.zarr"
        result = run_cli("upsample", capture, "--levels", "1", "--no-priors", "--format", "zarr",
                         "--dtype", dtype, "-o", out)
        assert result.exit_code == 0, result.output
        runs[dtype] = (out, result.output)
    return runs


def test_float16_store_holds_the_float32_field_rounded(dense):
    import zarr

    half = zarr.open_group(str(dense["float16"][0]))["images"]
    full = zarr.open_group(str(dense["float32"][0]))["images"]
    assert (half.dtype, full.dtype) == (np.float16, np.float32)
    np.testing.assert_array_equal(half[...], full[...].astype(np.float16))
    assert relume.load(dense["float16"][0]).images.dtype == np.float32


def test_the_error_is_printed_before_the_work(dense):
    output = dense["float16"][1]
    assert "float16 output: on the measured images a relative error of at most" in output
    assert output.index("float16 output") < output.index("wrote")
    assert "float16 output" not in dense["float32"][1]


def test_float16_exr_folder(capture, tmp_path):
    out = tmp_path / "dense"
    result = run_cli("upsample", capture, "--levels", "1", "--no-priors", "--dtype", "float16",
                     "-o", out)
    assert result.exit_code == 0, result.output
    field = relume.load(out)
    np.testing.assert_array_equal(field.images, field.images.astype(np.float16))


def test_float16_error_and_range():
    values = np.array([1.0, 1.0 + 2.0 ** -12, 1e-6, 3.0])
    relative, absolute = float16_error(values)
    assert 0 < relative <= 2.0 ** -11 and absolute <= 2.0 ** -11
    with pytest.raises(ConfigError, match="65504"):
        float16_error(np.array([40000.0]), headroom=2.0)
    with pytest.raises(ConfigError, match="png16"):
        Config().with_overrides({"output.dtype": "float16", "output.format": "png16"})


def test_float16_error_of_a_capture_decoded_into_a_store(capture, tmp_path):
    """A capture larger than a tile is decoded into a zarr store and read lazily: the float16
    check reads it image by image and finds what it finds in memory (it once failed on the
    store's array, which has no len(), before any 24 MP float16 run could start)."""
    from relume.capture import load_into_store

    stored = load_into_store(capture, tmp_path / "capture.zarr", tile=64)
    assert not isinstance(stored.images, np.ndarray)
    assert float16_error(stored.images) == float16_error(relume.load(capture).images)
