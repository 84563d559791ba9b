from server.api.v1 import meta_pb2 as _meta_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class UploadStatusRequest(_message.Message):
    __slots__ = ("sha256", "size", "name", "digest_algorithm")
    SHA256_FIELD_NUMBER: _ClassVar[int]
    SIZE_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    DIGEST_ALGORITHM_FIELD_NUMBER: _ClassVar[int]
    sha256: str
    size: int
    name: str
    digest_algorithm: str
    def __init__(self, sha256: _Optional[str] = ..., size: _Optional[int] = ..., name: _Optional[str] = ..., digest_algorithm: _Optional[str] = ...) -> None: ...

class UploadStatusResponse(_message.Message):
    __slots__ = ("received_bytes", "complete", "project_uuid", "rejected_code", "rejected", "project_exists", "digest_algorithms")
    RECEIVED_BYTES_FIELD_NUMBER: _ClassVar[int]
    COMPLETE_FIELD_NUMBER: _ClassVar[int]
    PROJECT_UUID_FIELD_NUMBER: _ClassVar[int]
    REJECTED_CODE_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    PROJECT_EXISTS_FIELD_NUMBER: _ClassVar[int]
    DIGEST_ALGORITHMS_FIELD_NUMBER: _ClassVar[int]
    received_bytes: int
    complete: bool
    project_uuid: str
    rejected_code: str
    rejected: str
    project_exists: bool
    digest_algorithms: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, received_bytes: _Optional[int] = ..., complete: _Optional[bool] = ..., project_uuid: _Optional[str] = ..., rejected_code: _Optional[str] = ..., rejected: _Optional[str] = ..., project_exists: _Optional[bool] = ..., digest_algorithms: _Optional[_Iterable[str]] = ...) -> None: ...

class UploadHeader(_message.Message):
    __slots__ = ("name", "sha256", "size", "digest_algorithm", "resume_digest")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    SIZE_FIELD_NUMBER: _ClassVar[int]
    DIGEST_ALGORITHM_FIELD_NUMBER: _ClassVar[int]
    RESUME_DIGEST_FIELD_NUMBER: _ClassVar[int]
    name: str
    sha256: str
    size: int
    digest_algorithm: str
    resume_digest: str
    def __init__(self, name: _Optional[str] = ..., sha256: _Optional[str] = ..., size: _Optional[int] = ..., digest_algorithm: _Optional[str] = ..., resume_digest: _Optional[str] = ...) -> None: ...

class UploadChunk(_message.Message):
    __slots__ = ("header", "offset", "data", "crc32", "sha256", "digest")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    CRC32_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    DIGEST_FIELD_NUMBER: _ClassVar[int]
    header: UploadHeader
    offset: int
    data: bytes
    crc32: int
    sha256: str
    digest: str
    def __init__(self, header: _Optional[_Union[UploadHeader, _Mapping]] = ..., offset: _Optional[int] = ..., data: _Optional[bytes] = ..., crc32: _Optional[int] = ..., sha256: _Optional[str] = ..., digest: _Optional[str] = ...) -> None: ...

class UploadResponse(_message.Message):
    __slots__ = ("project", "already_present", "received_bytes")
    PROJECT_FIELD_NUMBER: _ClassVar[int]
    ALREADY_PRESENT_FIELD_NUMBER: _ClassVar[int]
    RECEIVED_BYTES_FIELD_NUMBER: _ClassVar[int]
    project: _meta_pb2.ProjectSummary
    already_present: bool
    received_bytes: int
    def __init__(self, project: _Optional[_Union[_meta_pb2.ProjectSummary, _Mapping]] = ..., already_present: _Optional[bool] = ..., received_bytes: _Optional[int] = ...) -> None: ...

class BulkOpenRequest(_message.Message):
    __slots__ = ("header", "offset")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    header: UploadHeader
    offset: int
    def __init__(self, header: _Optional[_Union[UploadHeader, _Mapping]] = ..., offset: _Optional[int] = ...) -> None: ...

class BulkOpenResponse(_message.Message):
    __slots__ = ("port", "ticket", "expires_in_seconds", "tls", "done")
    PORT_FIELD_NUMBER: _ClassVar[int]
    TICKET_FIELD_NUMBER: _ClassVar[int]
    EXPIRES_IN_SECONDS_FIELD_NUMBER: _ClassVar[int]
    TLS_FIELD_NUMBER: _ClassVar[int]
    DONE_FIELD_NUMBER: _ClassVar[int]
    port: int
    ticket: bytes
    expires_in_seconds: float
    tls: bool
    done: UploadResponse
    def __init__(self, port: _Optional[int] = ..., ticket: _Optional[bytes] = ..., expires_in_seconds: _Optional[float] = ..., tls: _Optional[bool] = ..., done: _Optional[_Union[UploadResponse, _Mapping]] = ...) -> None: ...

class BulkCommitRequest(_message.Message):
    __slots__ = ("ticket", "sha256", "digest")
    TICKET_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    DIGEST_FIELD_NUMBER: _ClassVar[int]
    ticket: bytes
    sha256: str
    digest: str
    def __init__(self, ticket: _Optional[bytes] = ..., sha256: _Optional[str] = ..., digest: _Optional[str] = ...) -> None: ...
