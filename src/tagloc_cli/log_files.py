"""The file endings of ROS logs: one list for every place that tells a log from another file by
its name (a route, a ground truth, a batch manifest's labels, the simulator's outputs).

A module of its own that imports nothing: telling a TUM file from a log must not load the log
readers (rosbags, mcap). What a path actually holds is :mod:`tagloc_cli.logs.formats.detect`'s
business; a rosbag2 log is a folder and has no ending.
"""

#: ROS1 bags, MCAP files (standalone or a rosbag2 storage), rosbag2 sqlite3 storage files.
LOG_SUFFIXES = (".bag", ".mcap", ".db3")
