from server.api.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class LabelFilter(_message.Message):
    __slots__ = ("category", "name")
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    category: str
    name: str
    def __init__(self, category: _Optional[str] = ..., name: _Optional[str] = ...) -> None: ...

class Query(_message.Message):
    __slots__ = ("projects", "type", "polygon", "fully_inside", "sensor_polygon", "intervals", "labels", "must_have_all_labels", "uuids", "instance_uuids", "max_results", "sort_by_time", "with_data")
    PROJECTS_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    POLYGON_FIELD_NUMBER: _ClassVar[int]
    FULLY_INSIDE_FIELD_NUMBER: _ClassVar[int]
    SENSOR_POLYGON_FIELD_NUMBER: _ClassVar[int]
    INTERVALS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    MUST_HAVE_ALL_LABELS_FIELD_NUMBER: _ClassVar[int]
    UUIDS_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_UUIDS_FIELD_NUMBER: _ClassVar[int]
    MAX_RESULTS_FIELD_NUMBER: _ClassVar[int]
    SORT_BY_TIME_FIELD_NUMBER: _ClassVar[int]
    WITH_DATA_FIELD_NUMBER: _ClassVar[int]
    projects: _containers.RepeatedScalarFieldContainer[str]
    type: _common_pb2.DataType
    polygon: _common_pb2.Polygon
    fully_inside: bool
    sensor_polygon: _common_pb2.Polygon
    intervals: _containers.RepeatedCompositeFieldContainer[_common_pb2.TimeInterval]
    labels: _containers.RepeatedCompositeFieldContainer[LabelFilter]
    must_have_all_labels: bool
    uuids: _containers.RepeatedScalarFieldContainer[str]
    instance_uuids: _containers.RepeatedScalarFieldContainer[str]
    max_results: int
    sort_by_time: bool
    with_data: bool
    def __init__(self, projects: _Optional[_Iterable[str]] = ..., type: _Optional[_Union[_common_pb2.DataType, str]] = ..., polygon: _Optional[_Union[_common_pb2.Polygon, _Mapping]] = ..., fully_inside: _Optional[bool] = ..., sensor_polygon: _Optional[_Union[_common_pb2.Polygon, _Mapping]] = ..., intervals: _Optional[_Iterable[_Union[_common_pb2.TimeInterval, _Mapping]]] = ..., labels: _Optional[_Iterable[_Union[LabelFilter, _Mapping]]] = ..., must_have_all_labels: _Optional[bool] = ..., uuids: _Optional[_Iterable[str]] = ..., instance_uuids: _Optional[_Iterable[str]] = ..., max_results: _Optional[int] = ..., sort_by_time: _Optional[bool] = ..., with_data: _Optional[bool] = ...) -> None: ...

class Extent(_message.Message):
    __slots__ = ("points", "aabb", "sensor_position")
    POINTS_FIELD_NUMBER: _ClassVar[int]
    AABB_FIELD_NUMBER: _ClassVar[int]
    SENSOR_POSITION_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedCompositeFieldContainer[_common_pb2.Point3]
    aabb: _common_pb2.AxisAlignedBox
    sensor_position: _common_pb2.Point3
    def __init__(self, points: _Optional[_Iterable[_Union[_common_pb2.Point3, _Mapping]]] = ..., aabb: _Optional[_Union[_common_pb2.AxisAlignedBox, _Mapping]] = ..., sensor_position: _Optional[_Union[_common_pb2.Point3, _Mapping]] = ...) -> None: ...

class ImagePayload(_message.Message):
    __slots__ = ("height", "width", "encoding", "step", "is_bigendian", "data", "compressed_format")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    IS_BIGENDIAN_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    COMPRESSED_FORMAT_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    encoding: str
    step: int
    is_bigendian: bool
    data: bytes
    compressed_format: str
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., encoding: _Optional[str] = ..., step: _Optional[int] = ..., is_bigendian: _Optional[bool] = ..., data: _Optional[bytes] = ..., compressed_format: _Optional[str] = ...) -> None: ...

class PointField(_message.Message):
    __slots__ = ("name", "offset", "datatype", "count")
    NAME_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    DATATYPE_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    name: str
    offset: int
    datatype: int
    count: int
    def __init__(self, name: _Optional[str] = ..., offset: _Optional[int] = ..., datatype: _Optional[int] = ..., count: _Optional[int] = ...) -> None: ...

class PointCloudPayload(_message.Message):
    __slots__ = ("height", "width", "fields", "is_bigendian", "point_step", "row_step", "is_dense", "data", "boundingbox")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    IS_BIGENDIAN_FIELD_NUMBER: _ClassVar[int]
    POINT_STEP_FIELD_NUMBER: _ClassVar[int]
    ROW_STEP_FIELD_NUMBER: _ClassVar[int]
    IS_DENSE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    BOUNDINGBOX_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    fields: _containers.RepeatedCompositeFieldContainer[PointField]
    is_bigendian: bool
    point_step: int
    row_step: int
    is_dense: bool
    data: bytes
    boundingbox: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., fields: _Optional[_Iterable[_Union[PointField, _Mapping]]] = ..., is_bigendian: _Optional[bool] = ..., point_step: _Optional[int] = ..., row_step: _Optional[int] = ..., is_dense: _Optional[bool] = ..., data: _Optional[bytes] = ..., boundingbox: _Optional[_Iterable[float]] = ...) -> None: ...

class CameraIntrinsics(_message.Message):
    __slots__ = ("uuid", "frame_id", "height", "width", "distortion_model", "distortion", "k", "r", "p", "max_viewing_distance")
    UUID_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_MODEL_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    P_FIELD_NUMBER: _ClassVar[int]
    MAX_VIEWING_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    uuid: str
    frame_id: str
    height: int
    width: int
    distortion_model: str
    distortion: _containers.RepeatedScalarFieldContainer[float]
    k: _containers.RepeatedScalarFieldContainer[float]
    r: _containers.RepeatedScalarFieldContainer[float]
    p: _containers.RepeatedScalarFieldContainer[float]
    max_viewing_distance: float
    def __init__(self, uuid: _Optional[str] = ..., frame_id: _Optional[str] = ..., height: _Optional[int] = ..., width: _Optional[int] = ..., distortion_model: _Optional[str] = ..., distortion: _Optional[_Iterable[float]] = ..., k: _Optional[_Iterable[float]] = ..., r: _Optional[_Iterable[float]] = ..., p: _Optional[_Iterable[float]] = ..., max_viewing_distance: _Optional[float] = ...) -> None: ...

class Result(_message.Message):
    __slots__ = ("uuid", "project", "type", "stamp", "stamp_ns", "frame_id", "labels", "extent", "missing_tf", "intrinsics_uuid", "image", "pointcloud", "intrinsics")
    UUID_FIELD_NUMBER: _ClassVar[int]
    PROJECT_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    STAMP_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    EXTENT_FIELD_NUMBER: _ClassVar[int]
    MISSING_TF_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_UUID_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    POINTCLOUD_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    uuid: str
    project: str
    type: _common_pb2.DataType
    stamp: _common_pb2.Timestamp
    stamp_ns: int
    frame_id: str
    labels: _containers.RepeatedCompositeFieldContainer[_common_pb2.Label]
    extent: Extent
    missing_tf: bool
    intrinsics_uuid: str
    image: ImagePayload
    pointcloud: PointCloudPayload
    intrinsics: CameraIntrinsics
    def __init__(self, uuid: _Optional[str] = ..., project: _Optional[str] = ..., type: _Optional[_Union[_common_pb2.DataType, str]] = ..., stamp: _Optional[_Union[_common_pb2.Timestamp, _Mapping]] = ..., stamp_ns: _Optional[int] = ..., frame_id: _Optional[str] = ..., labels: _Optional[_Iterable[_Union[_common_pb2.Label, _Mapping]]] = ..., extent: _Optional[_Union[Extent, _Mapping]] = ..., missing_tf: _Optional[bool] = ..., intrinsics_uuid: _Optional[str] = ..., image: _Optional[_Union[ImagePayload, _Mapping]] = ..., pointcloud: _Optional[_Union[PointCloudPayload, _Mapping]] = ..., intrinsics: _Optional[_Union[CameraIntrinsics, _Mapping]] = ...) -> None: ...

class ResultBatch(_message.Message):
    __slots__ = ("results",)
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[Result]
    def __init__(self, results: _Optional[_Iterable[_Union[Result, _Mapping]]] = ...) -> None: ...
