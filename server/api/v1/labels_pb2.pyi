from server.api.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class NewLabel(_message.Message):
    __slots__ = ("name", "instance_uuid", "confidence")
    NAME_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_UUID_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    name: str
    instance_uuid: str
    confidence: float
    def __init__(self, name: _Optional[str] = ..., instance_uuid: _Optional[str] = ..., confidence: _Optional[float] = ...) -> None: ...

class AddLabelsRequest(_message.Message):
    __slots__ = ("project", "data_uuid", "category", "labels")
    PROJECT_FIELD_NUMBER: _ClassVar[int]
    DATA_UUID_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    project: str
    data_uuid: str
    category: str
    labels: _containers.RepeatedCompositeFieldContainer[NewLabel]
    def __init__(self, project: _Optional[str] = ..., data_uuid: _Optional[str] = ..., category: _Optional[str] = ..., labels: _Optional[_Iterable[_Union[NewLabel, _Mapping]]] = ...) -> None: ...

class AddLabelsResponse(_message.Message):
    __slots__ = ("project", "data_uuid", "type", "labels")
    PROJECT_FIELD_NUMBER: _ClassVar[int]
    DATA_UUID_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    project: str
    data_uuid: str
    type: _common_pb2.DataType
    labels: _containers.RepeatedCompositeFieldContainer[_common_pb2.Label]
    def __init__(self, project: _Optional[str] = ..., data_uuid: _Optional[str] = ..., type: _Optional[_Union[_common_pb2.DataType, str]] = ..., labels: _Optional[_Iterable[_Union[_common_pb2.Label, _Mapping]]] = ...) -> None: ...
