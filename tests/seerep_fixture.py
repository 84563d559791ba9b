"""A project file as SEEREP's own C++ writers leave it, written with PLAIN h5py.

Deliberately independent of ``recorder.layout``: names and dtypes are spelled out here as
SEEREP writes them (``seerep-hdf5-layout.md``), including its quirks: ``stamp_seconds`` as
int32 (and uint64 on one group), no ``header_seq`` on one image, no ``max_viewing_distance``,
no confidence dataset, an old ``labelGeneral_*`` dataset, a fixed-length ASCII string
attribute, unsorted tf rows and a tf dataset longer than its ``size`` attribute, no summary
group.

``write_seerep_file(path)`` returns a dict describing exactly what it wrote, so tests compare
what ``ProjectReader`` returns against it.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import h5py
import numpy as np

STR = h5py.string_dtype("utf-8")

IMAGE_1 = "11111111-1111-4111-8111-111111111111"
IMAGE_2 = "22222222-2222-4222-8222-222222222222"
INTRINSICS = "33333333-3333-4333-8333-333333333333"
CLOUD = "44444444-4444-4444-8444-444444444444"
INSTANCE = "55555555-5555-4555-8555-555555555555"


def _labels(g: h5py.Group, cat: str, names: list[str], instances: list[str]) -> None:
    g.create_dataset(f"label_{cat}", data=np.array(names, dtype=STR))
    g.create_dataset(f"labelIdDatumaro_{cat}", data=np.arange(len(names), dtype=np.int32))
    g.create_dataset(f"labelInstances_{cat}", data=np.array(instances, dtype=STR))
    g.create_dataset(
        f"labelInstancesIdDatumaro_{cat}", data=np.arange(len(instances), dtype=np.int32) + 10
    )
    g.create_dataset(f"datumaroJson_{cat}", data="{}", dtype=STR)


def write_seerep_file(path: str | Path) -> dict[str, Any]:
    """Write a SEEREP-style project at ``path``; return what was written."""
    path = Path(path)
    rng = np.random.default_rng(7)
    out: dict[str, Any] = {
        "path": path,
        "name": "seerep-project",
        "frame_id": "map",
        "images": {},
        "intrinsics": {},
        "pointclouds": {},
        "transforms": [],
    }
    with h5py.File(path, "w") as f:
        f.attrs["projectname"] = out["name"]
        f.attrs["projectframeid"] = "map"

        ci = f.create_group(f"cameraintrinsics/{INTRINSICS}")
        k = np.array([525.0, 0, 319.5, 0, 525.0, 239.5, 0, 0, 1])
        ci.attrs["stamp_seconds"] = np.int32(1_600_000_000)
        ci.attrs["stamp_nanos"] = np.int32(5)
        ci.attrs["frame_id"] = "camera"
        ci.attrs["header_seq"] = np.uint32(1)
        ci.attrs["height"] = np.uint32(480)
        ci.attrs["width"] = np.uint32(640)
        ci.attrs["distortion_model"] = "plumb_bob"
        ci.attrs["distortion"] = np.zeros(5)
        ci.attrs["intrinsic_matrix"] = k
        ci.attrs["rectification_matrix"] = np.eye(3).reshape(-1)
        ci.attrs["projection_matrix"] = np.zeros(12)
        ci.attrs["binning_x"] = np.uint32(0)
        ci.attrs["binning_y"] = np.uint32(0)
        for n in ("x_offset", "y_offset", "height", "width"):
            ci.attrs[f"region_of_interest/{n}"] = np.uint32(0)
        ci.attrs["region_of_interest/do_rectify"] = False
        out["intrinsics"][INTRINSICS] = {
            "stamp_ns": 1_600_000_000 * 10**9 + 5,
            "frame_id": "camera",
            "height": 480,
            "width": 640,
            "k": k,
            "max_viewing_distance": None,  # absent: reader uses its default
        }

        image_stamps: list[tuple[str, np.integer[Any], int, bool]] = [
            (IMAGE_1, np.int32(1_600_000_001), 7, True),
            (IMAGE_2, np.uint64(1_600_000_002), 0, False),
        ]
        for uid, stamp_sec, seq, with_seq in image_stamps:
            g = f.create_group(f"images/{uid}")
            g.attrs["stamp_seconds"] = stamp_sec
            g.attrs["stamp_nanos"] = np.int32(250)
            g.attrs["frame_id"] = "/camera"  # ROS 1 style leading slash
            if with_seq:
                g.attrs["header_seq"] = np.uint32(seq)
            g.attrs["height"] = np.uint32(4)
            g.attrs["width"] = np.uint32(5)
            g.attrs["step"] = np.uint32(15)
            g.attrs["encoding"] = np.bytes_("rgb8")  # fixed-length ASCII string
            g.attrs["is_bigendian"] = False
            g.attrs["camera_intrinsics_uuid"] = INTRINSICS
            data = rng.integers(0, 256, 60, dtype=np.uint8)
            g.create_dataset("rawdata", data=data)
            labels = []
            if uid == IMAGE_1:
                _labels(g, "objects", ["car", "person"], [INSTANCE, str(uuid.UUID(int=9))])
                _labels(g, "weather", ["sunny"], [])
                g.create_dataset("labelGeneral_old", data=np.array(["ignored"], dtype=STR))
                labels = [
                    ("objects", "car", INSTANCE, 0, 10),
                    ("objects", "person", str(uuid.UUID(int=9)), 1, 11),
                    ("weather", "sunny", "", 0, -1),
                ]
            out["images"][uid] = {
                "stamp_ns": int(stamp_sec) * 10**9 + 250,
                "frame_id": "camera",
                "seq": seq,
                "height": 4,
                "width": 5,
                "step": 15,
                "encoding": "rgb8",
                "intrinsics": INTRINSICS,
                "data": data.tobytes(),
                "labels": labels,
            }

        pc = f.create_group(f"pointclouds/{CLOUD}")
        pts = rng.normal(size=(10, 3)).astype(np.float32)
        pc.attrs["stamp_seconds"] = np.int32(1_600_000_003)
        pc.attrs["stamp_nanos"] = np.int32(0)
        pc.attrs["frame_id"] = "lidar"
        pc.attrs["header_seq"] = np.uint32(3)
        pc.attrs["height"] = np.uint32(1)
        pc.attrs["width"] = np.uint32(10)
        pc.attrs["point_step"] = np.uint32(12)
        pc.attrs["row_step"] = np.uint32(120)
        pc.attrs["is_bigendian"] = False
        pc.attrs["is_dense"] = True
        pc.attrs["field_name"] = np.array(["x", "y", "z"], dtype=STR)
        pc.attrs["field_offset"] = np.array([0, 4, 8], dtype=np.uint32)
        pc.attrs["field_datatype"] = np.array([7, 7, 7], dtype=np.uint8)
        pc.attrs["field_count"] = np.array([1, 1, 1], dtype=np.uint32)
        bbox = np.concatenate([pts.min(axis=0), pts.max(axis=0)]).astype(np.float32)
        pc.attrs["boundingbox"] = bbox
        pc.create_dataset("points", data=np.frombuffer(pts.tobytes(), dtype=np.uint8))
        _labels(pc, "ground", ["grass"], [])
        out["pointclouds"][CLOUD] = {
            "stamp_ns": 1_600_000_003 * 10**9,
            "frame_id": "lidar",
            "width": 10,
            "bbox": bbox,
            "data": pts.tobytes(),
            "labels": [("ground", "grass", "", 0, -1)],
        }

        # tf: rows written out of order; 4 rows stored but size says 3 are valid
        tf = f.create_group("tf/map_base_link")
        tf.attrs["PARENT_FRAME"] = "map"
        tf.attrs["CHILD_FRAME"] = "base_link"
        tf.attrs["size"] = np.uint64(3)
        times = np.array([[12, 0], [10, 500], [11, 0], [99, 0]], dtype=np.int64)
        trans = np.array([[2.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0], [9.0, 9, 9]])
        rots = np.tile(np.array([0.0, 0, 0, 1]), (4, 1))
        tf.create_dataset("time", data=times, maxshape=(None, 2), chunks=(16, 2))
        tf.create_dataset("translation", data=trans, maxshape=(None, 3), chunks=(16, 3))
        tf.create_dataset("rotation", data=rots, maxshape=(None, 4), chunks=(16, 4))
        out["transforms"].append(
            {
                "parent": "map",
                "child": "base_link",
                "static": False,
                "stamps_ns": [10 * 10**9 + 500, 11 * 10**9, 12 * 10**9],
                "x": [0.0, 1.0, 2.0],
            }
        )
        st = f.create_group("tf_static/base_link_camera")
        st.attrs["PARENT_FRAME"] = "base_link"
        st.attrs["CHILD_FRAME"] = "camera"
        st.attrs["size"] = np.uint64(1)
        st.create_dataset("time", data=np.array([[0, 0]], np.int64), maxshape=(None, 2))
        st.create_dataset("translation", data=np.array([[0.1, 0, 0.5]]), maxshape=(None, 3))
        st.create_dataset("rotation", data=np.array([[0.0, 0, 0, 1]]), maxshape=(None, 4))
        out["transforms"].append(
            {"parent": "base_link", "child": "camera", "static": True, "stamps_ns": [0], "x": [0.1]}
        )
    return out
