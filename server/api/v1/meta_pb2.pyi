from server.api.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ListProjectsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Category(_message.Message):
    __slots__ = ("name", "labels")
    NAME_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    name: str
    labels: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, name: _Optional[str] = ..., labels: _Optional[_Iterable[str]] = ...) -> None: ...

class ProjectSummary(_message.Message):
    __slots__ = ("uuid", "name", "frame_id", "image_count", "pointcloud_count", "has_time_range", "start_ns", "end_ns", "has_bbox", "bbox", "categories", "missing_tf_count", "from_summary_tables")
    UUID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    IMAGE_COUNT_FIELD_NUMBER: _ClassVar[int]
    POINTCLOUD_COUNT_FIELD_NUMBER: _ClassVar[int]
    HAS_TIME_RANGE_FIELD_NUMBER: _ClassVar[int]
    START_NS_FIELD_NUMBER: _ClassVar[int]
    END_NS_FIELD_NUMBER: _ClassVar[int]
    HAS_BBOX_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    CATEGORIES_FIELD_NUMBER: _ClassVar[int]
    MISSING_TF_COUNT_FIELD_NUMBER: _ClassVar[int]
    FROM_SUMMARY_TABLES_FIELD_NUMBER: _ClassVar[int]
    uuid: str
    name: str
    frame_id: str
    image_count: int
    pointcloud_count: int
    has_time_range: bool
    start_ns: int
    end_ns: int
    has_bbox: bool
    bbox: _common_pb2.AxisAlignedBox
    categories: _containers.RepeatedCompositeFieldContainer[Category]
    missing_tf_count: int
    from_summary_tables: bool
    def __init__(self, uuid: _Optional[str] = ..., name: _Optional[str] = ..., frame_id: _Optional[str] = ..., image_count: _Optional[int] = ..., pointcloud_count: _Optional[int] = ..., has_time_range: _Optional[bool] = ..., start_ns: _Optional[int] = ..., end_ns: _Optional[int] = ..., has_bbox: _Optional[bool] = ..., bbox: _Optional[_Union[_common_pb2.AxisAlignedBox, _Mapping]] = ..., categories: _Optional[_Iterable[_Union[Category, _Mapping]]] = ..., missing_tf_count: _Optional[int] = ..., from_summary_tables: _Optional[bool] = ...) -> None: ...

class ListProjectsResponse(_message.Message):
    __slots__ = ("projects",)
    PROJECTS_FIELD_NUMBER: _ClassVar[int]
    projects: _containers.RepeatedCompositeFieldContainer[ProjectSummary]
    def __init__(self, projects: _Optional[_Iterable[_Union[ProjectSummary, _Mapping]]] = ...) -> None: ...

class GetFramesRequest(_message.Message):
    __slots__ = ("project",)
    PROJECT_FIELD_NUMBER: _ClassVar[int]
    project: str
    def __init__(self, project: _Optional[str] = ...) -> None: ...

class GetFramesResponse(_message.Message):
    __slots__ = ("project_frame", "frames")
    PROJECT_FRAME_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    project_frame: str
    frames: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, project_frame: _Optional[str] = ..., frames: _Optional[_Iterable[str]] = ...) -> None: ...

class LookupTransformRequest(_message.Message):
    __slots__ = ("project", "target_frame", "source_frame", "stamp_ns")
    PROJECT_FIELD_NUMBER: _ClassVar[int]
    TARGET_FRAME_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    project: str
    target_frame: str
    source_frame: str
    stamp_ns: int
    def __init__(self, project: _Optional[str] = ..., target_frame: _Optional[str] = ..., source_frame: _Optional[str] = ..., stamp_ns: _Optional[int] = ...) -> None: ...

class LookupTransformResponse(_message.Message):
    __slots__ = ("translation", "rotation", "matrix")
    TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    translation: _common_pb2.Point3
    rotation: _common_pb2.Quaternion
    matrix: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, translation: _Optional[_Union[_common_pb2.Point3, _Mapping]] = ..., rotation: _Optional[_Union[_common_pb2.Quaternion, _Mapping]] = ..., matrix: _Optional[_Iterable[float]] = ...) -> None: ...
