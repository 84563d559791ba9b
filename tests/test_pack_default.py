"""The packed small-image store is the default below 256 KiB: writer, config, record, import."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid as uuid_mod
from pathlib import Path
from typing import Any

import bagmaker as bm
import h5py
import numpy as np
import pytest

from recorder import layout
from recorder.config import RecordConfig, config_from_mapping, load_config, parse_pack_below
from recorder.errors import ConfigError
from recorder.h5reader import ProjectReader
from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image

KIB = 1024


def sensorvault(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "recorder.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def run_json(*args: str | Path) -> dict[str, Any]:
    proc = sensorvault(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert isinstance(result, dict)
    return result


def layout_of(path: Path) -> tuple[int, int]:
    """(SEEREP image groups, packed images) of a file, read with plain h5py."""
    with h5py.File(path, "r") as f:
        groups = len(f[layout.GROUP_IMAGES])
        packed = 0
        if layout.PACKED_IMAGES in f:
            packed = int(f[layout.PACKED_IMAGES][layout.PACKED_INDEX].shape[0])
    return groups, packed


def _image(i: int, size: int) -> Image:
    data = np.full(size, i % 251, np.uint8).tobytes()
    return Image(
        uuid=str(uuid_mod.UUID(int=i + 1)),
        header=Header(1_700_000_000 * 10**9 + i, "camera", i),
        height=1,
        width=size,
        encoding="mono8",
        is_bigendian=False,
        step=size,
        data=data,
    )


# ---------------------------------------------------------------- the default itself
def test_one_default_for_writer_config_and_flags() -> None:
    assert layout.DEFAULT_PACK_BELOW == 256 * KIB
    assert RecordConfig().pack_below == layout.DEFAULT_PACK_BELOW
    assert load_config(None).pack_below == layout.DEFAULT_PACK_BELOW


def test_writer_default_packs_strictly_below_256_kib(tmp_path: Path) -> None:
    sizes = [10 * KIB, 256 * KIB - 1, 256 * KIB, 300 * KIB, 900 * KIB]
    images = [_image(i, s) for i, s in enumerate(sizes)]
    pid = str(uuid_mod.uuid4())
    path = tmp_path / layout.file_name(pid)
    with ProjectWriter(path, project_uuid=pid, name="p", frame_id="map") as w:
        for img in images:
            w.write_image(img)
    with h5py.File(path, "r") as f:
        assert sorted(f[layout.GROUP_IMAGES]) == sorted(i.uuid for i in images[2:])
    with ProjectReader(path) as r:
        assert r.packed_image_uuids() == sorted(i.uuid for i in images[:2])
        for img in images:
            got = r.read_image(img.uuid)
            assert bytes(np.asarray(got.data, np.uint8)) == img.data


def test_pack_below_zero_gives_every_image_its_seerep_group(tmp_path: Path) -> None:
    images = [_image(i, 100 + i) for i in range(5)]
    pid = str(uuid_mod.uuid4())
    path = tmp_path / layout.file_name(pid)
    with ProjectWriter(path, project_uuid=pid, name="p", frame_id="map", pack_below=0) as w:
        for img in images:
            w.write_image(img)
    assert layout_of(path) == (5, 0)
    with h5py.File(path, "r") as f:
        assert layout.GROUP_PACKED not in f


# ---------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("value", "n"),
    [("256KiB", 256 * KIB), ("1M", KIB * KIB), ("64K", 64 * KIB), (0, 0), ("0", 0), (4096, 4096)],
)
def test_config_pack_below_values(value: str | int, n: int) -> None:
    assert config_from_mapping({"pack_below": value}).pack_below == n
    assert parse_pack_below(value) == n


@pytest.mark.parametrize("value", [-1, "-5K", True, "lots", 1.5, "12X"])
def test_config_pack_below_rejects(tmp_path: Path, value: object) -> None:
    toml = tmp_path / "rec.toml"
    toml.write_text(f"pack_below = {json.dumps(value)}\n")
    with pytest.raises(ConfigError) as info:
        load_config(toml)
    assert "pack_below" in str(info.value) and str(toml) in str(info.value)


# ---------------------------------------------------------------- record / import
def _record(out: Path, *extra: str) -> Path:
    result = run_json(
        "record", "--source", "synthetic", "--cameras", "1", "--rate", "20", "--width", "64",
        "--height", "48", "--duration", "0.5", "--no-realtime", "--out", out, *extra,
    )  # fmt: skip
    (entry,) = result["files"]
    return Path(entry["path"])


def test_record_packs_small_images_by_default_and_flag_turns_it_off(tmp_path: Path) -> None:
    default = _record(tmp_path / "default")
    groups, packed = layout_of(default)
    assert groups == 0 and packed > 0  # 64x48 rgb8 = 9 KiB < 256 KiB
    seerep = _record(tmp_path / "seerep", "--pack-below", "0")
    groups, packed = layout_of(seerep)
    assert groups > 0 and packed == 0
    tiny = _record(tmp_path / "tiny", "--pack-below", "1KiB")  # 9 KiB images >= 1 KiB
    groups, packed = layout_of(tiny)
    assert groups > 0 and packed == 0
    for path in (default, seerep, tiny):
        with ProjectReader(path) as r:
            groups, packed = layout_of(path)
            assert (len(r.image_uuids()), len(r.packed_image_uuids())) == (groups, packed)


def test_import_flag_and_config_file(tmp_path: Path) -> None:
    bag = bm.write_ros2_bag(tmp_path / "bag", bm.camera_scene(3, detections=False))
    default = run_json("import", bag, "--out", tmp_path / "a")
    assert layout_of(Path(default["files"][0]["path"])) == (0, 6)  # raw + compressed images
    off = run_json("import", bag, "--out", tmp_path / "b", "--pack-below", "0")
    assert layout_of(Path(off["files"][0]["path"])) == (6, 0)
    toml = tmp_path / "rec.toml"
    toml.write_text('pack_below = "0"\n')
    from_file = run_json("import", bag, "--out", tmp_path / "c", "--config", toml)
    assert layout_of(Path(from_file["files"][0]["path"])) == (6, 0)
    flag_wins = run_json(
        "import", bag, "--out", tmp_path / "d", "--config", toml, "--pack-below", "256KiB"
    )
    assert layout_of(Path(flag_wins["files"][0]["path"])) == (0, 6)


@pytest.mark.parametrize("value", ["-1", "lots", "1.2.3K"])
def test_bad_pack_below_flag_is_one_line_usage_error(tmp_path: Path, value: str) -> None:
    proc = sensorvault(
        "record", "--source", "synthetic", "--out", tmp_path, "--pack-below", value
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--pack-below" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and not list(tmp_path.iterdir())


# ---------------------------------------------------------------- labels after the image
def test_labels_move_a_packed_image_into_its_seerep_group(tmp_path: Path) -> None:
    """A detection arriving after its (small, packed) image: pending or already in a
    written block, the image moves to /images/<uuid> with its labels, nothing is lost."""
    from recorder.model import Label

    images = [_image(i, 1000 + i) for i in range(6)]
    pid = str(uuid_mod.uuid4())
    path = tmp_path / layout.file_name(pid)
    lab = [Label(category="people", name="person", confidence=0.5)]
    with ProjectWriter(path, project_uuid=pid, name="p", frame_id="map") as w:
        for img in images[:3]:
            w.write_image(img)
        w.flush()  # block 0 in the file: images 0..2
        for img in images[3:]:
            w.write_image(img)  # pending
        w.add_labels(images[1].uuid, "image", lab)  # in a written block
        w.add_labels(images[4].uuid, "image", lab)  # still pending
        w.add_labels(images[4].uuid, "image", lab)  # now a group: merged
    moved = sorted([images[1].uuid, images[4].uuid])
    with h5py.File(path, "r") as f:
        assert sorted(f[layout.GROUP_IMAGES]) == moved
        assert sorted(f[layout.PACKED_IMAGES][layout.PACKED_SUPERSEDED][()].tolist()) == [
            images[1].uuid.encode()
        ]
    with ProjectReader(path) as r:
        assert r.image_uuids() == moved
        assert r.packed_image_uuids() == sorted(
            i.uuid for i in images if i.uuid not in moved
        )
        for img in images:
            got = r.read_image(img.uuid)
            assert bytes(np.asarray(got.data, np.uint8)) == img.data
            assert got.header == img.header and got.width == img.width
            n = {images[1].uuid: 1, images[4].uuid: 2}.get(img.uuid, 0)
            assert [lb.name for lb in got.labels] == ["person"] * n
        tables = r.index_tables()
        assert sorted(u.decode() for u in tables.images[layout.COL_UUID]) == sorted(
            i.uuid for i in images
        )
        scanned = r.scan_tables()[0]
        assert sorted(u.decode() for u in scanned[layout.COL_UUID]) == sorted(
            i.uuid for i in images
        )


def test_labels_added_after_the_mission_move_a_packed_image_too(tmp_path: Path) -> None:
    from recorder.h5writer import add_labels_to_file
    from recorder.model import Label

    images = [_image(i, 2000 + i) for i in range(3)]
    pid = str(uuid_mod.uuid4())
    path = tmp_path / layout.file_name(pid)
    with ProjectWriter(path, project_uuid=pid, name="p", frame_id="map") as w:
        for img in images:
            w.write_image(img)
    assert add_labels_to_file(path, images[2].uuid, [Label("review", "checked")]) == "image"
    assert add_labels_to_file(path, images[2].uuid, [Label("review", "again")]) == "image"
    with ProjectReader(path) as r:
        assert r.image_uuids() == [images[2].uuid]
        assert r.packed_image_uuids() == sorted(i.uuid for i in images[:2])
        got = r.read_image(images[2].uuid)
        assert bytes(np.asarray(got.data, np.uint8)) == images[2].data
        assert got.header == images[2].header
        assert [lb.name for lb in got.labels] == ["checked", "again"]
        assert len(r.index_tables().images) == 3
    from recorder.errors import LayoutError

    with pytest.raises(LayoutError):
        add_labels_to_file(path, str(uuid_mod.uuid4()), [Label("review", "x")])
