"""The configuration: checked on construction, read from files with clear errors, serialised
and read back exactly, the single source of every default, and covered by the resume hash."""

from __future__ import annotations

import inspect
import json
import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from relume.config import DEFAULTS, Config, FlowConfig
from relume.errors import CaptureError, ConfigError


# ---------------------------------------------------------------------------------------------
# Checks on construction
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("values, message", [
    ({"levels": -1}, r"levels = -1 .* in \[0, 4\]"),
    ({"levels": 1.5}, r"levels = 1\.5 .* an integer"),
    ({"seed": True}, r"seed = True .* an integer"),
    ({"segmentation": {"f_highlight": math.nan}}, r"segmentation\.f_highlight = nan .* finite .*> 0"),
    ({"segmentation": {"f_highlight": -3.0}}, r"segmentation\.f_highlight = -3\.0 .*> 0"),
    ({"shadows": {"cosine_prior": "false"}}, r"shadows\.cosine_prior = 'false' .* true or false"),
    ({"priors": {"enabled": 0}}, r"priors\.enabled = 0 .* true or false"),
    ({"hole_filling": {"radius": "3"}}, r"hole_filling\.radius = '3' .* an integer"),
    ({"flow": {"presmooth": math.inf}}, r"flow\.presmooth = inf .* finite"),
    ({"flow": {"compression": "gamma"}}, r"flow\.compression = 'gamma' .* 'log', 'clamp'"),
    ({"synthesis": {"sharp_trust_t_range": [0.7, 0.3]}}, r"sharp_trust_t_range .* increasing"),
    ({"synthesis": {"sharp_trust_t_range": [0.4]}}, r"sharp_trust_t_range .* a list of 2"),
    ({"output": {"format": "tiff"}}, r"output\.format = 'tiff' .* 'exr', 'png16', 'zarr'"),
    ({"execution": {"workers": -2}}, r"execution\.workers = -2 .*>= 0"),
])
def test_invalid_values_are_refused_naming_key_value_and_range(values, message) -> None:
    with pytest.raises(ConfigError, match=message):
        Config.from_dict(values)


def test_sections_check_themselves_when_made_directly() -> None:
    with pytest.raises(ConfigError, match=r"flow\.presmooth = -1"):
        FlowConfig(presmooth=-1)
    with pytest.raises(ConfigError, match=r"^levels = -1"):
        Config(levels=-1)          # the old silent "no subdivision"


def test_optional_settings_take_null_and_numbers_become_floats() -> None:
    config = Config.from_dict({"segmentation": {"saturation": None, "f_highlight": 4},
                               "synthesis": {"bandwidth": None}})
    assert config.segmentation.saturation is None and config.synthesis.bandwidth is None
    assert type(config.segmentation.f_highlight) is float


def test_unknown_keys_are_refused_with_the_valid_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown .* colour.*valid keys in the configuration: "
                                          r"levels, seed, segmentation"):
        Config.from_dict({"colour": 1})
    with pytest.raises(ConfigError, match=r"unknown .* flow\.presmoth.*valid keys in flow: "
                                          r".*presmooth"):
        Config.from_dict({"flow": {"presmoth": 2.0}})
    with pytest.raises(ConfigError, match=r"shadow_blur_neighbours is now "
                                          r"synthesis\.shadow_blur_neighbours"):
        Config.from_dict({"shadow_blur_neighbours": 12})   # a flat key of the old format
    with pytest.raises(ConfigError, match=r"segmentation must be a JSON object"):
        Config.from_dict({"segmentation": 3})


# ---------------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------------

MODIFIED = {"levels": 1, "seed": 7, "segmentation": {"f_highlight": 4.0, "saturation": None},
            "flow": {"presmooth": 2.5, "trust_t_range": [0.3, 0.7], "channel": "luminance"},
            "priors": {"enabled": False, "search_radius": 9},
            "output": {"format": "png16"}, "execution": {"backend": "serial", "workers": 3}}


@pytest.mark.parametrize("config", [Config(), Config.from_dict(MODIFIED)],
                         ids=["default", "modified"])
def test_json_round_trip(config: Config, tmp_path: Path) -> None:
    assert Config.from_dict(json.loads(config.to_json())) == config
    assert Config.from_dict(config.to_dict()) == config
    (tmp_path / "config.json").write_text(config.to_json())
    assert Config.from_file(tmp_path / "config.json") == config


def test_modified_values_arrive_where_they_belong() -> None:
    config = Config.from_dict(MODIFIED)
    assert config.flow.trust_t_range == (0.3, 0.7) and config.flow.presmooth == 2.5
    assert config.segmentation.reference_quantile == DEFAULTS.segmentation.reference_quantile
    assert config != DEFAULTS


def test_file_errors_name_the_file_and_line(tmp_path: Path) -> None:
    broken = tmp_path / "broken.json"
    broken.write_text('{\n  "levels": 1,\n  "seed": 0,,\n}\n')
    with pytest.raises(ConfigError, match=r"broken\.json, line 3, column \d+: not valid JSON"):
        Config.from_file(broken)
    bad_value = tmp_path / "bad.json"
    bad_value.write_text('{"shadows": {"f_lit": NaN}}')
    with pytest.raises(ConfigError, match=r"bad\.json: shadows\.f_lit = nan"):
        Config.from_file(bad_value)
    twice = tmp_path / "twice.json"
    twice.write_text('{"levels": 1, "levels": 2}')
    with pytest.raises(ConfigError, match=r"twice\.json: key\(s\) levels given twice"):
        Config.from_file(twice)
    with pytest.raises(ConfigError, match=r"missing\.json: cannot read"):
        Config.from_file(tmp_path / "missing.json")


def test_overrides_by_dotted_key_are_checked() -> None:
    config = DEFAULTS.with_overrides({"levels": 1, "priors.enabled": False,
                                      "flow.presmooth": 3.0})
    assert (config.levels, config.priors.enabled, config.flow.presmooth) == (1, False, 3.0)
    assert config.shadows == DEFAULTS.shadows and DEFAULTS.levels == 2   # a copy
    with pytest.raises(ConfigError, match=r"priors\.enabled = 'no'"):
        DEFAULTS.with_overrides({"priors.enabled": "no"})
    with pytest.raises(ConfigError, match=r"unknown configuration key 'priors'"):
        DEFAULTS.with_overrides({"priors": False})
    with pytest.raises(ConfigError, match=r"unknown configuration key 'flow\.speed'"):
        DEFAULTS.with_overrides({"flow.speed": 1})


# ---------------------------------------------------------------------------------------------
# One source of every default
# ---------------------------------------------------------------------------------------------

def _default(function, name):
    return inspect.signature(function).parameters[name].default


def test_function_defaults_are_the_configuration_defaults() -> None:
    from relume import (blurred_shadows, flow, inpaint, levelset, priors, reconstruction,
                        segmentation, shfit, upsampling, validation)

    d = DEFAULTS
    expected = [
        (segmentation.reference_image, "quantile", d.segmentation.reference_quantile),
        (segmentation.highlight_masks, "f_highlight", d.segmentation.f_highlight),
        (segmentation.highlight_masks, "dilation", d.segmentation.highlight_dilation),
        (segmentation.shadow_maps, "f_lit", d.shadows.f_lit),
        (segmentation.shadow_maps, "level_factor", d.shadows.level_factor),
        (segmentation.exemplar_neighbours, "most", d.hole_filling.exemplar_images),
        (inpaint.fill_holes, "radius", d.hole_filling.radius),
        (inpaint.fill_holes, "sigma_percentile", d.hole_filling.sigma_percentile),
        (levelset.blend_shadow_maps, "presmooth_sigma", d.level_sets.presmooth_sigma),
        (levelset.blend_shadow_maps, "max_iterations", d.level_sets.max_iterations),
        (upsampling.upsample_maps, "levels", d.levels),
        (validation.highlight_flow_trust, "margin", d.flow.trust_margin),
        (blurred_shadows.blur_neighbours, "neighbours", d.synthesis.shadow_blur_neighbours),
        (blurred_shadows.measured_blurred_shadows, "neighbours", d.synthesis.shadow_blur_neighbours),
        (reconstruction.reconstruct, "robust", d.synthesis.robust),
        (shfit.sh_extrapolate, "tukey_c", d.synthesis.tukey_c),
        (validation.sharp_shadow_trust, "margin", d.synthesis.sharp_trust_margin),
        (priors.regularise, "sigma_percentile", d.priors.sigma_percentile),
        (priors.prior_sources, "count", d.priors.sources),
    ]
    for function, name, value in expected:
        assert _default(function, name) == value, (function.__name__, name)
    assert flow.FlowParameters is FlowConfig and flow.FlowParameters() == d.flow
    assert d.synthesis.shadow_blur_neighbours == 10 and d.segmentation.f_highlight == 3.0


def test_the_pipeline_passes_the_configured_values(monkeypatch) -> None:
    """A configured value reaches the function, not its default."""
    from relume import segmentation
    from relume.synthetic import default_scene, dome_directions, render_field

    seen = {}

    def spy(name, original):
        def wrapper(*args, **kwargs):
            seen[name] = inspect.signature(original).bind(*args, **kwargs).arguments
            return original(*args, **kwargs)
        return wrapper

    for name in ("highlight_masks", "shadow_maps", "separate_highlights"):
        monkeypatch.setattr(segmentation, name, spy(name, getattr(segmentation, name)))
    field = render_field(default_scene(width=24, height=18), dome_directions(12))
    config = DEFAULTS.with_overrides({"segmentation.highlight_p_floor": 0.02,
                                      "shadows.presmooth_sigma": 0.5,
                                      "hole_filling.locality": 0.5})
    segmentation.segment_field(field, config)
    assert seen["highlight_masks"]["p_floor"] == 0.02
    assert seen["shadow_maps"]["presmooth_sigma"] == 0.5
    assert seen["separate_highlights"]["fill_options"]["locality"] == 0.5


def test_the_evaluation_protocol_does_not_follow_the_configuration(monkeypatch) -> None:
    """The region masks are the bench's, fixed: never the method's (configurable) settings."""
    from relume import evaluate, segmentation
    from relume.synthetic import default_scene, dome_directions, render_field

    source = inspect.getsource(evaluate)
    assert "PROTOCOL_F_HIGHLIGHT = 3.0" in source and "PROTOCOL_F_LIT = 0.75" in source
    assert "PROTOCOL_REFERENCE_QUANTILE = 0.9" in source
    assert _default(evaluate.highlight_regions, "f_highlight") is evaluate.PROTOCOL_F_HIGHLIGHT
    assert _default(evaluate.shadow_edge_regions, "f_lit") is evaluate.PROTOCOL_F_LIT
    quantiles = []
    original = segmentation.reference_image

    def reference_image(images, quantile=None, **kwargs):
        quantiles.append(quantile)
        return original(images, quantile, **kwargs)

    monkeypatch.setattr(segmentation, "reference_image", reference_image)
    train = render_field(default_scene(width=16, height=12), dome_directions(10))
    evaluate.highlight_regions(train.images, train)
    assert quantiles == [evaluate.PROTOCOL_REFERENCE_QUANTILE]


# ---------------------------------------------------------------------------------------------
# The resume hash and the method version
# ---------------------------------------------------------------------------------------------

def test_the_hash_covers_everything_but_the_execution_section() -> None:
    from relume.workfolder import config_hash

    base = config_hash(DEFAULTS)
    assert config_hash(DEFAULTS.with_overrides({"execution.workers": 7,
                                                "execution.backend": "serial"})) == base
    for key, value in [("flow.presmooth", 3.0), ("levels", 1), ("priors.enabled", False),
                       ("output.format", "png16"), ("level_sets.dt", 0.25),
                       ("synthesis.tukey_c", 4.0)]:
        assert config_hash(DEFAULTS.with_overrides({key: value})) != base, key


@pytest.fixture(scope="module")
def small_capture():
    from relume.synthetic import default_scene, dome_directions, render_field

    return render_field(default_scene(width=32, height=24), dome_directions(16))


def _interrupted(capture, out: Path, config: Config = DEFAULTS) -> None:
    from relume.pipeline import upsample

    upsample(capture, out, config, workers=1, stop_after="segmentation")


def test_resume_refuses_a_changed_setting_deep_in_a_section(small_capture, tmp_path) -> None:
    from relume.pipeline import upsample

    out = tmp_path / "dense"
    _interrupted(small_capture, out)
    with pytest.raises(CaptureError, match="configuration changed"):
        upsample(small_capture, out, DEFAULTS.with_overrides({"flow.presmooth": 3.0}),
                 resume=True, stop_after="segmentation")


def test_resume_accepts_another_worker_count(small_capture, tmp_path) -> None:
    from relume.pipeline import upsample

    out = tmp_path / "dense"
    _interrupted(small_capture, out)
    summary = upsample(small_capture, out, DEFAULTS.with_overrides({"execution.workers": 2}),
                       resume=True, stop_after="segmentation")
    assert summary.resumed == ["segmentation"]


def test_resume_refuses_another_method_version(small_capture, tmp_path, monkeypatch) -> None:
    from relume import pipeline, workfolder

    out = tmp_path / "dense"
    _interrupted(small_capture, out)
    monkeypatch.setattr(workfolder, "METHOD_VERSION", workfolder.METHOD_VERSION + 1)
    with pytest.raises(CaptureError, match=r"relume-work: cannot resume: .* method version "
                                           r"\d+, this is version \d+(.|\n)*without --resume"):
        pipeline.upsample(small_capture, out, resume=True, stop_after="segmentation")


def test_resume_refuses_an_unreadable_state(small_capture, tmp_path) -> None:
    from relume.pipeline import upsample
    from relume.workfolder import WorkFolder

    out = tmp_path / "dense"
    _interrupted(small_capture, out)
    state = WorkFolder.for_output(out).path / "state.json"
    state.write_text("{ truncated")
    with pytest.raises(CaptureError, match=r"state\.json: cannot resume: .* cannot be read"):
        upsample(small_capture, out, resume=True, stop_after="segmentation")


# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------

def test_cli_config_errors_exit_2_naming_the_file(tmp_path: Path) -> None:
    from relume.cli import main

    bad = tmp_path / "settings.json"
    bad.write_text('{"priors": {"enabled": "false"}}')
    result = CliRunner().invoke(main, ["upsample", str(tmp_path / "capture"), "-o",
                                       str(tmp_path / "out"), "--config", str(bad)])
    assert result.exit_code == 2, result.output
    assert "settings.json: priors.enabled = 'false'" in result.output


def test_cli_options_override_only_what_they_name() -> None:
    from relume.cli import upsample_overrides

    assert upsample_overrides(None, False, None) == {}     # the file's format and levels stay
    assert upsample_overrides(1, True, "zarr") == {"levels": 1, "priors.enabled": False,
                                                   "output.format": "zarr"}
