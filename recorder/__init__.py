"""sensorvault recorder: ROS sensor streams straight into SEEREP-compatible HDF5."""

__version__ = "0.1.0"
