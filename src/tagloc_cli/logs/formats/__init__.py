"""Log formats: each backend opens one kind of log and gives the reader raw messages.

Two backends sit under :class:`tagloc_cli.logs.reader.LogReader`:

- rosbags' low-level readers (ROS1 ``.bag``; rosbag2 folders with sqlite3 or mcap storage,
  split or not; standalone ``.db3``; standalone ``.mcap`` with the ``ros2`` profile):
  :mod:`.rosbags_source`;
- the mcap library's reader for any other ``.mcap`` (``ros1`` profile: ``ros1msg`` schemas,
  ``ros1`` encoding; channels with ``cdr`` encoding are read too): :mod:`.mcap_source`.

:mod:`.detect` tells which format a path holds and opens its backend; :mod:`.base` is what a
backend gives the reader; :mod:`.definitions` builds a log's typestore and its decoders.
"""
