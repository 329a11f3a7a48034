"""The superres method as a model (issue 11): fit once, render any light, on disk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import relume
from relume import relight
from relume.cli import main
from relume.config import DEFAULTS
from relume.errors import CaptureError, ModelError
from relume.model import MODEL_FORMAT_VERSION, UNTILED_FORMAT_VERSION, SuperresModel, load_model
from relume.pipeline import upsample
from relume.synthetic import default_scene, dome_directions, render_field

CONFIG = DEFAULTS.with_overrides({"levels": 1, "execution.workers": 1,
                                  "execution.cache_images": 6, "mixing.superres": True})


@pytest.fixture(scope="module")
def capture():
    return render_field(default_scene(width=40, height=30), dome_directions(24))


@pytest.fixture(scope="module")
def model(capture):
    return relume.fit(capture, "superres", config=CONFIG)


@pytest.fixture(scope="module")
def queries():
    rng = np.random.default_rng(5)
    q = rng.normal(size=(6, 3))
    q[:, 2] = np.abs(q[:, 2]) + 0.3
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def dense(capture, tmp_path_factory):
    out = tmp_path_factory.mktemp("dense") / "dense"
    upsample(capture, out, CONFIG, workers=1)
    return relume.load(out)


def test_render_equals_the_written_dense_field_relit_linearly(model, dense, queries) -> None:
    expected = relight.fit(dense, "linear").render(queries)
    np.testing.assert_allclose(model.render(queries), expected, rtol=0, atol=1e-5)
    envmap = np.random.default_rng(1).uniform(0, 1, (8, 16, 3))
    np.testing.assert_allclose(relight.render_envmap(model, envmap),
                               relight.render_envmap(relight.fit(dense, "linear"), envmap),
                               rtol=1e-4, atol=1e-5)


def test_layers_add_up_to_the_image(model, queries) -> None:
    layers = model.render(queries[0], layers=True)
    image = model.render(queries[0])
    np.testing.assert_array_equal(layers.image, image)
    np.testing.assert_allclose(layers.diffuse + layers.highlight, layers.paper, atol=1e-5)
    assert set(layers.mixing_weights) == {"linear", "guided", "rbf"}  # the paper takes linear's slot
    total = sum(layers.mixing_weights.values())
    np.testing.assert_allclose(total, 1.0, atol=1e-5)
    paper_only = SuperresModel(CONFIG.with_overrides({"mixing.superres": False})).set_fitted(
        model.measured_field(), model.diffuse, model.maps)
    alone = paper_only.render(queries[0], layers=True)
    np.testing.assert_allclose(alone.image, alone.diffuse + alone.highlight, atol=1e-5)
    np.testing.assert_allclose(alone.image, layers.paper, atol=1e-6)
    assert alone.mixing_weights is None
    assert layers.sbar.shape == image.shape[:2] and 0 <= layers.sbar.min() <= layers.sbar.max() <= 1
    assert len(layers.corners) == len(layers.weights) >= 1
    assert np.isclose(layers.weights.sum(), 1.0)
    assert np.any(layers.lit != layers.shadowed)  # the hypotheses differ somewhere


def test_the_cache_is_bounded_and_a_hit_is_the_same_array(capture, model, queries) -> None:
    fresh = SuperresModel(CONFIG).set_fitted(capture, model.diffuse, model.maps,
                                             mixer=model.mixer)
    synthesised = list(range(fresh.n_measured, fresh.k))
    for k, _ in fresh.iter_dense_images(synthesised[:20]):
        assert len(fresh.cached()) <= fresh.cache_size == 6
    assert fresh.cached() == synthesised[14:20]
    first = fresh.dense_images([synthesised[19]])[synthesised[19]]
    again = fresh.dense_images([synthesised[19]])[synthesised[19]]
    assert again is first and not first.flags.writeable
    np.testing.assert_array_equal(fresh.render(queries), model.render(queries))


def test_save_and_load_render_the_same_bytes(model, queries, tmp_path: Path) -> None:
    path = model.save(tmp_path / "icon.model")
    manifest = json.loads((path / "model.json").read_text())
    assert manifest["format_version"] == UNTILED_FORMAT_VERSION and manifest["input"]["hash"]
    assert "execution" not in manifest["config"]
    loaded = load_model(path)
    assert loaded.render(queries).tobytes() == model.render(queries).tobytes()


def _edited_copy(model, tmp_path: Path, change) -> Path:
    path = model.save(tmp_path / "edited.model")
    manifest = json.loads((path / "model.json").read_text())
    change(manifest)
    (path / "model.json").write_text(json.dumps(manifest))
    return path


def test_the_manifest_refuses_a_newer_format_and_a_bad_name(model, tmp_path: Path) -> None:
    newer = _edited_copy(model, tmp_path / "a",
                         lambda m: m.update(format_version=MODEL_FORMAT_VERSION + 1))
    with pytest.raises(ModelError, match="newer relume"):
        load_model(newer)
    bad = _edited_copy(model, tmp_path / "b", lambda m: m["names"].__setitem__(0, "../x.png"))
    with pytest.raises(CaptureError, match=r"\.\."):
        load_model(bad)
    with pytest.raises(ModelError, match="not a relume model"):
        load_model(tmp_path)


def test_fit_and_relight_a_model_through_the_cli(capture, model, tmp_path: Path) -> None:
    relume.save(capture, tmp_path / "capture", format="exr")
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"levels": 1, "mixing": {"superres": True}}))
    fitted = CliRunner().invoke(main, ["fit", str(tmp_path / "capture"), "-o",
                                       str(tmp_path / "m"), "--config", str(config),
                                       "--workers", "1"])
    assert fitted.exit_code == 0, fitted.output
    light = [0.3, 0.2, 0.93]
    out = tmp_path / "relit.exr"
    result = CliRunner().invoke(main, ["relight", str(tmp_path / "m"), "--light", "0.3,0.2,0.93",
                                       "-o", str(out)])
    assert result.exit_code == 0, result.output
    image = relume.imageio.read_image(out)[0]
    np.testing.assert_allclose(image, model.render(light), atol=1e-5)
    wrong = CliRunner().invoke(main, ["relight", str(tmp_path / "m"), "--method", "ptm",
                                      "-o", str(tmp_path / "x.exr")])
    assert wrong.exit_code == 2 and "superres model" in wrong.output


def test_relight_a_capture_with_superres_fits_on_the_fly(capture, model, tmp_path: Path) -> None:
    relume.save(capture, tmp_path / "capture", format="exr")
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"levels": 1, "execution": {"workers": 1},
                                  "mixing": {"superres": True}}))
    out = tmp_path / "relit.exr"
    result = CliRunner().invoke(main, ["relight", str(tmp_path / "capture"), "--method",
                                       "superres", "--config", str(config), "--light",
                                       "0.3,0.2,0.93", "-o", str(out)])
    assert result.exit_code == 0, result.output
    np.testing.assert_allclose(relume.imageio.read_image(out)[0], model.render([0.3, 0.2, 0.93]),
                               atol=1e-5)


def test_upsample_from_a_model_writes_the_same_dense_field(capture, model, tmp_path: Path) -> None:
    from relume.pipeline import upsample_model

    from_capture, from_model = tmp_path / "a", tmp_path / "b"
    upsample(capture, from_capture, CONFIG, workers=1)
    upsample_model(load_model(model.save(tmp_path / "m")), from_model, workers=1)
    files = sorted(p.name for p in from_capture.iterdir())
    assert files == sorted(p.name for p in from_model.iterdir())
    for name in files:
        assert (from_capture / name).read_bytes() == (from_model / name).read_bytes(), name


def test_guided_at_the_query_direction_is_a_switch_equal_at_dense_directions(model,
                                                                              queries) -> None:
    at_query = model.with_config(CONFIG.with_overrides({"mixing.query_direction": True}))
    assert at_query.mixer is model.mixer                     # no refit for this switch
    dense = model.directions[model.n_measured:model.n_measured + 3]
    np.testing.assert_allclose(at_query.render(dense), model.render(dense), atol=1e-5)
    assert np.abs(at_query.render(queries) - model.render(queries)).max() > 1e-4


def test_a_window_of_a_pixelwise_model_synthesises_the_same_numbers(capture, queries) -> None:
    config = CONFIG.with_overrides({"priors.enabled": False, "mixing.superres": False})
    full = relume.fit(capture, "superres", config=config)
    rows, cols = slice(6, 23), slice(9, 31)
    part = full.window(rows, cols)
    assert part.shape == (17, 22, 3) and full.shape == (30, 40, 3)
    dense = range(full.n_measured, full.k)
    for k, image in part.iter_dense_images(dense):
        np.testing.assert_array_equal(image, full.dense_images([k])[k][rows, cols])
    extrapolated = [part.shares[k][0] for k in dense]
    assert max(extrapolated) > 0.05     # the SH fit ran inside the window
    np.testing.assert_array_equal(part.render(queries), full.render(queries)[:, rows, cols])
    assert part.origin == (6, 9)
    # every s-th pixel (an export's PCA pixels), and a strided window of a window
    rows, cols = slice(1, 29, 3), slice(2, 40, 4)
    strided = full.window(rows, cols)
    assert strided.shape == (10, 10, 3)
    np.testing.assert_array_equal(strided.render(queries),
                                  full.render(queries)[:, rows, cols])
    nested = part.window(slice(1, 17, 2), slice(0, 22, 3))
    np.testing.assert_array_equal(nested.render(queries),
                                  full.render(queries)[:, 7:23:2, 9:31:3])
    with pytest.raises(ModelError, match="no priors, no mixer"):
        relume.fit(capture, "superres", config=CONFIG).window(rows, cols)
