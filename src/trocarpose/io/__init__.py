"""Frame sources shared by the whole project (folders, videos, cameras, ROS bags) and writers."""

from .frames import (
    IMAGE_SUFFIXES,
    CameraSource,
    Frame,
    FrameSource,
    ImageFolderSource,
    VideoSource,
    open_camera_source,
    open_source,
    split_bag_spec,
)
from .writers import ImageWriter, VideoWriter, open_writer


def read_pose_topic(bag, topic=None):
    """See :func:`trocarpose.io.bags.read_pose_topic` (imported lazily: rosbags is slow to import)."""
    from .bags import read_pose_topic as _read

    return _read(bag, topic)


def list_topics(bag):
    """See :func:`trocarpose.io.bags.list_topics`."""
    from .bags import list_topics as _list

    return _list(bag)


__all__ = [
    "IMAGE_SUFFIXES", "CameraSource", "Frame", "FrameSource", "ImageFolderSource", "VideoSource",
    "open_camera_source", "open_source", "split_bag_spec", "ImageWriter", "VideoWriter", "open_writer", "read_pose_topic",
    "list_topics",
]
