"""A small, fully known project written with the recorder's ProjectWriter (server tests).

Scene (project frame ``map``)::

    map -> odom        static, identity
    odom -> base_link  two samples: at T0 x=0, at T0+10 s x=10 (linear in between)
    base_link -> camera static, +1 m up, identity rotation (the camera looks up, +z)
    base_link -> lidar  static, +0.5 m up

- 5 images (camera, 64x48 rgb8) at T0 + 0, 2, 4, 6, 8 s; label ``detections``: even -> person,
  odd -> car; image 0 also has instance ``INSTANCE``.
- 1 image at T0 + 20 s: outside the tf range -> missing tf.
- 3 point clouds (lidar, bbox +-1 m) at T0 + 1, 3, 5 s, label ``objects``: tree.
- optionally 1 big image (``big_bytes`` of rawdata) at T0 + 9 s, for the message-size limit.
"""

from __future__ import annotations

import uuid as uuid_mod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recorder import layout
from recorder.h5writer import ProjectWriter
from recorder.model import (
    CameraIntrinsics,
    Header,
    Image,
    Label,
    PointCloud,
    PointField,
    Transform,
)

T0 = 1_700_000_000_000_000_000
SEC = 1_000_000_000
INSTANCE = "0b7e1c56-2a3f-4b8e-9d61-5f0e2c1a9b33"


def _uuid(seed: str) -> str:
    return str(uuid_mod.uuid5(uuid_mod.NAMESPACE_URL, f"sensorvault-test/{seed}"))


@dataclass
class Scene:
    project: str
    path: Path
    name: str
    intrinsics: str
    images: list[str] = field(default_factory=list)  # the 5 images with tf, in stamp order
    image_stamps: list[int] = field(default_factory=list)
    missing_tf_image: str = ""
    big_image: str = ""
    clouds: list[str] = field(default_factory=list)
    cloud_stamps: list[int] = field(default_factory=list)

    @property
    def all_data(self) -> list[str]:
        extra = [u for u in (self.missing_tf_image, self.big_image) if u]
        return [*self.images, *extra, *self.clouds]


def write_scene(folder: Path, seed: str = "a", *, big_bytes: int = 0, name: str = "") -> Scene:
    project = _uuid(f"project/{seed}")
    path = folder / layout.file_name(project)
    scene = Scene(project, path, name or f"scene {seed}", _uuid(f"{seed}/intrinsics"))
    with ProjectWriter(path, project_uuid=project, name=scene.name, frame_id="map") as w:
        w.write_transform(Transform(T0, "map", "odom", (0, 0, 0), (0, 0, 0, 1), static=True))
        w.write_transform(Transform(T0, "base_link", "camera", (0, 0, 1), (0, 0, 0, 1), True))
        w.write_transform(Transform(T0, "base_link", "lidar", (0, 0, 0.5), (0, 0, 0, 1), True))
        w.write_transform(Transform(T0, "odom", "base_link", (0, 0, 0), (0, 0, 0, 1)))
        w.write_transform(Transform(T0 + 10 * SEC, "odom", "base_link", (10, 0, 0), (0, 0, 0, 1)))
        w.write_intrinsics(
            CameraIntrinsics(
                uuid=scene.intrinsics,
                header=Header(T0, "camera"),
                height=48,
                width=64,
                distortion_model="plumb_bob",
                distortion=np.zeros(5),
                k=np.array([50.0, 0, 32, 0, 50.0, 24, 0, 0, 1]),
                r=np.eye(3).reshape(9),
                p=np.array([50.0, 0, 32, 0, 0, 50.0, 24, 0, 0, 0, 1, 0]),
                max_viewing_distance=5.0,
            )
        )

        def image(uid: str, stamp: int, labels: list[Label], h: int = 48, wd: int = 64) -> None:
            data = (np.arange(h * wd * 3, dtype=np.uint32) % 251).astype(np.uint8)
            w.write_image(
                Image(
                    uuid=uid,
                    header=Header(stamp, "camera"),
                    height=h,
                    width=wd,
                    encoding="rgb8",
                    is_bigendian=False,
                    step=wd * 3,
                    data=data,
                    camera_intrinsics_uuid=scene.intrinsics,
                    labels=labels,
                )
            )

        for i in range(5):
            uid = _uuid(f"{seed}/image/{i}")
            stamp = T0 + 2 * i * SEC
            labels = [
                Label(
                    "detections",
                    "person" if i % 2 == 0 else "car",
                    INSTANCE if i == 0 else "",
                    0.9,
                )
            ]
            image(uid, stamp, labels)
            scene.images.append(uid)
            scene.image_stamps.append(stamp)
        scene.missing_tf_image = _uuid(f"{seed}/image/late")
        image(scene.missing_tf_image, T0 + 20 * SEC, [])
        if big_bytes:
            scene.big_image = _uuid(f"{seed}/image/big")
            side = int(np.ceil(np.sqrt(big_bytes / 3)))
            image(scene.big_image, T0 + 9 * SEC, [], h=side, wd=side)

        fields = [PointField(n, 4 * k, 7, 1) for k, n in enumerate("xyz")]
        for i in range(3):
            uid = _uuid(f"{seed}/cloud/{i}")
            stamp = T0 + (2 * i + 1) * SEC
            pts = np.array([[-1, -1, -1], [1, 1, 1], [0.5, -0.5, 0]], dtype=np.float32)
            w.write_pointcloud(
                PointCloud(
                    uuid=uid,
                    header=Header(stamp, "lidar"),
                    height=1,
                    width=3,
                    fields=fields,
                    is_bigendian=False,
                    point_step=12,
                    row_step=36,
                    data=pts.tobytes(),
                    is_dense=True,
                    boundingbox=np.array([-1, -1, -1, 1, 1, 1], dtype=np.float32),
                    labels=[Label("objects", "tree")],
                )
            )
            scene.clouds.append(uid)
            scene.cloud_stamps.append(stamp)
    return scene
