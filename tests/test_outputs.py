"""Outputs never touch inputs, stored names are data, outputs survive crashes, runs recover
(issue 12, points 1, 2, 5 and 6).

Every refusal is exit 2 before any work, and every input file is byte-identical afterwards;
nothing is written outside the output and its work folder ``.NAME.relume-work``, and none of
the work folder remains after a success or a clean failure. The recoveries run ``relume
upsample`` as a subprocess on a tiny capture and kill it with SIGKILL at each stage, detected
from the work folder's ``state.json``."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import relume
from relume.cli import EXIT_BAD_INPUT, main
from relume.errors import CaptureError, OutputError
from relume.imageio import atomic_path, write_image
from relume.outputs import check_outputs, work_folder
from relume.synthetic import default_scene, dome_directions, render_field

RELUME = [sys.executable, "-m", "relume.cli"]
TINY_UPSAMPLE = ["--levels", "1", "--no-priors", "--workers", "1"]


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def tree(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` (hidden ones included) with the hash of its bytes."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def hidden(folder: Path) -> list[str]:
    """Work folders and temporary files below ``folder`` (their names start with a dot)."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob(".*"))


def assert_refused(result, *fragments: str) -> None:
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    assert "error:" in result.output and "fix:" in result.output, result.output
    for fragment in fragments:
        assert fragment in result.output, f"{fragment!r} not in {result.output!r}"


# ---------------------------------------------------------------------------------------------
# 1. Outputs never touch inputs
# ---------------------------------------------------------------------------------------------

OVERLAP_CASES = {  # (capture, tmp) -> the arguments of a command whose output is, contains or
    # lies inside an input, and what its message must say
    "segment onto the capture": lambda cap, tmp: (
        ["segment", cap, "-o", cap, "--overwrite"], ["is the input capture"]),
    "output inside the capture": lambda cap, tmp: (
        ["upsample", cap, "-o", cap / "dense", "--overwrite"], ["lies inside the input capture"]),
    "output contains the capture": lambda cap, tmp: (
        ["convert", cap, tmp, "--overwrite"], ["contains the input SOURCE"]),
    "symlink to the capture": lambda cap, tmp: (
        ["segment", cap, "-o", tmp / "link", "--overwrite"], ["is the input capture"]),
    "relight onto a photograph": lambda cap, tmp: (
        ["relight", cap, "-o", cap / "image01.png", "--overwrite"],
        ["image01.png", "lies inside the input capture"]),
    "evaluate onto the light file": lambda cap, tmp: (
        ["evaluate", cap, "--holdout", "3", "--json", cap / "dirs.lp", "--overwrite"],
        ["dirs.lp", "lies inside the input capture"]),
    "config as the output": lambda cap, tmp: (
        ["segment", cap, "--config", tmp / "config.json", "-o", tmp / "config.json",
         "--overwrite"], ["is the input --config"]),
    "light file stands for its folder": lambda cap, tmp: (
        ["segment", cap / "dirs.lp", "-o", cap / "seg"], ["lies inside the input capture"]),
    "input inside the work folder": lambda cap, tmp: (
        ["convert", tmp / ".out.relume-work" / "cap", tmp / "out"],
        ["its work folder", "contains the input"]),
    "envmap as the output": lambda cap, tmp: (
        ["relight", cap, "--envmap", tmp / "sky.exr", "-o", tmp / "sky.exr", "--overwrite"],
        ["is the input --envmap"]),
}


@pytest.mark.parametrize("case", list(OVERLAP_CASES))
def test_outputs_never_touch_inputs(case: str, rti_folder: Path, tmp_path: Path,
                                    monkeypatch) -> None:
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "link").symlink_to(rti_folder)
    write_image(tmp_path / "sky.exr", np.ones((4, 8, 3), np.float32))
    if case == "input inside the work folder":
        shutil.copytree(rti_folder, tmp_path / ".out.relume-work" / "cap")
    args, fragments = OVERLAP_CASES[case](rti_folder, tmp_path)
    before = tree(tmp_path)
    monkeypatch.setattr("relume.cli._load", lambda *a, **k: pytest.fail("loaded the capture"))
    assert_refused(run_cli(*args), *fragments)
    assert tree(tmp_path) == before  # every input byte-identical, nothing written


def test_outputs_beside_the_inputs_are_fine(rti_folder: Path, tmp_path: Path) -> None:
    check_outputs(folders=[tmp_path / "seg"], files=[tmp_path / "seg.json"],
                  inputs={"capture": rti_folder, "--config": None})
    with pytest.raises(OutputError, match="is the input capture"):
        check_outputs(folders=[rti_folder], inputs={"capture": rti_folder}, overwrite=True)


def test_a_symlinked_image_is_an_input_where_it_points(rti_folder: Path, tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (rti_folder / "image09.png").rename(elsewhere / "photo.png")
    (rti_folder / "image09.png").symlink_to(elsewhere / "photo.png")
    with pytest.raises(OutputError, match="contains the input capture"):
        check_outputs(folders=[elsewhere], inputs={"capture": rti_folder}, overwrite=True)


# ---------------------------------------------------------------------------------------------
# Writability and free space, before any work
# ---------------------------------------------------------------------------------------------

REFUSE_BEFORE_LOADING = ("import sys, os, relume.cli as cli\n"
                         "{patch}"
                         "cli._load = lambda *a, **k: sys.exit(99)\n"
                         "sys.argv = ['relume'] + sys.argv[1:]\n"
                         "cli.main()\n")


def _read_only_mount_works(folder: Path) -> bool:
    if shutil.which("unshare") is None or os.geteuid() != 0:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", f"mount --bind {folder} {folder} && "
                            f"mount -o remount,bind,ro {folder}"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.parametrize("trust_access", [False, True], ids=["as-users-see-it", "probe-only"])
def test_read_only_folder_is_refused_before_any_work(rti_folder: Path, tmp_path: Path,
                                                     trust_access: bool) -> None:
    """A read-only bind mount (root writes into read-only folders, not onto read-only mounts).
    ``probe-only`` makes ``os.access`` say yes, as it does over some network file systems, so
    that only the write probe can tell."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if not _read_only_mount_works(ro):
        pytest.skip("needs root and 'unshare -m' to make a read-only bind mount")
    patch = "os.access = lambda *a, **k: True\n" if trust_access else ""
    code = REFUSE_BEFORE_LOADING.format(patch=patch)
    command = (f"mount --bind {ro} {ro} && mount -o remount,bind,ro {ro} && exec "
               f"{sys.executable} -c \"$0\" segment {rti_folder} -o {ro / 'seg'}")
    result = subprocess.run(["unshare", "-m", "sh", "-c", command, code], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == EXIT_BAD_INPUT, result.stderr
    assert str(ro / "seg") in result.stderr and "read-only" in result.stderr.lower()
    assert list(ro.iterdir()) == []


def test_folder_of_another_user_is_refused_before_any_work(rti_folder: Path) -> None:
    """As the unprivileged user nobody, a folder owned by root cannot be written."""
    if shutil.which("setpriv") is None or os.geteuid() != 0:
        pytest.skip("needs root and setpriv to run the command as user nobody")
    shared = Path(tempfile.mkdtemp(prefix="relume-nobody-"))
    try:
        os.chmod(shared, 0o755)
        cap = shutil.copytree(rti_folder, shared / "cap")
        for path in [cap, *cap.iterdir()]:
            os.chmod(path, 0o755 if path.is_dir() else 0o644)
        (shared / "locked").mkdir(mode=0o755)
        (shared / "home").mkdir()
        os.chmod(shared / "home", 0o777)  # numba's cache (the venv's __pycache__ is root's)
        out = shared / "locked" / "seg"
        code = REFUSE_BEFORE_LOADING.format(patch="")
        result = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups",
                                 sys.executable, "-c", code, "segment", str(cap), "-o", str(out)],
                                capture_output=True, text=True, timeout=120,
                                env={**os.environ, "HOME": str(shared / "home"),
                                     "NUMBA_CACHE_DIR": str(shared / "home" / "numba")})
        assert result.returncode == EXIT_BAD_INPUT, result.stderr
        assert str(out) in result.stderr and "permission" in result.stderr.lower()
        assert list((shared / "locked").iterdir()) == []
    finally:
        shutil.rmtree(shared, ignore_errors=True)


def test_not_enough_disk_space_is_refused_before_writing(rti_folder: Path, tmp_path: Path,
                                                         monkeypatch) -> None:
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr("shutil.disk_usage", lambda path: usage._replace(free=1000))
    out = tmp_path / "converted"
    result = run_cli("convert", rti_folder, out)
    assert_refused(result, str(out), "upper estimate", "9 images of 8x6")
    assert not out.exists() and hidden(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# 2. Stored names are data, not paths; a store's lights get a light file's checks
# ---------------------------------------------------------------------------------------------

@pytest.fixture
def store(rti_folder: Path, tmp_path: Path) -> Path:
    path = tmp_path / "deep" / "er" / "store"
    relume.save(relume.load(rti_folder), path, format="zarr")
    return path


def edit_store(store: Path, **attributes) -> None:
    meta = json.loads((store / "zarr.json").read_text())
    meta["attributes"].update(attributes)
    (store / "zarr.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("bad", ["../../../x.exr", "/tmp/x.exr", "C:/x.exr", "a/../../x.exr",
                                 "", ".hidden.exr", "a\\..\\x.exr", "image02.png"])
def test_store_names_that_are_paths_are_refused(store: Path, tmp_path: Path, bad: str) -> None:
    names = json.loads((store / "zarr.json").read_text())["attributes"]["names"]
    edit_store(store, names=[bad] + names[1:])
    before = tree(tmp_path)
    for args in (["convert", store, tmp_path / "deep" / "out"], ["info", store]):
        assert_refused(run_cli(*args), "zarr.json", "stored name 1")
    assert tree(tmp_path) == before  # nothing written anywhere, outside OUT least of all


def test_store_directions_get_the_light_file_checks(store: Path) -> None:
    directions = json.loads((store / "zarr.json").read_text())["attributes"]["directions"]
    edit_store(store, directions=[[0.6, 0.0, -0.8]] + directions[1:])
    assert_refused(run_cli("info", store), "zarr.json", "below the horizon", "--full-sphere")
    shown = run_cli("info", store, "--full-sphere")
    assert shown.exit_code == 0 and "full sphere" in shown.output
    edit_store(store, directions=[[0.0, 0.0, 0.0]] + directions[1:])
    assert_refused(run_cli("info", store), "zarr.json", "zero or not finite")
    edit_store(store, directions=directions[1:])
    assert_refused(run_cli("info", store), "zarr.json", "do not match")


def test_store_pixels_must_be_finite(store: Path) -> None:
    import zarr

    images = zarr.open_group(str(store), mode="r+")["images"]
    images[3, 0, 0, 0] = np.nan
    assert_refused(run_cli("info", store), "image04.png", "NaN or Inf")


def test_saving_a_field_with_a_path_for_a_name_is_refused(rti_folder: Path, tmp_path: Path) -> None:
    field = relume.load(rti_folder)
    field.names[0] = "../escaped.png"
    with pytest.raises(CaptureError, match="image name 1 '../escaped.png'"):
        relume.save(field, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture"]


# ---------------------------------------------------------------------------------------------
# 5. Crash-safe outputs
# ---------------------------------------------------------------------------------------------

def failing_rename(monkeypatch, *names: str) -> None:
    """``os.replace`` refuses to publish the outputs ``names`` (as a full or read-only disk
    might), and works for everything else."""
    replace = os.replace

    def refuse(src, dst):
        if Path(dst).name in names:
            raise PermissionError(errno.EACCES, "Permission denied", str(dst))
        return replace(src, dst)
    monkeypatch.setattr(os, "replace", refuse)


def test_a_failed_rename_leaves_no_temporary_file(rti_folder: Path, tmp_path: Path,
                                                  monkeypatch) -> None:
    field = relume.load(rti_folder)
    failing_rename(monkeypatch, "image.png", "converted")
    with pytest.raises(OutputError, match="image.png: cannot write"):
        write_image(tmp_path / "image.png", field.images[0])
    with pytest.raises(OutputError, match="converted: cannot write"):
        relume.save(field, tmp_path / "converted")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture"]


def test_files_are_synced_before_the_rename(tmp_path: Path, monkeypatch) -> None:
    events = []
    fsync, replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: events.append("fsync") or fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: events.append("rename") or replace(a, b))
    with atomic_path(tmp_path / "report.json") as tmp:
        tmp.write_text("{}")
    assert events[:2] == ["fsync", "rename"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


CRASH_BETWEEN_RENAMES = """
import os, signal, sys
from relume.cli import main
replace = os.replace
def crash_on_the_second_rename(src, dst):
    if str(src).endswith("/new"):
        os.kill(os.getpid(), signal.SIGKILL)
    return replace(src, dst)
os.replace = crash_on_the_second_rename
sys.argv = ["relume"] + sys.argv[1:]
main()
"""


def test_a_crash_between_the_renames_of_a_replace_is_restored(rti_folder: Path,
                                                              tmp_path: Path) -> None:
    out = tmp_path / "converted"
    relume.save(relume.load(rti_folder), out, format="png16")
    old = tree(out)
    crashed = subprocess.run([sys.executable, "-c", CRASH_BETWEEN_RENAMES, "convert",
                              str(rti_folder), str(out), "--overwrite"], capture_output=True)
    assert crashed.returncode == -signal.SIGKILL
    assert not out.exists() and tree(work_folder(out) / "old") == old  # the backup is kept
    refused = run_cli("convert", rti_folder, out)  # the next run restores it, and says so
    assert_refused(refused, "already exists")
    assert "restored the previous output" in refused.output and tree(out) == old
    assert hidden(tmp_path) == []
    replaced = run_cli("convert", rti_folder, out, "--overwrite")
    assert replaced.exit_code == 0, replaced.output
    assert tree(out) != old and relume.load(out).n == 9 and hidden(tmp_path) == []


def test_partial_synthesis_files_are_never_swept_into_the_output(tmp_path: Path) -> None:
    from relume.config import DEFAULTS
    from relume.pipeline import upsample

    field = render_field(default_scene(width=24, height=18), dome_directions(16))
    config = DEFAULTS.with_overrides({"levels": 1, "priors.enabled": False})
    out = tmp_path / "dense"
    upsample(field, out, config, workers=1, stop_after="synthesis-partial")
    work = work_folder(out)
    (work / "tmp").mkdir(exist_ok=True)
    (work / "tmp" / ".sr_00040.k2j4.exr").write_bytes(b"half an image")  # a killed write
    (work / "capture" / ".sr_00041.x8f1.exr").write_bytes(b"half")  # the layout before issue 12
    upsample(field, out, config, workers=1, resume=True)
    assert not work.exists() and hidden(tmp_path) == []
    assert relume.load(out).n > field.n


# ---------------------------------------------------------------------------------------------
# 6. Clean recoveries of a real `relume upsample`
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, dict]:
    """A 20-light 40x32 capture and the files of one uninterrupted run of it."""
    root = tmp_path_factory.mktemp("recover")
    cap = root / "cap"
    relume.save(render_field(default_scene(width=40, height=32), dome_directions(20)), cap)
    out = root / "reference"
    subprocess.run(RELUME + ["upsample", str(cap), "-o", str(out), *TINY_UPSAMPLE], check=True,
                   capture_output=True)
    return cap, tree(out)


def state_done(work: Path) -> list | None:
    try:
        return json.loads((work / "state.json").read_text())["done"]
    except (OSError, ValueError, KeyError):
        return None


KILL_AT = {  # the stage running, as the work folder's state.json shows it
    "segmentation": lambda done: done == [],
    "maps": lambda done: done == ["segmentation"],
    "synthesis": lambda done: done == ["segmentation", "maps"],
}


def test_huge_thread_counts_and_the_omp_layer_in_the_environment(tiny, tmp_path: Path) -> None:
    cap, reference = tiny
    out = tmp_path / "dense"
    env = {**os.environ, "NUMBA_THREADING_LAYER": "omp", "OMP_NUM_THREADS": "100000"}
    result = subprocess.run(RELUME + ["upsample", str(cap), "-o", str(out), *TINY_UPSAMPLE],
                            capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr
    assert tree(out) == reference and hidden(tmp_path) == []


def kill_at(stage: str, args: list[str], work: Path) -> None:
    """Run ``args`` and SIGKILL it as soon as the work folder shows ``stage`` running."""
    run = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300  # only against a hang, never reached by a working run
    while run.poll() is None and time.monotonic() < deadline:
        done = state_done(work)
        if done is not None and KILL_AT[stage](done):
            run.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    assert run.wait() == -signal.SIGKILL, f"the run ended before {stage} was reached"


def test_sigkill_at_each_stage_then_resume(tiny, tmp_path: Path) -> None:
    """Killed in segmentation, resumed and killed in maps, resumed and killed in synthesis,
    resumed to the end: the files of an uninterrupted run, and no temporary file anywhere."""
    cap, reference = tiny
    out = tmp_path / "dense"
    args = RELUME + ["upsample", str(cap), "-o", str(out), *TINY_UPSAMPLE]
    for stage in KILL_AT:
        kill_at(stage, args + ["--resume"], work_folder(out))
        assert not out.exists() and state_done(work_folder(out)) is not None
    resumed = subprocess.run(args + ["--resume"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "(resumed)" in resumed.stderr
    assert tree(out) == reference and hidden(tmp_path) == []
