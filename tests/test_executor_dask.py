"""The Dask executor (relume.executor.DaskExecutor): the same results in item order as the serial
executor on dask's local schedulers, the same bytes of ``relume upsample`` (untiled and tiled)
on a ``distributed.LocalCluster`` of 2 worker processes, and a clear error without
``distributed``."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import relume
from relume import executor as ex
from relume.cli import main
from relume.config import Config, ExecutionConfig
from relume.errors import ConfigError
from relume.segmentation import segment_field
from relume.synthetic import default_scene, dome_directions, render_field
from relume.workfolder import config_hash

try:
    import distributed
except ImportError:  # pragma: no cover - the 'cluster' extra is not installed
    distributed = None


FORK = "fork" in __import__("multiprocessing").get_all_start_methods()
IN_CI = os.environ.get("CI") == "true"
needs_distributed = pytest.mark.skipif(
    distributed is None and not IN_CI,
    reason="distributed is not installed (pip install 'relume[cluster]'); required when CI=true")


def test_executor_from_config_makes_dask_executors() -> None:
    local = ex.executor_from_config(ExecutionConfig(backend="dask", workers=2))
    assert isinstance(local, ex.DaskExecutor) and local.scheduler == "processes"
    assert local.workers == 2
    threads = ex.executor_from_config(ExecutionConfig(backend="dask", scheduler="threads"),
                                      workers=3)
    assert threads.scheduler == "threads" and threads.workers == 3
    with pytest.raises(ConfigError, match="only the dask backend"):
        ex.executor_from_config(ExecutionConfig(backend="process", scheduler="tcp://h:8786"))
    clustered = Config(execution=ExecutionConfig(backend="dask", scheduler="tcp://h:8786"))
    assert config_hash(clustered) == config_hash(Config())


# ---------------------------------------------------------------------------------------------
# A tiny capture on a LocalCluster of 2 worker processes
# ---------------------------------------------------------------------------------------------

def threading_layer(item, inputs):
    """What a worker's numba will start its parallel kernels on."""
    from numba.core import config

    return config.THREADING_LAYER


@pytest.fixture(scope="module")
def cluster():
    assert distributed is not None, "CI=true: the test extra must install distributed"
    # NUMBA_THREADING_LAYER=omp in the workers: the executor must pin workqueue there too.
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, env={"NUMBA_THREADING_LAYER": "omp"},
                                  silence_logs=40) as made:
        yield made


@pytest.fixture(scope="module")
def capture_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("dask") / "capture"
    relume.save(render_field(default_scene(width=24, height=18), dome_directions(20)), folder)
    return folder


def digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def upsampled(capture: Path, out: Path, *options: str, said: list | None = None
              ) -> dict[str, str]:
    args = ["upsample", str(capture), "-o", str(out), "--levels", "1", "--no-priors", *options]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    if said is not None:
        said.append(result.output)
    return digest(out)


def chunks_computed(cluster) -> int:
    prefix = cluster.scheduler.task_prefixes.get("run_chunk_on_cluster")
    return 0 if prefix is None else prefix.state_counts["memory"]


@needs_distributed
def test_upsample_on_a_local_cluster_gives_the_same_bytes(cluster, capture_folder,
                                                          tmp_path) -> None:
    before = chunks_computed(cluster)
    serial = upsampled(capture_folder, tmp_path / "serial", "--executor", "serial")
    local = upsampled(capture_folder, tmp_path / "local", "--executor", "dask", "--workers", "2")
    clustered = upsampled(capture_folder, tmp_path / "cluster",
                          "--scheduler", cluster.scheduler_address)
    assert len(serial) > 2 * 20 and "field.json" in serial
    assert local == serial
    assert clustered == serial
    assert chunks_computed(cluster) > before   # the chunks did run on the cluster


@needs_distributed
def test_tiled_upsample_on_a_local_cluster_gives_the_same_bytes(cluster, tmp_path) -> None:
    """Tiles as the cluster's tasks (issue 14): three 64-px tiles, the same files as serial."""
    capture = tmp_path / "wide"
    relume.save(render_field(default_scene(width=160, height=64), dome_directions(10)), capture)
    tiles = ("--tile-size", "64", "--format", "exr")
    before = chunks_computed(cluster)
    serial = upsampled(capture, tmp_path / "serial", "--executor", "serial", *tiles)
    said = []
    clustered = upsampled(capture, tmp_path / "cluster", "--scheduler", cluster.scheduler_address,
                          *tiles, said=said)
    assert "2 at once" in said[0]    # the estimate counts the cluster's workers
    assert len(serial) > 2 * 10 and "field.json" in serial
    assert clustered == serial
    assert chunks_computed(cluster) >= before + 3     # the three tiles ran on the cluster


@needs_distributed
def test_segmentation_on_a_cluster_object_matches_serial(cluster, capture_folder) -> None:
    field = relume.load(capture_folder)
    config = Config()
    expected = segment_field(field, config, executor=ex.SerialExecutor())
    with distributed.Client(cluster, set_as_default=False) as client:
        with ex.DaskExecutor(scheduler=client) as executor:
            assert executor.workers == 2
            got = segment_field(field, config, executor=executor)
            layers = list(executor.map(threading_layer, range(4), chunksize=1))
        assert client.status == "running"   # the executor leaves a client it was given open
    for name in ("reference", "highlight_mask", "diffuse", "highlight", "lit"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)
    assert layers == ["workqueue"] * 4


def test_a_scheduler_address_without_distributed_says_how_to_install(monkeypatch,
                                                                     capture_folder,
                                                                     tmp_path) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)   # import distributed fails
    with pytest.raises(ConfigError, match=r"pip install 'relume\[cluster\]'"):
        ex.executor_from_config(ExecutionConfig(backend="dask", scheduler="tcp://h:8786"))
    ex.DaskExecutor(2, "threads").close()                   # the local path needs only dask
    args = ["upsample", str(capture_folder), "-o", str(tmp_path / "out"), "--levels", "1",
            "--no-priors", "--scheduler", "tcp://127.0.0.1:8786"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    assert "relume[cluster]" in result.output
