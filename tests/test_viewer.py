"""The viewer's files and its local server, without a browser (issue 15, item 3):
``relume.export.viewer.write_viewer`` / ``serve`` and ``relume view``."""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from relume import relight, synthetic
from relume.cli import main
from relume.config import Config
from relume.errors import OptionError, UserError
from relume.export import export
from relume.export.viewer import (ASSETS, ViewerServer, reduced_envmap, resolve_request,
                                  serve, write_viewer)
from relume.relight import envmap_directions

TINY = Config().with_overrides({"export.resolution": 4, "export.planes": 3})


def tiny_model(width: int = 16, height: int = 12):
    scene = synthetic.default_scene(width, height)
    return relight.fit(synthetic.render_field(scene, synthetic.dome_directions(20)), "linear")


@pytest.fixture(scope="module")
def export_folder(tmp_path_factory) -> Path:
    """An OpenLIME export with its viewer, a secret beside it and links in and out of it."""
    root = tmp_path_factory.mktemp("served")
    folder = root / "export"
    export(tiny_model(), "openlime", folder, TINY)
    (root / "secret.txt").write_text("outside")
    (folder / ".hidden").write_text("hidden")
    (folder / "sub").mkdir()
    (folder / "sub" / "inside.txt").write_text("inside")
    os.symlink(root / "secret.txt", folder / "link_out.txt")
    os.symlink(root, folder / "link_dir")
    os.symlink(folder / "sub" / "inside.txt", folder / "link_in.txt")
    return folder


@pytest.fixture(scope="module")
def server(export_folder):
    with serve(export_folder, echo=None) as running:
        yield running


def raw_get(server: ViewerServer, target: str, host: str | None = None) -> tuple[int, bytes]:
    """GET ``target`` exactly as written (no client-side normalisation of the path)."""
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
    try:
        connection.putrequest("GET", target, skip_host=True)
        connection.putheader("Host", host or f"127.0.0.1:{server.port}")
        connection.endheaders()
        response = connection.getresponse()
        return response.status, response.read()
    finally:
        connection.close()


def test_serves_the_viewer_on_loopback_only(server, export_folder):
    assert server.httpd.server_address[0] == "127.0.0.1"
    assert server.url == f"http://127.0.0.1:{server.port}/"
    with urllib.request.urlopen(server.url, timeout=5) as response:
        assert response.headers["Content-Type"].startswith("text/html")
        assert "default-src 'self'" in response.headers["Content-Security-Policy"]
        assert response.read() == (export_folder / "index.html").read_bytes()
    status, body = raw_get(server, "/viewer.json?cache=1")
    assert status == 200 and json.loads(body)["format"] == "relume-viewer"
    assert raw_get(server, "/link_in.txt") == (200, b"inside")
    assert raw_get(server, "/sub/inside.txt") == (200, b"inside")


@pytest.mark.parametrize("target, status", [
    ("/../secret.txt", 403), ("/%2e%2e/secret.txt", 403), ("/sub/../../secret.txt", 403),
    ("/sub/..%2f..%2fsecret.txt", 403), ("//etc/passwd", 404), ("/./viewer.json", 403),
    ("/sub\\..\\viewer.json", 403), ("/link_out.txt", 403), ("/link_dir/secret.txt", 403),
    ("/.hidden", 404), ("/sub", 404), ("/missing.json", 404), ("/sub/", 404),
    ("http://example.com/viewer.json", 400), ("/%ff", 400),
])
def test_refuses_what_lies_outside_the_folder(server, target, status):
    code, body = raw_get(server, target)
    assert code == status
    assert b"outside" not in body


def test_refuses_other_hosts(server):
    """A page elsewhere that rebinds its DNS name to 127.0.0.1 names its own host."""
    assert raw_get(server, "/viewer.json", host="attacker.example")[0] == 403
    assert raw_get(server, "/viewer.json", host=f"localhost:{server.port}")[0] == 200


def test_resolve_request_maps_the_root_to_index(export_folder):
    status, path = resolve_request(export_folder, "/")
    assert status == 200 and Path(path).name == "index.html"
    # http.server already turns a leading "//" into "/" (hence 404 above); alone it is refused
    assert resolve_request(export_folder, "//etc/passwd") == (403, None)


def test_shuts_down_cleanly(export_folder):
    running = serve(export_folder, echo=None)
    port, thread = running.port, running._thread
    assert raw_get(running, "/index.html")[0] == 200
    running.close()
    assert not thread.is_alive()
    with pytest.raises(OSError):
        http.client.HTTPConnection("127.0.0.1", port, timeout=2).request("GET", "/")


def test_serve_prints_the_url(export_folder):
    lines = []
    with serve(export_folder, echo=lines.append) as running:
        assert running.url in lines[0]


def test_serve_refuses_a_folder_without_viewer(tmp_path):
    with pytest.raises(UserError, match="viewer.json"):
        serve(tmp_path, echo=None)
    with pytest.raises(UserError, match="no such folder"):
        serve(tmp_path / "missing", echo=None)


def test_viewer_json_names_the_layers_and_assets(export_folder):
    config = json.loads((export_folder / "viewer.json").read_text())
    assert config["format"] == "relume-viewer" and config["version"] == 1
    assert (config["width"], config["height"]) == (16, 12)
    assert config["layers"] == [{"name": "linear", "path": "."}]
    assert config["envmap"] is None and config["normals"] is None
    assert config["area"]["spacing_deg"] > 0
    for name in ASSETS:
        assert (export_folder / name).is_file()
    assert not list(export_folder.glob(".*relume-work"))


def test_write_viewer_two_layers_envmap_and_normals(tmp_path):
    model = tiny_model()
    for name in ("superres", "linear"):
        export(model, "openlime", tmp_path / name, TINY, viewer=False)
    normals = tmp_path / "n.png"
    normals.write_bytes((tmp_path / "superres" / "plane_0.jpg").read_bytes())
    normals = normals.rename(tmp_path.parent / f"{tmp_path.name}-normals.jpg")
    env = np.random.default_rng(0).uniform(0, 2, (64, 128, 3))
    write_viewer(tmp_path, ["superres", tmp_path / "linear"], envmap=env, normals=normals,
                 light=(0, 1, 1))
    config = json.loads((tmp_path / "viewer.json").read_text())
    assert [layer["path"] for layer in config["layers"]] == ["superres", "linear"]
    assert config["normals"] == "normals.jpg" and (tmp_path / "normals.jpg").is_file()
    assert config["light"] == pytest.approx([0, 2 ** -0.5, 2 ** -0.5])
    spec = config["envmap"]
    assert (spec["height"], spec["width"]) == (32, 64)
    stored = np.fromfile(tmp_path / spec["path"], dtype="<f4").reshape(32, 64, 3)
    _, solid_in = envmap_directions(64, 128)
    _, solid_out = envmap_directions(32, 64)
    # the reduced map carries the same power
    np.testing.assert_allclose((stored * solid_out[..., None]).sum((0, 1)),
                               (env * solid_in[..., None]).sum((0, 1)), rtol=1e-5)


def test_reduced_envmap_keeps_small_maps():
    env = np.ones((16, 32, 3))
    assert reduced_envmap(env) is env or np.array_equal(reduced_envmap(env), env)


def test_write_viewer_refuses_bad_layers(tmp_path):
    export(tiny_model(), "openlime", tmp_path / "a", TINY, viewer=False)
    export(tiny_model(12, 8), "openlime", tmp_path / "b", TINY, viewer=False)
    (tmp_path / "inner").mkdir()
    with pytest.raises(OptionError, match="inside the export folder"):
        write_viewer(tmp_path / "inner", [tmp_path / "a"])
    with pytest.raises(OptionError, match="differ in size"):
        write_viewer(tmp_path, ["a", "b"])
    with pytest.raises(OptionError, match="one or two"):
        write_viewer(tmp_path, ["a", "a", "a"])
    with pytest.raises(UserError, match="no info.json"):
        write_viewer(tmp_path, ["inner"])
    assert not (tmp_path / "viewer.json").exists()


def test_cli_view_refuses_a_folder_that_is_not_an_export(tmp_path):
    result = CliRunner().invoke(main, ["view", str(tmp_path)])
    assert result.exit_code == 2
    assert "viewer.json" in result.output and "relume export" in result.output


def _default_sigint() -> None:
    """A test run started in the background (``make test &``, a CI runner) ignores SIGINT, and
    so would its children: Python then installs no KeyboardInterrupt handler at all."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@contextlib.contextmanager
def relume_view(*args):
    """``relume view ARGS`` in a subprocess: yields the URL it prints; on leaving, Ctrl-C must
    stop it with exit 130."""
    process = subprocess.Popen([sys.executable, "-m", "relume.cli", "view", *map(str, args)],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                               preexec_fn=_default_sigint)
    try:
        line = process.stdout.readline()
        yield re.search(r"http://127\.0\.0\.1:\d+/", line).group(0)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 130  # generous: CI may be loaded
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_cli_view_serves_until_interrupted(export_folder):
    with relume_view(export_folder) as url:
        with urllib.request.urlopen(url + "viewer.js", timeout=5) as response:
            assert response.read() == (export_folder / "viewer.js").read_bytes()


def test_cli_view_of_a_model_exports_it_first(tmp_path):
    """``relume view MODEL -o WEB --compare linear``: the model's export (with the comparison
    layer) is written to WEB and served."""
    import relume

    capture, model_dir, web = tmp_path / "capture", tmp_path / "model", tmp_path / "web"
    relume.save(synthetic.render_field(synthetic.default_scene(24, 18),
                                       synthetic.dome_directions(20)), capture)
    fitted = CliRunner().invoke(main, ["fit", str(capture), "--levels", "1", "--no-priors",
                                       "-o", str(model_dir)])
    assert fitted.exit_code == 0, fitted.output
    with relume_view(model_dir, "-o", web, "--compare", "linear") as url:
        with urllib.request.urlopen(url + "viewer.json", timeout=5) as response:
            layers = [layer["name"] for layer in json.loads(response.read())["layers"]]
    assert layers == ["superres", "linear"]
    assert (web / "info.json").is_file() and (web / "compare" / "info.json").is_file()


def test_cli_view_of_a_model_fitted_tile_by_tile_exports_it_first(tmp_path):
    """A tiled model (three 64-px tiles, more than the two a process keeps) is exported
    tile-major and served like any other."""
    from conftest import save_scene_capture

    capture = save_scene_capture(tmp_path / "capture", 160, 64, 10)
    model_dir, web = tmp_path / "m.model", tmp_path / "web"
    fitted = CliRunner().invoke(main, ["fit", str(capture), "--levels", "1", "--no-priors",
                                       "--tile-size", "64", "--workers", "1",
                                       "-o", str(model_dir)])
    assert fitted.exit_code == 0, fitted.output
    assert "3 tiles" in fitted.output
    with relume_view(model_dir, "-o", web) as url:
        with urllib.request.urlopen(url + "viewer.json", timeout=5) as response:
            layers = [layer["name"] for layer in json.loads(response.read())["layers"]]
    assert layers == ["superres"]
    info = json.loads((web / "info.json").read_text())
    assert (info["width"], info["height"]) == (160, 64)


def test_cli_view_of_an_export_refuses_model_options(export_folder):
    result = CliRunner().invoke(main, ["view", str(export_folder), "--compare", "linear"])
    assert result.exit_code == 2 and "apply to a MODEL" in result.output
