"""Loading a capture into a zarr store one image at a time (``load_into_store``): the pixels,
names, directions, mask and metadata of ``load``, its errors, nothing left behind after an
error, the disk check instead of the memory check, and one shard file per light."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import relume
from conftest import make_rti_folder, ring_directions, save_scene_capture
from relume.capture import light_shards, load_into_store, load_zarr, save_zarr
from relume.errors import CaptureError, OptionError, OutputError
from relume.imageio import write_image


def shard_files(store: Path) -> list[Path]:
    """The chunk or shard files of a store's ``images``."""
    return [p for p in (store / "images" / "c").rglob("*") if p.is_file()]


def assert_same_field(stored: relume.ReflectanceField, loaded: relume.ReflectanceField) -> None:
    assert not isinstance(stored.images, np.ndarray)  # lazy: the pixels stay on disk
    assert stored.images.shape == loaded.images.shape and stored.images.dtype == np.float32
    assert np.array_equal(np.asarray(stored.images[...]), loaded.images)
    assert np.array_equal(stored.directions, loaded.directions)
    assert stored.names == loaded.names
    assert stored.metadata == loaded.metadata
    assert (stored.mask is None) == (loaded.mask is None)
    if loaded.mask is not None:
        assert np.array_equal(stored.mask, loaded.mask)


def left_behind(parent: Path, before: set[str]) -> set[str]:
    """What appeared in ``parent`` (the store or its work folder) since ``before``."""
    return {p.name for p in parent.iterdir()} - before


def test_store_has_the_field_of_load_with_one_shard_per_light(tmp_path: Path) -> None:
    capture = save_scene_capture(tmp_path / "cap", 70, 50, 6)
    loaded = relume.load(capture)
    stored = load_into_store(capture, tmp_path / "store", tile=32)
    assert_same_field(stored, loaded)
    assert stored.metadata["source"] == str(capture / "dirs.lp")  # the capture, not the store
    assert stored.images.chunks == (1, 32, 32, 3)
    assert stored.images.shards == (1, 64, 96, 3) == light_shards((6, 50, 70, 3), 32)
    assert len(shard_files(tmp_path / "store")) == 6  # 6 lights x 2 x 3 chunks, in 6 files
    reopened = load_zarr(tmp_path / "store")
    assert np.array_equal(reopened.images, loaded.images)
    assert reopened.names == loaded.names
    assert np.array_equal(reopened.directions, loaded.directions)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap", "store"]


def test_options_light_file_and_mask_as_load(tmp_path: Path) -> None:
    capture = make_rti_folder(tmp_path / "cap", size=(12, 10))
    cv2.imwrite(str(capture / "mask.png"), np.repeat(np.uint8([[0, 255]]), [6, 6], axis=1)
                .repeat(10, axis=0))  # the right half
    options = dict(crop="2,1,8,8", scale=0.5, encoding="gamma:2.2")
    loaded = relume.load(capture / "dirs.lp", **options)
    stored = load_into_store(capture / "dirs.lp", tmp_path / "store", tile=3, **options)
    assert_same_field(stored, loaded)
    assert stored.images.shape == (9, 4, 4, 3) and stored.mask.sum() == 8


def test_photometric_stereo_folder_divides_intensities_as_load(tmp_path: Path) -> None:
    folder = tmp_path / "ps"
    folder.mkdir()
    rng = np.random.default_rng(4)
    names = [f"{i + 1:03d}.png" for i in range(4)]
    for name in names:
        cv2.imwrite(str(folder / name), rng.integers(0, 65535, (5, 7, 3), dtype=np.uint16))
    np.savetxt(folder / "light_directions.txt", ring_directions(4, 45, zenith=False))
    np.savetxt(folder / "light_intensities.txt", [[1, 2, 4], [2, 2, 2], [1, 1, 1], [.5, .5, .5]])
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    cv2.imwrite(str(folder / "mask.png"), np.pad(np.full((3, 3), 255, np.uint8), ((1, 1), (2, 2))))
    loaded = relume.load(folder)
    stored = load_into_store(folder, tmp_path / "store", tile=4)
    assert_same_field(stored, loaded)
    assert stored.metadata["kind"] == "photometric-stereo" and stored.mask.sum() == 9


def test_negative_exr_pixels_are_clamped_with_the_warning_of_load(tmp_path: Path) -> None:
    directions = ring_directions(3, zenith=False)
    folder = tmp_path / "cap"
    folder.mkdir()
    for i in range(3):
        image = np.full((4, 5, 3), 0.5, np.float32)
        image[0, :i + 1, 0] = -0.25
        write_image(folder / f"l{i}.exr", image)
    (folder / "dirs.lp").write_text("3\n" + "".join(
        f"l{i}.exr {x!r} {y!r} {z!r}\n" for i, (x, y, z) in enumerate(directions.tolist())))
    with pytest.warns(UserWarning, match="6 negative pixel values"):
        loaded = relume.load(folder)
    with pytest.warns(UserWarning, match="6 negative pixel values"):
        stored = load_into_store(folder, tmp_path / "store")
    assert_same_field(stored, loaded)
    assert float(np.asarray(stored.images[...]).min()) == 0.0


def nan_exr(capture: Path) -> None:
    image = np.full((6, 8, 3), 0.5, np.float32)
    image[0, 0, 0] = np.nan
    (capture / "image04.png").unlink()
    write_image(capture / "image04.exr", image)
    lp = capture / "dirs.lp"
    lp.write_text(lp.read_text().replace("image04.png", "image04.exr"))


def other_size(capture: Path) -> None:
    cv2.imwrite(str(capture / "image05.png"), np.zeros((6, 7, 3), np.uint8))


def missing_image(capture: Path) -> None:
    (capture / "image03.png").unlink()


@pytest.mark.parametrize("spoil, words", [(nan_exr, "NaN or Inf"), (other_size, "same size"),
                                          (missing_image, "not found")])
def test_bad_capture_gives_the_error_of_load_and_leaves_nothing(tmp_path: Path, spoil,
                                                                words: str) -> None:
    capture = make_rti_folder(tmp_path / "cap")
    spoil(capture)
    with pytest.raises(CaptureError, match=words) as from_load:
        relume.load(capture)
    before = {p.name for p in tmp_path.iterdir()}
    with pytest.raises(CaptureError) as from_store:
        load_into_store(capture, tmp_path / "store")
    assert str(from_store.value) == str(from_load.value)
    assert left_behind(tmp_path, before) == set()  # neither the store nor its work folder


def test_missing_capture_and_bad_options_are_refused_before_writing(tmp_path: Path) -> None:
    capture = make_rti_folder(tmp_path / "cap")
    with pytest.raises(CaptureError, match="no such file"):
        load_into_store(tmp_path / "nothing", tmp_path / "store")
    with pytest.raises(OptionError, match="--scale"):
        load_into_store(capture, tmp_path / "store", scale=9)
    with pytest.raises(OptionError, match="tile"):
        load_into_store(capture, tmp_path / "store", tile=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"]


def test_too_little_disk_space_is_refused_before_decoding(tmp_path: Path, monkeypatch) -> None:
    capture = make_rti_folder(tmp_path / "cap")
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr("shutil.disk_usage", lambda path: usage._replace(free=1000))

    def no_decoding(*args, **kwargs):
        raise AssertionError("an image was decoded before the disk check")

    monkeypatch.setattr("relume.capture.read_image", no_decoding)
    with pytest.raises(OutputError, match="disk space") as refused:
        load_into_store(capture, tmp_path / "store")
    assert "9 images of 8x6x3 float32" in str(refused.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"]


def test_memory_check_counts_a_few_images_not_all(tmp_path: Path, monkeypatch) -> None:
    """9 images of 8x6x3 float32 (576 bytes each): memory for 4 of them, not for all."""
    from relume.memory import TILED_IMAGES_AT_ONCE

    capture = make_rti_folder(tmp_path / "cap")
    monkeypatch.setattr("relume.memory.available_bytes", lambda: 576 * 5)
    with pytest.raises(CaptureError, match="memory"):
        relume.load(capture)
    stored = load_into_store(capture, tmp_path / "store")
    assert stored.images.shape == (9, 6, 8, 3)
    monkeypatch.setattr("relume.memory.available_bytes",
                        lambda: 576 * TILED_IMAGES_AT_ONCE - 1)
    with pytest.raises(CaptureError, match=f"{TILED_IMAGES_AT_ONCE} images of 8x6x3"):
        load_into_store(capture, tmp_path / "store2")
    assert not (tmp_path / "store2").exists()


def test_existing_store_is_refused_and_kept(tmp_path: Path) -> None:
    capture = make_rti_folder(tmp_path / "cap")
    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "keep.txt").write_text("mine")
    with pytest.raises(OutputError, match="already exists"):
        load_into_store(capture, tmp_path / "store")
    assert [p.name for p in (tmp_path / "store").iterdir()] == ["keep.txt"]
    (tmp_path / "empty").mkdir()  # an empty folder is a fresh path
    assert load_into_store(capture, tmp_path / "empty").n == 9


def test_a_store_is_opened_lazily_without_copying(tmp_path: Path) -> None:
    capture = make_rti_folder(tmp_path / "cap")
    relume.save(relume.load(capture), tmp_path / "saved", format="zarr")
    field = load_into_store(tmp_path / "saved", tmp_path / "store")
    assert not isinstance(field.images, np.ndarray)
    assert np.array_equal(np.asarray(field.images[...]), relume.load(capture).images)
    assert field.metadata["source"] == str(tmp_path / "saved")
    assert not (tmp_path / "store").exists()


def test_save_zarr_with_shards(tmp_path: Path) -> None:
    capture = make_rti_folder(tmp_path / "cap", size=(20, 12))
    field = relume.load(capture)
    save_zarr(field, tmp_path / "plain", tile=8)
    save_zarr(field, tmp_path / "sharded", tile=8, shards=light_shards((9, 12, 20, 3), 8))
    assert len(shard_files(tmp_path / "plain")) == 9 * 2 * 3
    assert len(shard_files(tmp_path / "sharded")) == 9
    for name in ("plain", "sharded"):
        assert np.array_equal(load_zarr(tmp_path / name).images, field.images)
