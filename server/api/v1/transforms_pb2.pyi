from server.api.v1 import common_pb2 as _common_pb2
from server.api.v1 import query_pb2 as _query_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class TransformSamplesRequest(_message.Message):
    __slots__ = ("project", "data_uuids", "query", "frames", "all_frames", "interval")
    PROJECT_FIELD_NUMBER: _ClassVar[int]
    DATA_UUIDS_FIELD_NUMBER: _ClassVar[int]
    QUERY_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    ALL_FRAMES_FIELD_NUMBER: _ClassVar[int]
    INTERVAL_FIELD_NUMBER: _ClassVar[int]
    project: str
    data_uuids: _containers.RepeatedScalarFieldContainer[str]
    query: _query_pb2.Query
    frames: _containers.RepeatedScalarFieldContainer[str]
    all_frames: bool
    interval: _common_pb2.TimeInterval
    def __init__(self, project: _Optional[str] = ..., data_uuids: _Optional[_Iterable[str]] = ..., query: _Optional[_Union[_query_pb2.Query, _Mapping]] = ..., frames: _Optional[_Iterable[str]] = ..., all_frames: _Optional[bool] = ..., interval: _Optional[_Union[_common_pb2.TimeInterval, _Mapping]] = ...) -> None: ...

class TransformSamples(_message.Message):
    __slots__ = ("parent", "child", "static", "stamps_ns", "translations", "rotations")
    PARENT_FIELD_NUMBER: _ClassVar[int]
    CHILD_FIELD_NUMBER: _ClassVar[int]
    STATIC_FIELD_NUMBER: _ClassVar[int]
    STAMPS_NS_FIELD_NUMBER: _ClassVar[int]
    TRANSLATIONS_FIELD_NUMBER: _ClassVar[int]
    ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    parent: str
    child: str
    static: bool
    stamps_ns: _containers.RepeatedScalarFieldContainer[int]
    translations: _containers.RepeatedScalarFieldContainer[float]
    rotations: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, parent: _Optional[str] = ..., child: _Optional[str] = ..., static: _Optional[bool] = ..., stamps_ns: _Optional[_Iterable[int]] = ..., translations: _Optional[_Iterable[float]] = ..., rotations: _Optional[_Iterable[float]] = ...) -> None: ...
