"""Sub-datasets: query results written out as a project file (h5), ROS 2 MCAP or a folder.

Modules: :mod:`.plan` (pure: tf samples needed, output paths), :mod:`.png` (pure PNG
encoder), :mod:`.h5_export`, :mod:`.mcap_export`, :mod:`.folder_export` (the writers) and
:mod:`.runner` (drives a query through a :class:`server.client.Client` into a writer).
Importing this package imports no grpc.
"""
