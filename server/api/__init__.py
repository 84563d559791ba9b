"""Generated gRPC/protobuf code of the sensorvault API (see proto/)."""
