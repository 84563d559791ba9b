"""`sensorvault import` end to end: real ROS 1 bags, ROS 2 .mcap / .db3, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import bagmaker as bm
import h5py
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from recorder import layout
from recorder import ros_types as rt
from recorder.h5reader import ProjectReader
from tests.testdata import LUMINAR, TILT


def sensorvault(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "recorder.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def import_json(*args: str | Path) -> dict[str, Any]:
    proc = sensorvault("import", *args, "--json")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    result = json.loads(proc.stdout)  # exactly one JSON object on stdout
    assert isinstance(result, dict)
    return result


def only_file(result: dict[str, Any]) -> Path:
    files = result["files"]
    assert len(files) == 1
    path = Path(files[0]["path"])
    assert path.exists()
    assert layout.project_uuid_from_filename(path.name) == files[0]["project_uuid"]
    return path


def bag_messages(path: Path, topic: str) -> list[Any]:
    with AnyReader([path], default_typestore=rt.ROS1_TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]


def numpy_bbox(msg: Any) -> np.ndarray:
    """min x,y,z / max x,y,z of the finite points, computed straight from the raw blob."""
    fields = {f.name: f for f in msg.fields}
    assert all(fields[a].datatype == 7 for a in "xyz")  # float32
    dtype = np.dtype(
        {
            "names": ["x", "y", "z"],
            "formats": [">f4" if msg.is_bigendian else "<f4"] * 3,
            "offsets": [fields[a].offset for a in "xyz"],
            "itemsize": msg.point_step,
        }
    )
    raw = np.asarray(msg.data, dtype=np.uint8)
    rows = raw.reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step]
    pts = np.frombuffer(rows.tobytes(), dtype=dtype)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float32)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    return np.concatenate([xyz.min(axis=0), xyz.max(axis=0)]).astype(np.float32)


def test_import_luminar_pointclouds(tmp_path: Path) -> None:
    result = import_json(LUMINAR, "--out", tmp_path / "out", "--project-frame", "/map")
    path = only_file(result)
    topics = result["topics"]
    assert topics["/luminar_pointcloud"]["written"] == 5
    assert topics["/base_scan"]["skipped"] == 5  # LaserScan is not recorded
    assert result["dropped"] == 0
    expected = {  # stamp -> bbox from the raw points
        m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: numpy_bbox(m)
        for m in bag_messages(LUMINAR, "/luminar_pointcloud")
    }
    with ProjectReader(path) as reader:
        info = reader.info()
        assert info.name == "embag_luminar_pointcloud"
        assert info.frame_id == "map"
        assert info.closed_cleanly
        uuids = reader.pointcloud_uuids()
        assert len(uuids) == 5
        for uuid in uuids:
            pc = reader.read_pointcloud(uuid)
            assert pc.header.frame_id == "luminar_lidar"
            np.testing.assert_array_equal(pc.boundingbox, expected[pc.header.stamp_ns])
    with h5py.File(path, "r") as f:
        for uuid in uuids:
            frame = f[layout.GROUP_POINTCLOUDS][uuid].attrs[layout.ATTR_FRAME_ID]
            assert not str(frame).startswith("/")


def test_import_tilt_laser_transforms(tmp_path: Path) -> None:
    result = import_json(TILT, "--out", tmp_path / "out", "--project-name", "tilt")
    path = only_file(result)
    assert result["topics"]["/tf"]["received"] == 711
    assert result["topics"]["/tf"]["written"] == 711
    expected: Counter[tuple[str, str]] = Counter()
    for m in bag_messages(TILT, "/tf"):
        for tr in m.transforms:
            expected[(tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))] += 1
    with h5py.File(path, "r") as f:
        assert f.attrs[layout.ATTR_PROJECT_NAME] == "tilt"
        got: Counter[tuple[str, str]] = Counter()
        for name, g in f[layout.GROUP_TF].items():
            parent = str(g.attrs[layout.ATTR_PARENT_FRAME])
            child = str(g.attrs[layout.ATTR_CHILD_FRAME])
            assert not parent.startswith("/") and not child.startswith("/")
            assert "/" not in name
            got[(parent, child)] = int(g.attrs[layout.ATTR_TF_SIZE])
    assert got == expected
    assert sum(expected.values()) == 711  # (tilt_base, tilt_axis) 355 + 2 x 178


def test_import_two_ros1_bags_into_one_project(tmp_path: Path) -> None:
    result = import_json(
        LUMINAR, TILT, "--out", tmp_path / "out", "--topic", "/tf", "--topic", "/luminar_pointcloud"
    )
    path = only_file(result)
    assert set(result["topics"]) == {"/tf", "/luminar_pointcloud"}
    with ProjectReader(path) as reader:
        assert len(reader.pointcloud_uuids()) == 5
        assert sum(len(s.stamps_ns) for s in reader.transforms()) == 711


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_import_ros2_bag(tmp_path: Path, storage: str) -> None:
    folder = bm.write_ros2_bag(tmp_path / "bag", bm.camera_scene(5), storage)
    suffix = ".mcap" if storage == "mcap" else ".db3"
    (bag_file,) = folder.glob(f"*{suffix}")
    result = import_json(bag_file, "--out", tmp_path / "out")
    path = only_file(result)
    topics = result["topics"]
    assert topics["/camera/color/image_raw"]["written"] == 5
    assert topics["/camera/color/image_raw/compressed"]["written"] == 5
    assert topics["/lidar/points"]["written"] == 5
    assert topics["/camera/color/camera_info"] == {
        "received": 5,
        "written": 1,
        "skipped": 4,
        "unsupported": 0,  # duplicate CameraInfo, not an unsupported type
        "dropped": 0,
        "bad": 0,
        "bytes": topics["/camera/color/camera_info"]["bytes"],
    }
    assert topics["/chatter"]["skipped"] == topics["/chatter"]["unsupported"] == 5
    with ProjectReader(path) as reader:
        assert len(reader.image_uuids()) == 10
        assert len(reader.pointcloud_uuids()) == 5
        (ci_uuid,) = reader.intrinsics_uuids()
        for uuid in reader.image_uuids():
            img = reader.read_image(uuid, with_data=False)
            assert img.camera_intrinsics_uuid == ci_uuid
            assert [lb.name for lb in img.labels] == ["person"]
        for uuid in reader.pointcloud_uuids():
            assert [lb.name for lb in reader.read_pointcloud(uuid, with_data=False).labels] == [
                "car"
            ]
        static = [s for s in reader.transforms() if s.static]
        assert {(s.parent, s.child) for s in static} == {
            ("base_link", bm.CAMERA_FRAME),
            ("base_link", bm.LIDAR_FRAME),
        }


def test_import_without_json_prints_a_summary(tmp_path: Path) -> None:
    proc = sensorvault("import", LUMINAR, "--out", tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    (h5,) = (tmp_path / "out").glob("*.h5")
    assert str(h5) in proc.stdout


# ---------------------------------------------------------------- bad input
def _bad(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0]
    assert proc.stdout == ""


def test_missing_bag(tmp_path: Path) -> None:
    _bad(sensorvault("import", tmp_path / "nope.bag", "--out", tmp_path / "o"), "nope.bag")
    assert not (tmp_path / "o").exists()


def test_unreadable_bag(tmp_path: Path) -> None:
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"this is not a rosbag\n" * 100)
    _bad(sensorvault("import", junk, "--out", tmp_path / "o", "--json"), "junk.bag")
    assert not (tmp_path / "o").exists()  # nothing created for a bag that cannot be read


def test_unknown_topic(tmp_path: Path) -> None:
    _bad(sensorvault("import", LUMINAR, "--out", tmp_path / "o", "--topic", "/nope"), "/nope")


def test_bad_flag_value(tmp_path: Path) -> None:
    _bad(sensorvault("import", LUMINAR, "--out", tmp_path / "o", "--max-size", "lots"), "lots")


def test_out_dir_not_writable(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _bad(sensorvault("import", LUMINAR, "--out", blocker / "sub"), str(blocker))
    _bad(sensorvault("import", LUMINAR, "--out", blocker), "not a directory")
    assert blocker.read_text() == "x"


def test_missing_out(tmp_path: Path) -> None:
    _bad(sensorvault("import", LUMINAR), "--out")


def test_bad_config_file(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("flush_interval = -1\n")
    _bad(sensorvault("import", LUMINAR, "--out", tmp_path / "o", "--config", cfg), "flush_interval")


def test_import_split_by_max_duration_of_log_time(tmp_path: Path) -> None:
    """17.7 s of bag in parts of at most 5 s of log time: 4 complete parts."""
    result = import_json(TILT, "--out", tmp_path / "out", "--max-duration", "5", "--topic", "/tf")
    files = result["files"]
    assert len(files) == 4
    missions, rows = set(), 0
    for k, entry in enumerate(files):
        with ProjectReader(entry["path"]) as reader:
            info = reader.info()
            assert info.closed_cleanly and info.part == k
            missions.add(info.mission)
            series = reader.transforms()
            assert {(s.parent, s.child) for s in series} == {
                ("tilt_base", "tilt_axis"),
                ("tilt_axis", "camera"),
                ("tilt_axis", "laser"),
            }
            stamps = np.concatenate([s.stamps_ns for s in series])
            assert (stamps.max() - stamps.min()) / 1e9 < 5.0 + 0.5
            rows += sum(len(s.stamps_ns) for s in series)
    assert len(missions) == 1
    # every new part starts with the newest transform of each of the 3 pairs
    assert rows == 711 + 3 * (len(files) - 1)


def _lero_like_bag(path: Path, frames: int) -> dict[str, list[tuple[int, Any]]]:
    """Two cameras (one 640x480, above the packing size; one small, packed) with CameraInfo,
    /tf at every frame and /tf_static once; returns the written messages per topic."""
    from rosbags.rosbag1 import Writer as Writer1

    ts = rt.ROS1_TYPESTORE
    sizes = {"cam_big": (640, 480), "cam_small": (32, 24)}
    sent: dict[str, list[tuple[int, Any]]] = {}
    with Writer1(path) as w:
        conns: dict[str, Any] = {}

        def put(topic: str, msgtype: str, t: int, msg: Any) -> None:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, bytes(ts.serialize_ros1(msg, msgtype)))
            sent.setdefault(topic, []).append((t, msg))

        static = [bm.transform_stamped(bm.T0, "base_link", f"{c}_optical", (0.1, 0, 0.5),
                                       (0, 0, 0, 1), ros1=True) for c in sizes]  # fmt: skip
        put("/tf_static", rt.TF_MESSAGE, bm.T0, bm.tf_msg(static, True))
        for i in range(frames):
            t = bm.T0 + 1 + i * 66_000_000
            tf = bm.transform_stamped(t, "map", "base_link", (i * 0.1, 0, 0), (0, 0, 0, 1),
                                      ros1=True)  # fmt: skip
            put("/tf", rt.TF_MESSAGE, t, bm.tf_msg([tf], True))
            for k, (cam, (width, height)) in enumerate(sizes.items()):
                frame = f"{cam}_optical"
                info = bm.camera_info_msg(t, frame, width=width, height=height, fx=500.0,
                                          fy=500.0, ros1=True)  # fmt: skip
                put(f"/{cam}/color/camera_info", rt.CAMERA_INFO, t + 10 + k, info)
                img = ts.types[rt.IMAGE](
                    header=bm.header(t, frame, True, i), height=height, width=width,
                    encoding="rgb8", is_bigendian=0, step=width * 3,
                    data=bm.pixels(width, height, 3, i + k).reshape(-1),
                )  # fmt: skip
                put(f"/{cam}/color/image_raw", rt.IMAGE, t + 20 + k, img)
    return sent


def test_import_ros1_camera_bag_pixels_intrinsics_and_tf(tmp_path: Path) -> None:
    """The ROS 1 fast path (chunks sliced from the bag, Images parsed by hand in the
    reading thread) stores exactly what rosbags decodes: pixels, headers, linkage."""
    import uuid as uuid_mod

    sent = _lero_like_bag(tmp_path / "lero.bag", frames=6)
    result = import_json(tmp_path / "lero.bag", "--out", tmp_path / "out")
    path = only_file(result)
    topics = result["topics"]
    for cam in ("cam_big", "cam_small"):
        assert topics[f"/{cam}/color/image_raw"]["written"] == 6
        info = topics[f"/{cam}/color/camera_info"]
        assert (info["written"], info["skipped"], info["bad"]) == (1, 5, 0)
    assert topics["/tf"]["written"] == 6 and topics["/tf_static"]["written"] == 1
    assert result["dropped"] == 0 and result["bad"] == 0
    with ProjectReader(path) as reader:
        uuids = reader.image_uuids() + reader.packed_image_uuids()
        assert len(uuids) == len(set(uuids)) == 12
        assert all(uuid_mod.UUID(u).version == 4 for u in uuids)
        intrinsics = {reader.read_intrinsics(u).header.frame_id: u
                      for u in reader.intrinsics_uuids()}  # fmt: skip
        assert set(intrinsics) == {"cam_big_optical", "cam_small_optical"}
        stored = {}
        for u in uuids:
            img = reader.read_image(u)
            assert img.camera_intrinsics_uuid == intrinsics[img.header.frame_id]
            stored[(img.header.frame_id, img.header.stamp_ns)] = img
        for cam in ("cam_big", "cam_small"):
            for _, msg in sent[f"/{cam}/color/image_raw"]:
                img = stored[(f"{cam}_optical", convert_stamp(msg.header.stamp))]
                assert (img.width, img.height, img.step, img.encoding) == (
                    msg.width, msg.height, msg.step, msg.encoding
                )  # fmt: skip
                assert img.header.seq == msg.header.seq
                assert bytes(np.asarray(img.data, np.uint8)) == bytes(msg.data)
        series = {(s.parent, s.child): s for s in reader.transforms()}
        assert len(series[("map", "base_link")].stamps_ns) == 6
        assert series[("base_link", "cam_big_optical")].static


def convert_stamp(stamp: Any) -> int:
    return layout.stamp_to_ns(int(stamp.sec), int(stamp.nanosec))
