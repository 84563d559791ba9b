"""Decode envelopes, turn them into records and hand them to a sink, in a valid order.

Pure logic: no files, no sockets. The rules:

- **Intrinsics dedup.** Identical CameraInfo (``CameraIntrinsics.content_key``) maps to one
  intrinsics group whose uuid stays stable; a change of content makes a new group (and a
  change back reuses the old one).
- **Camera linkage.** A CameraInfo on ``/ns/camera_info`` names the camera ``/ns``; images on
  topics under ``/ns/`` (``/ns/image_raw``, ``/ns/image_raw/compressed``) reference its
  intrinsics (the longest matching namespace wins); otherwise the camera whose CameraInfo
  has the image's frame id; a root ``/camera_info`` matches last.
- **Hold.** SEEREP requires ``camera_intrinsics_uuid``: an image of a camera without
  CameraInfo is held (per camera, at most :data:`HOLD_MAX_STAMP_NS` of stamps,
  :data:`HOLD_MAX_IMAGES` images, :data:`HOLD_MAX_WALL_NS` of wall time) until one arrives.
  On overflow or at :meth:`MessageRouter.close` the held images are written against
  placeholder intrinsics (90 degree horizontal field of view from the image size, marked
  ``estimated``) and later images of that camera go straight to the placeholder until a
  CameraInfo shows up. A CameraInfo whose K is unusable (zero focal length) also becomes
  estimated intrinsics of its size.
- **Detections -> labels.** vision_msgs Detection2DArray labels go to the image(s),
  Detection3DArray labels to the point cloud(s) with the same header stamp and frame id:
  added with ``sink.add_labels`` when the datum is already written, else kept (bounded by
  :data:`LABEL_WINDOW_NS` of data stamps and :data:`MAX_LABEL_GROUPS`) and put into the
  record when it arrives. Groups that never found their datum are counted ``unmatched``.
- Unsupported types are counted, bad payloads are counted; neither ever raises. Errors of
  the sink (disk full, ...) do propagate.
"""

from __future__ import annotations

import time
import uuid as uuid_mod
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final

from recorder import convert, layout, ros_types
from recorder.envelope import Envelope
from recorder.errors import DecodeError
from recorder.model import CameraIntrinsics, Header, Image, Label, PointCloud, Transform
from recorder.sink import KIND_IMAGE, KIND_POINTCLOUD, Sink

HOLD_MAX_STAMP_NS: Final = 2_000_000_000
HOLD_MAX_IMAGES: Final = 64
HOLD_MAX_WALL_NS: Final = 10_000_000_000
LABEL_WINDOW_NS: Final = 5_000_000_000
MAX_LABEL_GROUPS: Final = 4096
MAX_WRITTEN_KEYS: Final = 8192

# Topic suffixes of image_transport plugins: /ns/image_raw/compressed is camera /ns.
_TRANSPORT_SUFFIXES: Final = ("compressed", "compressedDepth", "theora", "zstd", "ffmpeg")

# Per-topic counters. written + skipped + bad (+ pending) = messages routed; unsupported is
# the part of skipped with an unsupported type; estimated counts images written against
# estimated intrinsics; unmatched counts label groups that never found their datum.
COUNTERS: Final = ("written", "skipped", "unsupported", "bad", "pending", "estimated", "unmatched")

_CONVERT_ERRORS: Final = (
    DecodeError,
    AttributeError,
    TypeError,
    ValueError,
    KeyError,
    IndexError,
    OverflowError,
)


# The on_outcome counter of a message whose type is not recorded (counted as skipped too).
OUTCOME_UNSUPPORTED: Final = "unsupported"


class RouteResult(StrEnum):
    WRITTEN = "written"  # records reached the sink
    SKIPPED = "skipped"  # understood, nothing new to store (duplicate CameraInfo, empty tf)
    SKIPPED_UNSUPPORTED = "skipped_unsupported"  # a type the recorder does not record
    BAD = "bad"  # could not be decoded or converted
    HELD = "held"  # kept until its camera's CameraInfo / its labels' datum arrives

    @property
    def counter(self) -> str | None:
        """The ``recorder.stats`` counter of this outcome (None: not final yet)."""
        return _STATS_COUNTER[self]


_STATS_COUNTER: Final[dict[RouteResult, str | None]] = {
    RouteResult.WRITTEN: "written",
    RouteResult.SKIPPED: "skipped",
    RouteResult.SKIPPED_UNSUPPORTED: "skipped",
    RouteResult.BAD: "bad",
    RouteResult.HELD: None,
}


@dataclass(slots=True)
class RouterCounts:
    """What :meth:`MessageRouter.close` returns."""

    per_topic: dict[str, dict[str, int]]
    written: int
    skipped: int
    unsupported: int
    bad: int
    estimated_images: int
    placeholder_intrinsics: int
    unmatched_label_groups: int
    unmatched_labels: int


@dataclass(slots=True)
class ReplayState:
    """Records a new file of a split mission needs before any data."""

    intrinsics: list[CameraIntrinsics]
    static_transforms: list[Transform]
    dynamic_transforms: list[Transform]


@dataclass(slots=True)
class _Camera:
    name: str  # namespace of the CameraInfo topic
    frame_id: str
    intrinsics: CameraIntrinsics


@dataclass(slots=True)
class _Held:
    topic: str
    image: Image
    wall_ns: int


@dataclass(slots=True)
class _DetectionMessage:
    topic: str
    open_groups: int = 0
    matched: bool = False


@dataclass(slots=True)
class _LabelGroup:
    kind: str
    stamp_ns: int
    frame_id: str
    labels: list[Label]
    message: _DetectionMessage
    matched: bool = False


@dataclass(slots=True)
class _TopicCounts:
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTERS, 0))


def _namespace(topic: str) -> str:
    """Parent namespace of a topic: ``/a/b/c`` -> ``/a/b``; ``/c`` -> ``/``."""
    parts = [p for p in topic.split("/") if p]
    return "/" + "/".join(parts[:-1])


def image_camera_name(topic: str) -> str:
    """The camera an image topic belongs to: its namespace, transport suffix removed."""
    parts = [p for p in topic.split("/") if p]
    if len(parts) > 1 and parts[-1] in _TRANSPORT_SUFFIXES:
        parts = parts[:-1]
    return "/" + "/".join(parts[:-1])


def _ancestors(topic: str) -> list[str]:
    """Proper ancestor namespaces, longest first, without the root ``/``."""
    parts = [p for p in topic.split("/") if p]
    return ["/" + "/".join(parts[:i]) for i in range(len(parts) - 1, 0, -1)]


def _new_uuid() -> str:
    return str(uuid_mod.uuid4())


class MessageRouter:
    """Routes envelopes of one recording into a sink (see the module docstring).

    Not thread-safe: one thread (the session's writer loop) calls every method.
    """

    def __init__(
        self,
        sink: Sink,
        *,
        camera_max_viewing_distance: Mapping[str, float] | None = None,
        default_max_viewing_distance: float = layout.DEFAULT_MAX_VIEWING_DISTANCE,
        detection_categories: Mapping[str, str] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        uuid_factory: Callable[[], str] = _new_uuid,
        on_outcome: Callable[[str, str], None] | None = None,
    ) -> None:
        """``on_outcome(topic, counter)`` is called once per message when its outcome is
        final (``written`` / ``skipped`` / ``bad``), also for held messages written later."""
        self._sink = sink
        self._mvd = dict(camera_max_viewing_distance or {})
        self._default_mvd = float(default_max_viewing_distance)
        self._categories = dict(detection_categories or {})
        self._clock = clock
        self._new_uuid = uuid_factory
        self._on_outcome = on_outcome
        self._topics: dict[str, _TopicCounts] = {}
        self._msgtypes: dict[str, str] = {}
        # intrinsics
        self._intrinsics_by_key: dict[tuple[object, ...], CameraIntrinsics] = {}
        self._intrinsics_written: dict[str, CameraIntrinsics] = {}
        self._cameras: dict[str, _Camera] = {}
        self._cameras_by_frame: dict[str, _Camera] = {}
        self._placeholder_mode: set[str] = set()
        self._placeholders_made = 0
        # holds: camera name of the image topic -> held images in arrival order
        self._holds: dict[str, deque[_Held]] = {}
        # labels
        self._groups: OrderedDict[int, _LabelGroup] = OrderedDict()
        self._groups_by_key: dict[tuple[str, int, str], list[int]] = {}
        self._group_seq = 0
        self._written: OrderedDict[tuple[str, int, str], list[str]] = OrderedDict()
        self._newest_stamp: dict[str, int] = {}
        self._unmatched_labels = 0
        # transforms
        self._static: dict[tuple[str, str], Transform] = {}
        self._dynamic: dict[tuple[str, str], Transform] = {}
        self._closed = False

    # ------------------------------------------------------------ counting
    def _count(self, topic: str, counter: str, n: int = 1) -> None:
        tc = self._topics.get(topic)
        if tc is None:
            tc = self._topics[topic] = _TopicCounts()
        tc.counts[counter] += n

    def _final(self, topic: str, counter: str) -> None:
        self._count(topic, counter)
        if self._on_outcome is not None:
            self._on_outcome(topic, counter)

    def topic_counts(self) -> dict[str, dict[str, int]]:
        """``{topic: {counter: n}}`` for every topic routed so far (see :data:`COUNTERS`)."""
        return {t: dict(self._topics[t].counts) for t in sorted(self._topics)}

    # ------------------------------------------------------------ entry point
    def route(self, env: Envelope) -> RouteResult:
        """Decode, convert and store one message; never raises for bad or unknown input."""
        msgtype = self._msgtypes.get(env.msgtype)
        if msgtype is None:
            msgtype = self._msgtypes[env.msgtype] = ros_types.normalize_msgtype(env.msgtype)
        self._expire_holds_by_wall()
        if not ros_types.is_supported(msgtype):
            # final outcome "unsupported": a skipped message of a type not recorded
            self._count(env.topic, "unsupported")
            self._count(env.topic, "skipped")
            if self._on_outcome is not None:
                self._on_outcome(env.topic, OUTCOME_UNSUPPORTED)
            return RouteResult.SKIPPED_UNSUPPORTED
        try:
            msg = ros_types.deserialize(env, msgtype)
        except DecodeError:
            self._final(env.topic, "bad")
            return RouteResult.BAD
        handler = self._HANDLERS[msgtype]
        result: RouteResult = handler(self, env.topic, msgtype, msg)
        return result

    def tick(self) -> None:
        """Write images held longer than :data:`HOLD_MAX_WALL_NS` (live sources call this
        now and then so a camera that stopped does not keep images forever)."""
        self._expire_holds_by_wall()

    # ------------------------------------------------------------ camera info
    def _max_viewing_distance(self, *names: str) -> float:
        for name in names:
            if not name:
                continue
            for key in (name, name.lstrip("/"), "/" + name.lstrip("/")):
                if key in self._mvd:
                    return float(self._mvd[key])
        return self._default_mvd

    def _store_intrinsics(self, ci: CameraIntrinsics) -> tuple[CameraIntrinsics, bool]:
        """The stored intrinsics identical to ``ci`` (written now if new); True if new."""
        key = (ci.content_key(), ci.estimated)
        have = self._intrinsics_by_key.get(key)
        if have is not None:
            return have, False
        self._sink.write_intrinsics(ci)
        self._intrinsics_by_key[key] = ci
        self._intrinsics_written[ci.uuid] = ci
        return ci, True

    def _on_camera_info(self, topic: str, msgtype: str, msg: Any) -> RouteResult:
        name = _namespace(topic)
        try:
            frame = layout.normalize_frame(str(msg.header.frame_id))
            mvd = self._max_viewing_distance(name, frame)
            ci = convert.intrinsics_from_ros(msg, self._new_uuid(), mvd)
            if not convert.intrinsics_usable(ci):
                if ci.width <= 0 or ci.height <= 0:
                    raise DecodeError(f"{topic}: CameraInfo has neither focal length nor size")
                ci = convert.placeholder_intrinsics(ci.uuid, ci.header, ci.width, ci.height, mvd)
        except _CONVERT_ERRORS:
            self._final(topic, "bad")
            return RouteResult.BAD
        stored, new = self._store_intrinsics(ci)
        camera = self._cameras.get(name)
        if camera is None:
            camera = self._cameras[name] = _Camera(name, stored.header.frame_id, stored)
        else:
            camera.intrinsics = stored
            camera.frame_id = stored.header.frame_id
        if stored.header.frame_id:
            self._cameras_by_frame[stored.header.frame_id] = camera
        self._release_holds()
        self._final(topic, "written" if new else "skipped")
        return RouteResult.WRITTEN if new else RouteResult.SKIPPED

    def _camera_for(self, topic: str, frame_id: str) -> _Camera | None:
        for ns in _ancestors(topic):
            cam = self._cameras.get(ns)
            if cam is not None:
                return cam
        if frame_id:
            cam = self._cameras_by_frame.get(frame_id)
            if cam is not None:
                return cam
        return self._cameras.get("/")

    # ------------------------------------------------------------ images
    def _on_image(self, topic: str, msgtype: str, msg: Any) -> RouteResult:
        try:
            if msgtype == ros_types.COMPRESSED_IMAGE:
                img = convert.compressed_image_from_ros(msg, self._new_uuid())
            else:
                img = convert.image_from_ros(msg, self._new_uuid())
        except _CONVERT_ERRORS:
            self._final(topic, "bad")
            return RouteResult.BAD
        self._note_stamp(KIND_IMAGE, img.header.stamp_ns)
        camera = self._camera_for(topic, img.header.frame_id)
        if camera is not None:
            self._write_image(topic, img, camera.intrinsics)
            return RouteResult.WRITTEN
        hold_key = image_camera_name(topic)
        if hold_key in self._placeholder_mode:
            self._write_image(topic, img, self._placeholder(hold_key, img))
            return RouteResult.WRITTEN
        queue = self._holds.setdefault(hold_key, deque())
        queue.append(_Held(topic, img, self._clock()))
        self._count(topic, "pending")
        if (
            len(queue) > HOLD_MAX_IMAGES
            or queue[-1].image.header.stamp_ns - queue[0].image.header.stamp_ns > HOLD_MAX_STAMP_NS
        ):
            self._flush_hold(hold_key)
            return RouteResult.WRITTEN
        return RouteResult.HELD

    def _placeholder(self, hold_key: str, img: Image) -> CameraIntrinsics:
        mvd = self._max_viewing_distance(hold_key, img.header.frame_id)
        ci = convert.placeholder_intrinsics(
            self._new_uuid(), img.header, img.width, img.height, mvd
        )
        stored, new = self._store_intrinsics(ci)
        if new:
            self._placeholders_made += 1
        return stored

    def _write_image(self, topic: str, img: Image, ci: CameraIntrinsics) -> None:
        img.camera_intrinsics_uuid = ci.uuid
        if img.width == 0 or img.height == 0:
            img.width, img.height = ci.width, ci.height
        key = (KIND_IMAGE, img.header.stamp_ns, img.header.frame_id)
        img.labels.extend(self._take_labels(key))
        self._sink.write_image(img)
        self._remember_written(key, img.uuid)
        if ci.estimated:
            self._count(topic, "estimated")
        self._final(topic, "written")

    def _flush_hold(self, hold_key: str) -> None:
        """Write every held image of a camera against its placeholder intrinsics."""
        self._placeholder_mode.add(hold_key)
        queue = self._holds.pop(hold_key, deque())
        for held in queue:
            self._count(held.topic, "pending", -1)
            self._write_image(held.topic, held.image, self._placeholder(hold_key, held.image))

    def _release_holds(self) -> None:
        """Write held images whose camera is now known."""
        for hold_key in list(self._holds):
            queue = self._holds[hold_key]
            keep: deque[_Held] = deque()
            for held in queue:
                camera = self._camera_for(held.topic, held.image.header.frame_id)
                if camera is None:
                    keep.append(held)
                    continue
                self._count(held.topic, "pending", -1)
                self._write_image(held.topic, held.image, camera.intrinsics)
            if keep:
                self._holds[hold_key] = keep
            else:
                del self._holds[hold_key]

    def _expire_holds_by_wall(self) -> None:
        if not self._holds:
            return
        now = self._clock()
        for hold_key in list(self._holds):
            queue = self._holds.get(hold_key)
            if queue and now - queue[0].wall_ns > HOLD_MAX_WALL_NS:
                self._flush_hold(hold_key)

    # ------------------------------------------------------------ point clouds
    def _on_pointcloud(self, topic: str, msgtype: str, msg: Any) -> RouteResult:
        try:
            pc: PointCloud = convert.pointcloud_from_ros(msg, self._new_uuid())
        except _CONVERT_ERRORS:
            self._final(topic, "bad")
            return RouteResult.BAD
        self._note_stamp(KIND_POINTCLOUD, pc.header.stamp_ns)
        key = (KIND_POINTCLOUD, pc.header.stamp_ns, pc.header.frame_id)
        pc.labels.extend(self._take_labels(key))
        self._sink.write_pointcloud(pc)
        self._remember_written(key, pc.uuid)
        self._final(topic, "written")
        return RouteResult.WRITTEN

    # ------------------------------------------------------------ transforms
    def _on_tf(self, topic: str, msgtype: str, msg: Any) -> RouteResult:
        static = ("/" + topic.strip("/")).endswith(layout.TOPIC_TF_STATIC)
        try:
            transforms = convert.transforms_from_ros(msg, static)
            had_entries = len(msg.transforms) > 0
        except _CONVERT_ERRORS:
            self._final(topic, "bad")
            return RouteResult.BAD
        if not transforms:
            counter = "bad" if had_entries else "skipped"
            self._final(topic, counter)
            return RouteResult.BAD if had_entries else RouteResult.SKIPPED
        for tf in transforms:
            self._sink.write_transform(tf)
            pair = (tf.parent, tf.child)
            table = self._static if static else self._dynamic
            last = table.get(pair)
            if last is None or tf.stamp_ns >= last.stamp_ns:
                table[pair] = tf
        self._final(topic, "written")
        return RouteResult.WRITTEN

    # ------------------------------------------------------------ detections
    def _on_detections(self, topic: str, msgtype: str, msg: Any) -> RouteResult:
        kind = KIND_IMAGE if msgtype == ros_types.DETECTION2D_ARRAY else KIND_POINTCLOUD
        try:
            category = self._categories.get(topic) or topic
            groups = convert.labels_from_detections(msg, category)
        except _CONVERT_ERRORS:
            self._final(topic, "bad")
            return RouteResult.BAD
        if not groups:
            self._final(topic, "skipped")
            return RouteResult.SKIPPED
        message = _DetectionMessage(topic, open_groups=len(groups))
        for header, labels in groups:
            self._add_group(kind, header, labels, message)
        if message.open_groups == 0:
            self._expire_groups()
            return RouteResult.WRITTEN
        self._count(topic, "pending")
        self._expire_groups()  # may give up on this very message when it is already stale
        if message.open_groups:
            return RouteResult.HELD
        return RouteResult.WRITTEN if message.matched else RouteResult.SKIPPED

    def _add_group(
        self, kind: str, header: Header, labels: list[Label], message: _DetectionMessage
    ) -> None:
        key = (kind, header.stamp_ns, header.frame_id)
        group = _LabelGroup(kind, header.stamp_ns, header.frame_id, labels, message)
        written = self._written.get(key)
        if written:
            for data_uuid in written:
                self._sink.add_labels(data_uuid, kind, list(labels))
            self._group_matched(group, pending=False)
        self._group_seq += 1
        self._groups[self._group_seq] = group
        self._groups_by_key.setdefault(key, []).append(self._group_seq)

    def _group_matched(self, group: _LabelGroup, *, pending: bool) -> None:
        if group.matched:
            return
        group.matched = True
        msg = group.message
        msg.matched = True
        msg.open_groups -= 1
        if msg.open_groups == 0:
            if pending:
                self._count(msg.topic, "pending", -1)
            self._final(msg.topic, "written")

    def _take_labels(self, key: tuple[str, int, str]) -> list[Label]:
        """Labels waiting for the datum with this key (kept for duplicates of the datum)."""
        out: list[Label] = []
        for seq in self._groups_by_key.get(key, ()):
            group = self._groups[seq]
            out.extend(group.labels)
            self._group_matched(group, pending=True)
        return out

    def _remove_group(self, seq: int) -> None:
        group = self._groups.pop(seq)
        key = (group.kind, group.stamp_ns, group.frame_id)
        seqs = self._groups_by_key.get(key)
        if seqs is not None:
            seqs.remove(seq)
            if not seqs:
                del self._groups_by_key[key]
        if not group.matched:
            self._unmatched_labels += len(group.labels)
            msg = group.message
            self._count(msg.topic, "unmatched")
            msg.open_groups -= 1
            if msg.open_groups == 0:
                self._count(msg.topic, "pending", -1)
                self._final(msg.topic, "written" if msg.matched else "skipped")

    def _expire_groups(self, everything: bool = False) -> None:
        while len(self._groups) > MAX_LABEL_GROUPS:
            self._remove_group(next(iter(self._groups)))
        expired = [
            seq
            for seq, g in self._groups.items()
            if everything
            or (
                g.kind in self._newest_stamp
                and g.stamp_ns < self._newest_stamp[g.kind] - LABEL_WINDOW_NS
            )
        ]
        for seq in expired:
            self._remove_group(seq)

    def _note_stamp(self, kind: str, stamp_ns: int) -> None:
        if stamp_ns > self._newest_stamp.get(kind, stamp_ns - 1):
            self._newest_stamp[kind] = stamp_ns
            self._expire_groups()

    def _remember_written(self, key: tuple[str, int, str], data_uuid: str) -> None:
        uuids = self._written.get(key)
        if uuids is None:
            self._written[key] = [data_uuid]
        else:
            uuids.append(data_uuid)
        while len(self._written) > MAX_WRITTEN_KEYS:
            self._written.popitem(last=False)
        newest = self._newest_stamp.get(key[0])
        if newest is not None:
            while self._written:
                first = next(iter(self._written))
                if first[1] >= newest - LABEL_WINDOW_NS:
                    break
                self._written.popitem(last=False)

    # ------------------------------------------------------------ splitting and closing
    def replay_state(self) -> ReplayState:
        """Intrinsics written so far, every static transform and the newest dynamic
        transform of each pair: what the next file of a split mission must start with."""
        return ReplayState(
            intrinsics=list(self._intrinsics_written.values()),
            static_transforms=list(self._static.values()),
            dynamic_transforms=list(self._dynamic.values()),
        )

    def begin_new_file(self) -> None:
        """Forget which data were written (labels for them can no longer be added)."""
        self._written.clear()

    def switch_sink(self, sink: Sink, *, replay: bool = True) -> None:
        """Continue in a new sink (the next file), first writing :meth:`replay_state`."""
        self._sink = sink
        self.begin_new_file()
        if replay:
            state = self.replay_state()
            for ci in state.intrinsics:
                sink.write_intrinsics(ci)
            for tf in (*state.static_transforms, *state.dynamic_transforms):
                sink.write_transform(tf)

    def close(self) -> RouterCounts:
        """Write every held image (placeholder intrinsics), give up on waiting labels."""
        if not self._closed:
            self._closed = True
            for hold_key in list(self._holds):
                self._flush_hold(hold_key)
            self._expire_groups(everything=True)
        per_topic = self.topic_counts()

        def total(name: str) -> int:
            return sum(c[name] for c in per_topic.values())

        return RouterCounts(
            per_topic=per_topic,
            written=total("written"),
            skipped=total("skipped"),
            unsupported=total("unsupported"),
            bad=total("bad"),
            estimated_images=total("estimated"),
            placeholder_intrinsics=self._placeholders_made,
            unmatched_label_groups=total("unmatched"),
            unmatched_labels=self._unmatched_labels,
        )

    _HANDLERS: Final[dict[str, Callable[[MessageRouter, str, str, Any], RouteResult]]] = {
        ros_types.CAMERA_INFO: _on_camera_info,
        ros_types.IMAGE: _on_image,
        ros_types.COMPRESSED_IMAGE: _on_image,
        ros_types.POINTCLOUD2: _on_pointcloud,
        ros_types.TF_MESSAGE: _on_tf,
        ros_types.DETECTION2D_ARRAY: _on_detections,
        ros_types.DETECTION3D_ARRAY: _on_detections,
    }
