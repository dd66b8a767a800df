"""Camera model (intrinsics, distortion, image size) and calibration file I/O."""

from .io import camera_to_dict, load_camera, save_camera
from .model import Camera

__all__ = ["Camera", "camera_to_dict", "load_camera", "save_camera"]
