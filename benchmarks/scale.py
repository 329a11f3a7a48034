"""Scale of ``relume upsample`` (issue 14): 1, 6 and 24 MP captures, stage by stage, memory.

Generated captures, JPEG like a camera's (quality :data:`JPEG_QUALITY`), cached under
``out/scale/captures/`` (reused when present; ``out/`` is not committed):

* ``analytic-1mp`` / ``analytic-6mp``: the analytic scene (:func:`relume.synthetic.default_scene`,
  4:3) rendered at 1 and 6 MP under 60 dome lights (:func:`relume.synthetic.dome_directions`),
  a few lights at a time so a 6 MP render never holds the whole stack;
* ``analytic-24mp``: the 1 MP capture tiled 5 x 5 and cropped to 24 MP, image by image on the
  8-bit JPEGs (never 24 MP x 60 floats in memory);
* ``gilded-6mp``: the gilded icon (``shared/data/real/gilded-icon``, 402 x 395, 72 lights)
  with 30 lights spread over its dome (farthest-point order from the highest light), each
  image tiled to 6 MP. The copies are plain repeats, not mirrored: a mirrored copy would be
  shaded as if lit from the mirrored direction, so its borders are seams of the texture only.

Rows (``--list``), each one or two subprocesses of ``python -m relume.cli upsample CAPTURE
--levels 1 --no-priors --format zarr`` (``--dtype float16`` at 24 MP), run with ``--rows``
and cached as JSON in ``out/scale/<row>.json`` (commit, date, machine load, command, every
measurement). The table at the end is made from every cached JSON; a row not run yet shows
``-``, and rows of different commits are flagged. For each run:

* per stage the seconds the CLI prints, per megapixel and light (segmentation, and the
  tiled run's whole-image ``context``), per megapixel and edge (maps: one new direction per
  edge of the subdivided light mesh) and per megapixel and synthesised image (synthesis).
  Untiled runs print wall seconds; tiled runs print seconds summed over the tiles (worker
  seconds), marked ``*`` in the table;
* the total wall time, the output size (bytes of the zarr store, deleted afterwards unless
  ``--keep-outputs``);
* peak RSS, polled every :data:`POLL_SECONDS` s with psutil: of the CLI process, of its
  largest worker (a child process, or a ``LocalCluster`` worker), and of all of them
  together (RSS counts pages a forked worker shares with its parent in both).

The ``tiled-vs-untiled-1mp`` row runs the 1 MP capture with ``--tile-size 0`` and
``--tile-size`` :data:`COMPARED_TILE_SIZE`, and measures the PSNR of the tiled synthesised
images against the untiled ones (linear, peak 1.0 = the JPEGs' white) over the whole image
and over the :data:`BORDER_BAND` px band along every internal tile border; it writes
``out/scale/borders.png``. It is skipped while ``relume upsample`` has no ``--tile-size``.

At the end: the issue's targets where their rows exist, and the projected cluster time of
50 MP x 100 lights at ``--levels 2`` on 16 workers (:func:`projection`).

``--first-tiles K`` stops every tiled run once ``K`` tiles are done (interrupted as Ctrl-C
would) and projects the whole run from them (:class:`FirstTiles`): the 24 MP row takes about
2 h, longer than a working session can spend on one measurement. It is cached as
``out/scale/<row>-firstK.json``, with each finished tile's stage seconds, and stays out of the
table; two configurations compare tile by tile on the same first tiles.

    python benchmarks/scale.py --list
    python benchmarks/scale.py --rows analytic-1mp-w1,analytic-1mp-w2,analytic-1mp-cluster2
    python benchmarks/scale.py                      # the table of the cached rows only
    python benchmarks/scale.py --rows analytic-1mp-w1 --megapixels 0.05 --lights 20 \\
        --out /tmp/scale-test                       # a quick check of the harness
    python benchmarks/scale.py --rows analytic-24mp-w2 --first-tiles 24   # about 35 minutes
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "scale"
GILDED = ROOT.parent / "shared" / "data" / "real" / "gilded-icon"

JPEG_QUALITY = 92
ANALYTIC_LIGHTS = 60
GILDED_LIGHTS = 30
ANALYTIC_ASPECT = 4.0 / 3.0            # the default scene's 256 x 192
RENDER_SUPERSAMPLE = 1                 # 2 x 2 samples would need ~4x the memory at 6 MP
RENDER_LIGHTS_AT_ONCE = 6
COMPARED_TILE_SIZE = 256               # a multiple of 64 (tiling.tile_size); 1 MP -> 5 x 4 tiles
BORDER_BAND = 16                       # px: 8 on each side of a tile border
POLL_SECONDS = 0.2
#: Polls between two samples of PSS (:class:`MemoryPeaks`).
PSS_EVERY = 10
#: Seconds an interrupted run (``--first-tiles``) gets to stop before it is killed: a worker
#: in a numba kernel sees the interrupt only when the kernel returns.
STOP_GRACE_SECONDS = 60.0
STAGES = ("context", "hole filling", "segmentation", "maps", "mixing", "synthesis")
#: Stages counted per megapixel and light. "hole filling" is the whole-image fill of the
#: context stage (``tiling.whole_image_fill``): segmentation work done before the tiles.
PER_LIGHT_STAGES = ("context", "hole filling", "segmentation")
GIB = 2.0 ** 30

#: The cluster of the projection (issue 14).
PROJECTED = {"megapixels": 50.0, "lights": 100, "levels": 2, "workers": 16}


# ---------------------------------------------------------------------------------------------
# Captures and rows
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CaptureSpec:
    """A generated capture: ``kind`` ``analytic`` (rendered at ``render_megapixels``) or
    ``gilded`` (the icon), tiled to ``megapixels`` when that is larger than the source."""

    kind: str
    megapixels: float
    lights: int
    render_megapixels: float | None = None

    @property
    def name(self) -> str:
        """The cache folder's name: what, how large, how many lights (and the source size)."""
        tiled = "" if self.render_megapixels in (None, self.megapixels) else \
            f"-from{_mp_text(self.render_megapixels)}"
        return f"{self.kind}-{_mp_text(self.megapixels)}mp{tiled}-{self.lights}l"


@dataclass(frozen=True)
class RowSpec:
    """One row of the table: a capture, how the CLI runs on it and what it writes."""

    name: str
    capture: CaptureSpec
    workers: int
    cluster: bool = False
    dtype: str = "float32"
    priors: bool = False
    compare_tiling: bool = False


def _mp_text(megapixels: float) -> str:
    return f"{megapixels:g}".replace(".", "p")


def _analytic(megapixels: float, render: float | None = None) -> CaptureSpec:
    return CaptureSpec("analytic", megapixels, ANALYTIC_LIGHTS, render or megapixels)


ROWS = {row.name: row for row in [
    RowSpec("analytic-1mp-w1", _analytic(1), 1),
    RowSpec("analytic-1mp-w2", _analytic(1), 2),
    RowSpec("analytic-1mp-cluster2", _analytic(1), 2, cluster=True),
    RowSpec("analytic-6mp-w1", _analytic(6), 1),
    RowSpec("analytic-6mp-w2", _analytic(6), 2),
    RowSpec("analytic-6mp-cluster2", _analytic(6), 2, cluster=True),
    RowSpec("analytic-24mp-w2", _analytic(24, render=1), 2, dtype="float16"),
    RowSpec("gilded-6mp-w2", CaptureSpec("gilded", 6, GILDED_LIGHTS), 2),
    RowSpec("analytic-1mp-priors-w2", _analytic(1), 2, priors=True),
    RowSpec("tiled-vs-untiled-1mp", _analytic(1), 2, compare_tiling=True),
]}


def debug_row(row: RowSpec, megapixels: float | None, lights: int | None) -> RowSpec:
    """``row`` with the debug overrides: every capture at ``megapixels`` (a tiled one tiles a
    rendering of a quarter of that), ``lights`` lights (the icon has at most 72)."""
    capture = row.capture
    if megapixels is not None:
        render = None if capture.kind != "analytic" else (
            megapixels / 4 if capture.render_megapixels != capture.megapixels else megapixels)
        capture = replace(capture, megapixels=megapixels, render_megapixels=render)
    if lights is not None:
        capture = replace(capture, lights=min(lights, 72) if capture.kind == "gilded" else lights)
    return replace(row, capture=capture)


def size_for(megapixels: float, aspect: float) -> tuple[int, int]:
    """(width, height) of about ``megapixels`` MP with ``aspect`` = width / height."""
    height = max(16, round(math.sqrt(megapixels * 1e6 / aspect)))
    return max(16, round(height * aspect)), height


def ensure_capture(spec: CaptureSpec, captures: Path) -> Path:
    """The cached capture folder of ``spec``, made first when it is missing or was made with
    other settings."""
    folder = captures / spec.name
    facts = {"spec": asdict(spec), "jpeg_quality": JPEG_QUALITY,
             "supersample": RENDER_SUPERSAMPLE}
    stamp = folder / "capture.json"
    if stamp.exists() and json.loads(stamp.read_text()).get("made_with") == facts:
        return folder
    tmp = captures / (spec.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    start = time.perf_counter()
    if spec.kind == "gilded":
        width, height = make_gilded(spec, tmp)
    elif spec.render_megapixels != spec.megapixels:
        source = ensure_capture(replace(spec, megapixels=spec.render_megapixels), captures)
        width, height = tile_capture(source, tmp, spec.megapixels, sorted_names(source))
    else:
        width, height = render_analytic(tmp, spec.megapixels, spec.lights)
    seconds = time.perf_counter() - start
    (tmp / "capture.json").write_text(json.dumps(
        {"made_with": facts, "width": width, "height": height, "seconds": round(seconds, 1)},
        indent=1) + "\n")
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)
    print(f"capture {spec.name}: {width}x{height}, {spec.lights} lights, made in {seconds:.0f} s",
          file=sys.stderr)
    return folder


def render_analytic(folder: Path, megapixels: float, lights: int) -> tuple[int, int]:
    """Render the analytic scene at ``megapixels`` under ``lights`` dome lights into
    ``folder`` as JPEGs and ``dirs.lp``, :data:`RENDER_LIGHTS_AT_ONCE` lights at a time."""
    from relume.capture import write_lp
    from relume.imageio import write_image
    from relume.synthetic import default_scene, dome_directions, render

    width, height = size_for(megapixels, ANALYTIC_ASPECT)
    scene = default_scene(width=width, height=height)
    directions = dome_directions(lights)
    names = [f"light_{i:03d}.jpg" for i in range(lights)]
    for start in range(0, lights, RENDER_LIGHTS_AT_ONCE):
        group = directions[start:start + RENDER_LIGHTS_AT_ONCE]
        images = render(scene, group, supersample=RENDER_SUPERSAMPLE, outputs=("images",),
                        chunk=2).images
        for offset, image in enumerate(images):
            write_image(folder / names[start + offset], image, encoding="srgb",
                        jpeg_quality=JPEG_QUALITY)
        del images
    write_lp(folder / "dirs.lp", names, directions)
    return width, height


def sorted_names(folder: Path) -> list[str]:
    """Every image of a capture folder, in its ``dirs.lp`` order."""
    from relume.capture import parse_lp

    return [entry.filename for entry in parse_lp(folder / "dirs.lp")]


def tile_capture(source: Path, folder: Path, megapixels: float, names: list[str]
                 ) -> tuple[int, int]:
    """Write each of ``names`` from the capture ``source`` into ``folder`` repeated to
    ``megapixels`` MP (the source's aspect, cropped from the top left of the repeats), one
    8-bit image at a time; ``dirs.lp`` keeps those lights."""
    import cv2

    from relume.capture import parse_lp, write_lp

    entries = {entry.filename: entry for entry in parse_lp(source / "dirs.lp")}
    width = height = 0
    for name in names:
        image = cv2.imread(str(source / name), cv2.IMREAD_COLOR)
        if image is None:
            raise RuntimeError(f"cannot read {source / name}")
        h, w = image.shape[:2]
        width, height = size_for(megapixels, w / h)
        repeats = (math.ceil(height / h), math.ceil(width / w), 1)
        tiled = np.tile(image, repeats)[:height, :width]
        out = folder / (Path(name).stem + ".jpg")
        if not cv2.imwrite(str(out), tiled, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise RuntimeError(f"cannot write {out}")
        del image, tiled
    out_names = [Path(name).stem + ".jpg" for name in names]
    write_lp(folder / "dirs.lp", out_names,
             np.array([entries[name].direction for name in names]))
    return width, height


def spread_lights(directions: np.ndarray, count: int) -> list[int]:
    """``count`` indices of ``directions`` spread over the dome: the highest light first, then
    each time the one farthest (in angle) from those taken; deterministic."""
    directions = np.asarray(directions, dtype=np.float64)
    taken = [int(np.argmax(directions[:, 2]))]
    nearest = directions @ directions[taken[0]]
    while len(taken) < min(count, len(directions)):
        index = int(np.argmin(nearest))
        taken.append(index)
        nearest = np.maximum(nearest, directions @ directions[index])
    return sorted(taken)


def make_gilded(spec: CaptureSpec, folder: Path) -> tuple[int, int]:
    """The gilded icon with ``spec.lights`` spread lights, each image tiled to
    ``spec.megapixels``."""
    from relume.capture import parse_lp

    entries = parse_lp(GILDED / "dirs.lp")
    directions = np.array([entry.direction for entry in entries])
    chosen = spread_lights(directions, spec.lights)
    return tile_capture(GILDED, folder, spec.megapixels, [entries[i].filename for i in chosen])


# ---------------------------------------------------------------------------------------------
# One measured run of the CLI
# ---------------------------------------------------------------------------------------------

class MemoryPeaks:
    """Peak RSS and PSS of a process, of each of its descendants and of extra processes (the
    workers of a ``LocalCluster``), and of all of them together, sampled on demand.

    RSS counts the pages a forked worker shares with its parent in both, so the sum of RSS
    overstates what the processes hold together (on the 24 MP run by about 0.6 GB: parent 0.53,
    workers 1.94 and 1.62 GB of RSS, but 0.32, 1.72 and 1.41 GB of PSS); PSS (proportional set
    size, Linux's ``smaps_rollup``) splits each shared page among its sharers, so it adds up.

    RSS is read at every sample; PSS only every :data:`PSS_EVERY` samples (and on the first),
    because the kernel walks a process's page tables to count it: about 40 ms for a worker
    of 1.5 GB, so reading it at every 0.2-s poll of 5 processes took 14 % of a core from the
    run being measured (session 12, the 6 MP cluster row). A PSS peak between two of its
    samples is missed; the RSS peaks are not."""

    def __init__(self, pid: int, extra_pids: list[int]) -> None:
        import psutil

        self.root = psutil.Process(pid)
        self.extra = [psutil.Process(p) for p in extra_pids]
        self.parent = 0
        self.workers: dict[int, int] = {}
        self.workers_pss: dict[int, int] = {}
        self.total = self.total_pss = 0
        self.samples = 0
        self.start = time.perf_counter()
        self.peak_at: dict[str, float] = {}   # seconds from the start at which each peak was read

    @staticmethod
    def _sizes(process, pss: bool) -> tuple[int, int | None]:
        """RSS and, when ``pss``, PSS of ``process`` (PSS as RSS where the system has no
        ``smaps``)."""
        if not pss:
            return process.memory_info().rss, None
        try:
            full = process.memory_full_info()
            return full.rss, getattr(full, "pss", full.rss)
        except AttributeError:
            rss = process.memory_info().rss
            return rss, rss

    def sample(self) -> None:
        """Read every process's RSS once (and PSS on every :data:`PSS_EVERY`-th call)."""
        import psutil

        with_pss = self.samples % PSS_EVERY == 0
        try:
            parent, parent_pss = self._sizes(self.root, with_pss)
            children = self.root.children(recursive=True)
        except psutil.Error:
            return
        total, total_pss = parent, parent_pss
        for process in children + self.extra:
            try:
                rss, pss = self._sizes(process, with_pss)
            except psutil.Error:
                continue
            if rss > max(self.workers.values(), default=0):
                self._mark("largest_worker")
            self.workers[process.pid] = max(self.workers.get(process.pid, 0), rss)
            total += rss
            if with_pss:
                self.workers_pss[process.pid] = max(self.workers_pss.get(process.pid, 0), pss)
                total_pss += pss
        if parent > self.parent:
            self._mark("parent")
        if total > self.total:
            self._mark("all_processes")
        self.parent = max(self.parent, parent)
        self.total = max(self.total, total)
        if with_pss:
            self.total_pss = max(self.total_pss, total_pss)
        self.samples += 1

    def _mark(self, peak: str) -> None:
        self.peak_at[peak] = round(time.perf_counter() - self.start, 1)

    def facts(self) -> dict:
        """The peaks in bytes, and when each RSS peak was read (seconds from the start: the
        CLI's log says which stage ran then)."""
        return {"peak_at_seconds": dict(self.peak_at), "parent_peak_bytes": self.parent,
                "largest_worker_peak_bytes": max(self.workers.values(), default=0),
                "all_processes_peak_bytes": self.total,
                "largest_worker_peak_pss_bytes": max(self.workers_pss.values(), default=0),
                "all_processes_peak_pss_bytes": self.total_pss,
                "workers_seen": len(self.workers), "samples": self.samples}


def run_measured(command: list[str], log: Path, extra_pids: list[int],
                 stop_when=None) -> dict:
    """Run ``command`` (stdout and stderr into ``log``), polling its memory; the exit status,
    wall seconds, peaks and the kernel's largest single-process peak (``wait4``'s
    ``ru_maxrss``: the CLI or one of its finished children). ``stop_when(elapsed)``, asked at
    every poll, may end the run early: the CLI is interrupted (SIGINT, as Ctrl-C would; its
    work folder stays for ``--resume``), whatever is left of it killed after
    :data:`STOP_GRACE_SECONDS`, and the result says ``"stopped": True`` with the wall
    seconds up to the interrupt."""
    import signal

    log.parent.mkdir(parents=True, exist_ok=True)
    stopped_at = None
    with log.open("w") as out:
        start = time.perf_counter()
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
        peaks = MemoryPeaks(process.pid, extra_pids)
        while True:
            pid, status, usage = os.wait4(process.pid, os.WNOHANG)
            if pid:
                break
            peaks.sample()
            elapsed = time.perf_counter() - start
            if stopped_at is None and stop_when is not None and stop_when(elapsed):
                stopped_at = elapsed
                process.send_signal(signal.SIGINT)
            elif stopped_at is not None and elapsed > stopped_at + STOP_GRACE_SECONDS:
                kill_tree(process.pid)
            time.sleep(POLL_SECONDS)
        wall = time.perf_counter() - start if stopped_at is None else stopped_at
    process.returncode = os.waitstatus_to_exitcode(status)
    return {"returncode": process.returncode, "wall_seconds": wall,
            "stopped": stopped_at is not None,
            "kernel_max_rss_bytes": usage.ru_maxrss * 1024, **peaks.facts()}


def kill_tree(pid: int) -> None:
    """SIGKILL to a process and its descendants (without reaping them)."""
    import psutil

    try:
        root = psutil.Process(pid)
        processes = root.children(recursive=True) + [root]
    except psutil.Error:
        return
    for process in processes:
        try:
            process.kill()
        except psutil.Error:
            pass


STAGE_LINE = re.compile(r"^\s*(" + "|".join(STAGES) + r")\s*:?\s+([0-9]+(?:\.[0-9]+)?) s\b(.*)$",
                        re.MULTILINE)
TILES_NOTE = re.compile(r"summed over (\d+) tiles")


def parse_stages(text: str) -> dict:
    """Seconds per stage from the CLI's log (the last line of each stage wins), whether they
    are summed over tiles, and how many tiles."""
    text = text.replace("\r", "\n")
    seconds, summed, tiles = {}, set(), None
    for match in STAGE_LINE.finditer(text):
        stage, value, rest = match.group(1), float(match.group(2)), match.group(3)
        seconds[stage] = value
        note = TILES_NOTE.search(rest)
        if note:
            summed.add(stage)
            tiles = int(note.group(1))
    return {"stage_seconds": seconds, "summed_over_tiles": sorted(summed), "tiles": tiles}


def output_facts(store: Path) -> dict:
    """Size on disk, image size and direction counts of a dense zarr store."""
    import zarr

    size = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())
    root = zarr.open_group(str(store), mode="r")
    shape = root["images"].shape
    counts = root.attrs.get("metadata", {}).get("field", {}).get("counts")
    facts = {"output_bytes": size, "images": int(shape[0]), "height": int(shape[1]),
             "width": int(shape[2]), "dtype": str(root["images"].dtype)}
    if counts:
        facts.update(measured=int(counts["measured"]), synthesised=int(counts["synthesised"]))
    return facts


def upsample_command(capture: Path, output: Path, row: RowSpec, scheduler: str | None,
                     tile_size: int | None, extra: list[str]) -> list[str]:
    """The ``relume upsample`` command line of ``row``."""
    command = [sys.executable, "-m", "relume.cli", "upsample", str(capture), "-o", str(output),
               "--levels", "1", "--format", "zarr", "--overwrite"]
    if not row.priors:
        command.append("--no-priors")
    if row.dtype != "float32":
        command += ["--dtype", row.dtype]
    if scheduler:
        command += ["--executor", "dask", "--scheduler", scheduler]
    else:
        command += ["--workers", str(row.workers)]
    if tile_size is not None:
        command += ["--tile-size", str(tile_size)]
    return command + extra


def per_unit_costs(seconds: dict, facts: dict) -> dict:
    """Seconds per megapixel and light (segmentation, context), edge (maps) or synthesised
    image (synthesis)."""
    megapixels = facts["width"] * facts["height"] / 1e6
    units = {"maps": facts.get("synthesised"), "synthesis": facts.get("synthesised")}
    for stage in PER_LIGHT_STAGES:
        units[stage] = facts.get("measured")
    return {stage: value / (megapixels * units[stage]) for stage, value in seconds.items()
            if units.get(stage)}


def measure_run(row: RowSpec, capture: Path, output: Path, log: Path, args,
                tile_size: int | None = None, keep: bool = False) -> dict:
    """One measured CLI run of ``row`` on ``capture`` (with a ``LocalCluster`` of
    ``row.workers`` workers when ``row.cluster``)."""
    cluster = client = None
    extra_pids: list[int] = []
    try:
        if row.cluster:
            cluster, client = start_cluster(row.workers)
            extra_pids = sorted(client.run(os.getpid).values())
        command = upsample_command(capture, output, row,
                                   cluster.scheduler_address if cluster else None,
                                   args.tile_size if tile_size is None else tile_size,
                                   args.cli_args.split() if args.cli_args else [])
        print(f"  $ {' '.join(command[1:])}", file=sys.stderr)
        load_before = os.getloadavg()
        watch = None
        if args.first_tiles:   # a killed run's work folder would count its tiles as done
            shutil.rmtree(work_folder_of(output), ignore_errors=True)
            watch = FirstTiles(output, args.first_tiles)
        run = run_measured(command, log, extra_pids, stop_when=watch)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    text = log.read_text(errors="replace")
    result = {"command": command[1:], "load_before": load_before, "load_after": os.getloadavg(),
              "tile_size": args.tile_size if tile_size is None else tile_size,
              **run, **parse_stages(text)}
    if watch is not None and run["stopped"]:
        result.update(watch.projection(capture, row.workers, command))
        if not (keep or args.keep_outputs):
            shutil.rmtree(output, ignore_errors=True)
            shutil.rmtree(work_folder_of(output), ignore_errors=True)
        return result
    if run["returncode"] != 0:
        result["log_tail"] = text[-3000:]
        print(f"  failed (exit {run['returncode']}); the end of {log}:\n{text[-1500:]}",
              file=sys.stderr)
        return result
    result.update(output_facts(output))
    result["per_unit"] = per_unit_costs(result["stage_seconds"], result)
    if not (keep or args.keep_outputs):
        shutil.rmtree(output, ignore_errors=True)
    return result


def work_folder_of(output: Path) -> Path:
    """The work folder a tiled ``relume upsample`` keeps beside ``output`` while it runs."""
    from relume.outputs import work_folder

    return work_folder(output)


def finished_tiles(output: Path) -> dict[int, dict]:
    """The records of the tiles a tiled run writing ``output`` has finished so far, by tile
    index (what ``--resume`` skips): each with the worker seconds of its stages."""
    from relume.tiling import TILE_RESULTS

    folder = work_folder_of(output) / TILE_RESULTS
    records = {}
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        records[int(record["index"])] = record
    return records


class FirstTiles:
    """``--first-tiles K``: stop a tiled run once ``K`` tiles are done, and project the whole
    run from them (a 24 MP row takes about 2 h, more than a working session can spare).

    The stop rule of :func:`run_measured`; :meth:`projection` then gives each stage's worker
    seconds of the whole image as those of the finished tiles scaled by the crop pixels (tile
    and halo) of every tile against theirs, and the wall time as the seconds before the first
    tile started (decoding the capture and the whole-image context) plus that sum over the
    workers."""

    def __init__(self, output: Path, count: int) -> None:
        self.output, self.count = output, count
        self.tiles_started: float | None = None

    def __call__(self, elapsed: float) -> bool:
        from relume.tiling import TILE_RESULTS

        folder = work_folder_of(self.output) / TILE_RESULTS
        if self.tiles_started is None and folder.is_dir():
            self.tiles_started = elapsed
        return folder.is_dir() and len(list(folder.glob("*.json"))) >= self.count

    def projection(self, capture: Path, workers: int, command: list[str]) -> dict:
        """The finished tiles' records and the projection of the whole run (module
        docstring of this class)."""
        from relume.tiling import tile_grid

        made = json.loads((capture / "capture.json").read_text())
        records = finished_tiles(self.output)
        tiles = tile_grid(made["height"], made["width"], *run_tiling(command))
        pixels = {t.index: (t.crop[0].stop - t.crop[0].start) * (t.crop[1].stop - t.crop[1].start)
                  for t in tiles}
        done = [i for i in records if i in pixels]
        scale = sum(pixels.values()) / max(sum(pixels[i] for i in done), 1)
        stages = {stage: scale * sum(records[i]["seconds"].get(stage, 0.0) for i in done)
                  for stage in ("segmentation", "maps", "mixing", "synthesis")}
        before = self.tiles_started or 0.0
        return {"first_tiles": len(done), "tiles_total": len(tiles),
                "tile_records": {str(i): records[i]["seconds"] for i in sorted(done)},
                "seconds_before_tiles": before,
                "projected_stage_worker_seconds": stages,
                "projected_wall_seconds": before + sum(stages.values()) / workers}


def first_tiles_line(result: dict) -> str:
    """What a ``--first-tiles`` run measured and projects, in one line."""
    stages = result["projected_stage_worker_seconds"]
    return (f"stopped after {result['first_tiles']} of {result['tiles_total']} tiles at "
            f"{result['wall_seconds']:.0f} s ({result['seconds_before_tiles']:.0f} s before the "
            f"first tile); projected: segmentation {stages['segmentation']:.0f}, maps "
            f"{stages['maps']:.0f}, synthesis {stages['synthesis']:.0f} worker s, "
            f"{result['projected_wall_seconds']:.0f} s = "
            f"{result['projected_wall_seconds'] / 3600:.2f} h in all")


def compare_first_tiles(paths: list[Path]) -> list[str]:
    """Lines comparing ``--first-tiles`` records stage by stage, on the tiles they all
    finished (the same tiles, so the same pixels: a paired comparison)."""
    records = [json.loads(Path(p).read_text()) for p in paths]
    common = sorted(set.intersection(*(set(r["tile_records"]) for r in records)), key=int)
    lines = [f"{len(common)} tiles finished by all: {', '.join(common)}"]
    for stage in ("segmentation", "maps", "synthesis"):
        sums = [sum(r["tile_records"][t].get(stage, 0.0) for t in common) for r in records]
        lines.append(f"{stage}: " + ", ".join(f"{Path(p).stem} {v:.1f}" for p, v in zip(paths, sums))
                     + " worker s" + "".join(f"; x{v / sums[0]:.3f}" for v in sums[1:]))
    for path, record in zip(paths, records):
        lines.append(f"{Path(path).stem} ({record['commit'][:10]}, "
                     f"{' '.join(record['command'][-2:]) if '--config' in record['command'] else 'defaults'}): "
                     f"{first_tiles_line(record)}")
    return lines


def run_tiling(command: list[str]) -> tuple[int, int]:
    """The tile size and halo a ``relume upsample`` command line runs with: its ``--config``
    file over the defaults, then its ``--tile-size``."""
    from relume.config import DEFAULTS, Config

    config = DEFAULTS
    if "--config" in command:
        config = Config.from_dict(json.loads(Path(command[command.index("--config") + 1])
                                             .read_text()))
    size = config.tiling.tile_size
    if "--tile-size" in command:
        size = int(command[command.index("--tile-size") + 1])
    return int(size), int(config.tiling.halo)


def start_cluster(workers: int):
    """A ``LocalCluster`` of ``workers`` single-threaded worker processes (no memory limit,
    no dashboard) and a client of it."""
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           memory_limit=0, dashboard_address=None)
    return cluster, Client(cluster)


# ---------------------------------------------------------------------------------------------
# Tiled against untiled
# ---------------------------------------------------------------------------------------------

def cli_has_tile_size() -> bool:
    """Whether ``relume upsample`` has a ``--tile-size`` option."""
    help_text = subprocess.run([sys.executable, "-m", "relume.cli", "upsample", "--help"],
                               capture_output=True, text=True, cwd=ROOT).stdout
    return "--tile-size" in help_text


def border_band(height: int, width: int, tile: int, band: int = BORDER_BAND) -> np.ndarray:
    """Pixels within ``band / 2`` of an internal tile border (x or y a multiple of ``tile``):
    a ``band``-pixel strip along every border."""
    half = band // 2
    mask = np.zeros((height, width), dtype=bool)
    for edge in range(tile, height, tile):
        mask[max(edge - half, 0):edge + half] = True
    for edge in range(tile, width, tile):
        mask[:, max(edge - half, 0):edge + half] = True
    return mask


def compare_stores(tiled: Path, untiled: Path, tile: int, figure: Path | None) -> dict:
    """PSNR (linear, peak 1) of every synthesised image of ``tiled`` against ``untiled``,
    over the whole image and the border band; the lowest and the mean of each, and the
    figure of the image with the lowest band PSNR."""
    import zarr

    from relume.metrics import psnr_from_mse

    a = zarr.open_group(str(tiled), mode="r")
    b = zarr.open_group(str(untiled), mode="r")
    first = int(a.attrs.get("metadata", {}).get("field", {}).get("counts", {})
                .get("measured", 0))
    images_a, images_b = a["images"], b["images"]
    if images_a.shape != images_b.shape:
        raise RuntimeError(f"tiled {images_a.shape} and untiled {images_b.shape} differ")
    mask = border_band(images_a.shape[1], images_a.shape[2], tile)
    whole, band = [], []
    for index in range(first, images_a.shape[0]):
        error = (np.asarray(images_a[index], np.float64) - np.asarray(images_b[index], np.float64)) ** 2
        whole.append(psnr_from_mse(error.mean(), 1.0))
        band.append(psnr_from_mse(error[mask].mean(), 1.0) if mask.any() else float("inf"))
    worst = first + int(np.argmin(band))
    if figure is not None:
        border_figure(np.asarray(images_a[worst]), np.asarray(images_b[worst]), tile, figure,
                      f"image {worst}: band PSNR {min(band):.1f} dB")
    return {"images_compared": len(whole), "psnr_whole_min": min(whole),
            "psnr_whole_mean": float(np.mean(whole)), "psnr_band_min": min(band),
            "psnr_band_mean": float(np.mean(band)), "band_pixels": int(mask.sum()),
            "worst_image": worst, "tile_size": tile}


def border_figure(tiled: np.ndarray, untiled: np.ndarray, tile: int, path: Path,
                  title: str) -> None:
    """Tiled, untiled and 10x their absolute difference side by side, the tile grid drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from relume.color import to_srgb8

    difference = np.clip(10.0 * np.abs(tiled.astype(np.float32) - untiled.astype(np.float32)), 0, 1)
    panels = [("tiled", to_srgb8(tiled)), ("untiled", to_srgb8(untiled)),
              ("|tiled - untiled| x 10", (255 * difference).astype(np.uint8))]
    height, width = tiled.shape[:2]
    fig, axes = plt.subplots(1, 3, figsize=(15, 15 * height / (3 * width) + 0.8))
    for ax, (label, image) in zip(axes, panels):
        ax.imshow(image, interpolation="nearest")
        ax.set_title(label)
        ax.set_axis_off()
    for edge in range(tile, width, tile):
        axes[2].axvline(edge - 0.5, color="tab:red", linewidth=0.6)
    for edge in range(tile, height, tile):
        axes[2].axhline(edge - 0.5, color="tab:red", linewidth=0.6)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_tiling_comparison(row: RowSpec, capture: Path, out: Path, args) -> dict | None:
    """The ``tiled-vs-untiled`` row: both runs, their PSNR and the border figure (None when
    the CLI has no ``--tile-size`` yet)."""
    if not cli_has_tile_size():
        print(f"{row.name}: skipped, 'relume upsample' has no --tile-size yet", file=sys.stderr)
        return None
    runs = {}
    for label, tile in (("untiled", 0), ("tiled", COMPARED_TILE_SIZE)):
        runs[label] = measure_run(row, capture, out / "runs" / row.name / f"{label}.zarr",
                                  out / "logs" / f"{row.name}-{label}.log", args,
                                  tile_size=tile, keep=True)
        if runs[label]["returncode"] != 0:
            return {"runs": runs}
    stores = {label: out / "runs" / row.name / f"{label}.zarr" for label in runs}
    comparison = compare_stores(stores["tiled"], stores["untiled"], COMPARED_TILE_SIZE,
                                out / "borders.png")
    if not args.keep_outputs:
        shutil.rmtree(out / "runs" / row.name, ignore_errors=True)
    # The row's own numbers are the tiled run's; the untiled one is kept beside them.
    return {**runs["tiled"], "runs": runs, "comparison": comparison,
            "figure": str(out / "borders.png")}


# ---------------------------------------------------------------------------------------------
# A row
# ---------------------------------------------------------------------------------------------

def git_commit() -> str:
    """HEAD's commit, with ``+dirty`` when tracked files have changed."""
    def git(*words):
        return subprocess.run(["git", *words], capture_output=True, text=True, cwd=ROOT).stdout.strip()

    commit = git("rev-parse", "HEAD") or "unknown"
    return commit + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def run_row(row: RowSpec, out: Path, args) -> dict | None:
    """Make the row's capture, run it and cache the result as ``out/<row>.json``."""
    print(f"== {row.name}", file=sys.stderr)
    capture = ensure_capture(row.capture, out / "captures")
    made = json.loads((capture / "capture.json").read_text())
    if row.compare_tiling:
        result = run_tiling_comparison(row, capture, out, args)
        if result is None:
            return None
    else:
        result = measure_run(row, capture, out / "runs" / row.name / "dense.zarr",
                             out / "logs" / f"{row.name}.log", args)
    record = {"row": row.name, "spec": asdict(row), "capture": capture.name,
              "capture_size": [made["width"], made["height"]],
              "commit": git_commit(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
              "machine": {"node": platform.node(), "cpus": os.cpu_count(),
                          "usable_cpus": len(os.sched_getaffinity(0)),
                          "python": platform.python_version()},
              "debug": bool(args.megapixels or args.lights), **result}
    path = out / (f"{row.name}-first{args.first_tiles}.json" if args.first_tiles
                  else f"{row.name}.json")
    path.write_text(json.dumps(record, indent=1, default=float) + "\n")
    print(f"  {row.name}: exit {result['returncode']}, {result['wall_seconds']:.1f} s -> {path}",
          file=sys.stderr)
    if "projected_wall_seconds" in result:
        print(f"  {row.name}: {first_tiles_line(result)}", file=sys.stderr)
    return record


# ---------------------------------------------------------------------------------------------
# The table, the targets and the projection
# ---------------------------------------------------------------------------------------------

def load_results(out: Path) -> dict:
    """Every cached row of ``out``, by name, in :data:`ROWS` order."""
    results = {}
    for name in ROWS:
        path = out / f"{name}.json"
        if path.exists():
            results[name] = json.loads(path.read_text())
    return results


def _cell(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, str):
        return value
    return f"{value:.{digits}g}" if abs(value) < 1000 else f"{value:.0f}"


def _stage_cell(result: dict, stage: str) -> str:
    value = result.get("per_unit", {}).get(stage)
    mark = "*" if stage in result.get("summed_over_tiles", []) else ""
    return _cell(value) + mark if value is not None else "-"


def table_lines(results: dict) -> list[str]:
    """The markdown table of every row (``-`` where a row or a value is missing)."""
    header = ["row", "MP", "lights", "run", "context s/MP·light", "fill s/MP·light", "seg s/MP·light",
              "maps s/MP·edge", "synth s/MP·img", "total s", "parent GiB", "largest worker GiB",
              "all GiB", "all GiB (PSS)", "output GiB", "PSNR whole min/mean", "PSNR band min/mean", "commit"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, row in ROWS.items():
        result = results.get(name)
        if result is None or result.get("returncode") != 0 or "width" not in result:
            status = "-" if result is None else f"failed (exit {result.get('returncode')})"
            lines.append("| " + " | ".join([name, status] + ["-"] * (len(header) - 2)) + " |")
            continue
        spec = result["spec"]
        run = f"cluster {spec['workers']}" if spec["cluster"] else f"{spec['workers']} local"
        comparison = result.get("comparison", {})
        cells = [name + (" (debug)" if result.get("debug") else ""),
                 _cell(result["width"] * result["height"] / 1e6), str(result.get("measured", "-")),
                 run + (f", {result['tiles']} tiles" if result.get("tiles") else ""),
                 _stage_cell(result, "context"), _stage_cell(result, "hole filling"),
                 _stage_cell(result, "segmentation"),
                 _stage_cell(result, "maps"), _stage_cell(result, "synthesis"),
                 _cell(result["wall_seconds"]),
                 _cell(result["parent_peak_bytes"] / GIB), _cell(result["largest_worker_peak_bytes"] / GIB),
                 _cell(result["all_processes_peak_bytes"] / GIB), _pss_cell(result),
                 _cell(result["output_bytes"] / GIB),
                 _psnr_cell(comparison, "whole"), _psnr_cell(comparison, "band"),
                 result["commit"][:10]]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _pss_cell(result: dict) -> str:
    """All processes' peak PSS in GiB (rows measured before it was sampled: ``-``)."""
    value = result.get("all_processes_peak_pss_bytes")
    return "-" if value is None else _cell(value / GIB)


def _psnr_cell(comparison: dict, where: str) -> str:
    if not comparison:
        return "-"
    return f"{comparison[f'psnr_{where}_min']:.1f} / {comparison[f'psnr_{where}_mean']:.1f}"


def _ok(result: dict | None) -> bool:
    return bool(result) and result.get("returncode") == 0 and "per_unit" in result


def target_lines(results: dict) -> list[str]:
    """The issue's targets that the cached rows can check."""
    lines = scaling_lines(results)
    for name, result in results.items():
        if not _ok(result) or "segmentation" not in result["per_unit"]:
            continue
        limit = 3.0 if name.startswith("gilded") else 1.0
        tiles, fill = result["per_unit"]["segmentation"], worker_seconds_per_unit(result, "hole filling")
        parts = "" if fill is None else (f" ({tiles:.3g} in the tiles + {fill:.3g} whole-image hole "
                                         "filling, its wall seconds x the workers)")
        value = segmentation_cost(result)
        lines.append(f"segmentation of {name}: {value:.3g} s per MP and light{parts} (target <= "
                     f"{limit:g}) {'ok' if value <= limit else 'MISSED'}")
    lines += memory_lines(results.get("analytic-24mp-w2"))
    comparison = (results.get("tiled-vs-untiled-1mp") or {}).get("comparison")
    if comparison:
        low = min(comparison["psnr_whole_min"], comparison["psnr_band_min"])
        lines.append(f"tiled vs untiled at 1 MP: lowest PSNR {comparison['psnr_whole_min']:.1f} dB "
                     f"whole, {comparison['psnr_band_min']:.1f} dB in the {BORDER_BAND}-px border "
                     f"band (target >= 50) {'ok' if low >= 50 else 'MISSED'}; figure "
                     f"{results['tiled-vs-untiled-1mp'].get('figure')}")
    commits = {r["commit"] for r in results.values()}
    if len(commits) > 1:
        lines.append(f"note: the rows were measured on {len(commits)} commits: "
                     f"{', '.join(sorted(c[:10] for c in commits))}")
    return lines


def memory_lines(result: dict | None) -> list[str]:
    """The issue's memory targets of the 24 MP run, in GB (10^9 bytes): every process <= 2 GB
    and all of them together <= 4 GB (by RSS, and by PSS where it was sampled)."""
    if not _ok(result):
        return []
    largest = max(result["parent_peak_bytes"], result["largest_worker_peak_bytes"]) / 1e9
    total = result["all_processes_peak_bytes"] / 1e9
    line = (f"memory of analytic-24mp-w2: largest process {largest:.2f} GB RSS (target <= 2) "
            f"{'ok' if largest <= 2 else 'MISSED'}; all processes {total:.2f} GB RSS")
    if "all_processes_peak_pss_bytes" in result:
        worker_pss = result["largest_worker_peak_pss_bytes"] / 1e9
        total_pss = result["all_processes_peak_pss_bytes"] / 1e9
        line += (f", {total_pss:.2f} GB PSS (target <= 4) {'ok' if total_pss <= 4 else 'MISSED'}"
                 f"; largest worker {worker_pss:.2f} GB PSS")
    else:
        line += f" (target <= 4) {'ok' if total <= 4 else 'MISSED'}"
    return [line]


def scaling_lines(results: dict) -> list[str]:
    """The cost per megapixel of each stage of the 6 and 24 MP analytic rows against the 1 MP
    row (the issue: within 1.3x), and the 24 MP x 60-light run's wall time (target 2 h),
    projected from the largest row measured when its own row is missing."""
    lines = []
    small = results.get("analytic-1mp-w2")
    for name in ("analytic-6mp-w2", "analytic-24mp-w2"):
        large = results.get(name)
        if not (_ok(small) and _ok(large)):
            continue
        costs = [{**row["per_unit"], "segmentation": segmentation_cost(row)}
                 for row in (small, large)]
        ratios = {stage: costs[1][stage] / costs[0][stage]
                  for stage in ("context", "segmentation", "maps", "synthesis")
                  if costs[0].get(stage) and costs[1].get(stage)}
        same = "same commit" if large["commit"] == small["commit"] else "different commits"
        lines.append(f"cost per MP, {name} / analytic-1mp-w2 ({same}; segmentation with the "
                     "whole-image hole filling): "
                     + ", ".join(f"{stage} {r:.2f}x" for stage, r in ratios.items())
                     + f" (target <= 1.3x) {'ok' if max(ratios.values()) <= 1.3 else 'MISSED'}")
    if not _ok(results.get("analytic-24mp-w2")):
        source = next((n for n in ("analytic-6mp-w2", "analytic-1mp-w2") if _ok(results.get(n))),
                      None)
        if source is not None:
            row = results[source]
            seconds = row["wall_seconds"] * 24e6 / (row["height"] * row["width"])
            lines.append(f"24 MP x 60 lights end to end, projected from {source} "
                         f"({row['commit'][:10]}; wall time x 24 MP / its MP): {seconds:.0f} s = "
                         f"{seconds / 3600:.2f} h (target <= 2 h) "
                         f"{'ok' if seconds <= 7200 else 'MISSED'}")
    return lines


def dense_count(lights: int, levels: int) -> int:
    """Synthesised directions of ``lights`` dome lights after ``levels`` subdivision rounds
    (one per edge of each round's mesh)."""
    from relume.sphere import subdivide_directions
    from relume.synthetic import dome_directions

    return len(subdivide_directions(dome_directions(lights), levels)) - lights


def segmentation_cost(result: dict) -> float:
    """Segmentation in worker seconds per megapixel and light: the tiles' segmentation and
    the whole-image hole filling of the context stage (``tiling.whole_image_fill``), which is
    segmentation work done before the tiles."""
    fill = worker_seconds_per_unit(result, "hole filling")
    return result["per_unit"]["segmentation"] + (fill or 0.0)


def worker_seconds_per_unit(result: dict, stage: str) -> float | None:
    """A stage's cost in worker seconds per megapixel and unit: the CLI's seconds when summed
    over tiles, else wall seconds times the workers (an upper bound: every worker busy)."""
    value = result["per_unit"].get(stage)
    if value is None:
        return None
    return value if stage in result.get("summed_over_tiles", []) else value * result["spec"]["workers"]


def default_tile_size() -> int:
    """``tiling.tile_size`` of the default configuration (512 before tiling existed)."""
    try:
        from relume.config import Config

        return int(getattr(getattr(Config(), "tiling", None), "tile_size", 0) or 512)
    except Exception:   # a configuration being edited must not cost the table
        return 512


def projection(results: dict, tile_size: int | None) -> list[str]:
    """The projected cluster time of :data:`PROJECTED` (50 MP x 100 lights, ``--levels 2``, 16
    workers): measured cost per tile x tiles / workers, from the 6 MP (else 1 MP) 2-worker
    row; the priors' factor on synthesis from the priors row when it and the 1 MP row exist."""
    source = next((results[n] for n in ("analytic-6mp-w2", "analytic-1mp-w2") if _ok(results.get(n))),
                  None)
    if source is None:
        return ["projection: needs row analytic-6mp-w2 or analytic-1mp-w2"]
    mp, lights, workers = PROJECTED["megapixels"], PROJECTED["lights"], PROJECTED["workers"]
    dense = dense_count(lights, PROJECTED["levels"])
    width, height = size_for(mp, ANALYTIC_ASPECT)
    tile = source.get("tile_size") or tile_size or default_tile_size()
    tiles = math.ceil(width / tile) * math.ceil(height / tile)
    tile_mp = tile * tile / 1e6
    units = {"context": lights, "hole filling": lights, "segmentation": lights, "maps": dense,
             "synthesis": dense}
    seconds, parts = {}, []
    for stage, count in units.items():
        cost = worker_seconds_per_unit(source, stage)
        if cost is None:
            continue
        per_tile = cost * tile_mp * count
        seconds[stage] = per_tile * (mp / tile_mp) / workers   # tiles' area adds up to mp
        parts.append(f"{stage} {per_tile:.3g} s/tile -> {seconds[stage] / 60:.1f} min")
    lines = [f"projection from {source['row']} ({source['commit'][:10]}): {mp:g} MP x {lights} "
             f"lights, --levels {PROJECTED['levels']} ({dense} synthesised directions), "
             f"{tiles} tiles of {tile} px, {workers} workers: " + "; ".join(parts)]
    total = sum(seconds.values())
    lines.append(f"projected cluster time without priors: {total / 60:.1f} min "
                 f"({total / 3600:.2f} h; measured cost per tile x tiles / workers)")
    priors, plain = results.get("analytic-1mp-priors-w2"), results.get("analytic-1mp-w2")
    if _ok(priors) and _ok(plain) and "synthesis" in seconds:
        factor = priors["per_unit"]["synthesis"] / plain["per_unit"]["synthesis"]
        with_priors = total + seconds["synthesis"] * (factor - 1)
        lines.append(f"with priors (synthesis {factor:.2f}x, from analytic-1mp-priors-w2): "
                     f"{with_priors / 60:.1f} min ({with_priors / 3600:.2f} h)")
    else:
        lines.append("with priors: not measured (run row analytic-1mp-priors-w2 and "
                     "analytic-1mp-w2 for the synthesis factor)")
    return lines


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    """Run the rows asked for, then print the table of every cached row."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", default="", help="comma-separated rows to run (see --list)")
    parser.add_argument("--list", action="store_true", help="list the rows and exit")
    parser.add_argument("--out", type=Path, default=OUT, help=f"results and captures (default {OUT})")
    parser.add_argument("--megapixels", type=float, default=None,
                        help="debug: every capture at this size")
    parser.add_argument("--lights", type=int, default=None, help="debug: this many lights")
    parser.add_argument("--tile-size", type=int, default=None,
                        help="pass --tile-size to every run (default: the CLI's own)")
    parser.add_argument("--cli-args", default="", help="more options for every upsample run")
    parser.add_argument("--keep-outputs", action="store_true", help="keep the dense stores")
    parser.add_argument("--first-tiles", type=int, default=None, metavar="K",
                        help="stop each tiled run after K tiles and project the whole run from "
                             "them (cached as out/scale/ROW-firstK.json, not in the table)")
    parser.add_argument("--compare-first", default="", metavar="A.json,B.json",
                        help="compare --first-tiles records tile by tile, then exit")
    args = parser.parse_args(argv)
    if args.compare_first:
        print("\n".join(compare_first_tiles([Path(p) for p in args.compare_first.split(",")])))
        return 0
    if args.list:
        for row in ROWS.values():
            print(f"{row.name:<24} {row.capture.name:<28} "
                  f"{'cluster' if row.cluster else 'local'} {row.workers} workers, {row.dtype}"
                  f"{', priors' if row.priors else ''}"
                  f"{f', --tile-size 0 vs {COMPARED_TILE_SIZE}' if row.compare_tiling else ''}")
        return 0
    names = [n for n in args.rows.split(",") if n]
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        parser.error(f"unknown rows {unknown}; --list lists them")
    args.out.mkdir(parents=True, exist_ok=True)
    failed = False
    for name in names:
        record = run_row(debug_row(ROWS[name], args.megapixels, args.lights), args.out, args)
        failed |= record is not None and record["returncode"] != 0 and not record.get("stopped")
    results = load_results(args.out)
    print("\n".join(table_lines(results)))
    print("* seconds summed over the tiles (worker seconds), else wall seconds")
    for line in target_lines(results) + projection(results, args.tile_size):
        print(line)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
