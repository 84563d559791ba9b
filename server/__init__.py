"""sensorvault server: load recorded projects, index them in space, time and meaning."""
