"""What sources put on the ingest queue: one received message, not yet decoded."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class Encoding(Enum):
    CDR = "cdr"  # ROS 2 CDR bytes incl. the 4-byte encapsulation header (Zenoh, rosbag2)
    ROS1 = "ros1"  # ROS 1 serialized bytes (rosbag v2)
    OBJECT = "object"  # an already-built rosbags message object (synthetic robot)


@dataclass(frozen=True, slots=True)
class Envelope:
    topic: str  # ROS topic name with leading '/'
    msgtype: str  # ROS 2 style name, e.g. "sensor_msgs/msg/Image" (ROS 1 names normalized)
    payload: object  # bytes / memoryview for CDR and ROS1, a message object for OBJECT
    encoding: Encoding
    recv_ns: int  # wall clock at receipt (bag: the bag's log time)
    nbytes: int  # accounted size in the byte-bounded queue
