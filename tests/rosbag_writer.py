"""Small ROS 1 / ROS 2 bags for the tests, written with rosbags (as a recorder would)."""

from __future__ import annotations

import inspect


def typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def write_bag(path, ros1: bool, topics: dict):
    """Write ``{topic: (msgtype, [message, ...])}``; message k of a topic at bag time 100 + k s."""
    store = typestore(ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, ser = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        # newer rosbags ask for the bag format version (8: ROS 2 Jazzy's); 0.9-0.10 write their own
        kw = {"version": 8} if "version" in inspect.signature(Writer).parameters else {}
        writer, ser = Writer(path, **kw), store.serialize_cdr
    with writer:
        for topic, (typ, msgs) in topics.items():
            conn = writer.add_connection(topic, typ, typestore=store)
            for k, m in enumerate(msgs):
                writer.write(conn, (100 + k) * 10**9, ser(m, typ))
    return path
