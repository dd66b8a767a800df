"""Real-data annotation: camera calibration, board pose and the published Algorithm 1.

``trocarpose calibrate`` -> ``trocarpose board-pose`` -> ``trocarpose annotate`` turn photos of a
board, an eye phantom and a trocar into a BOP dataset with COCO labels (see :mod:`.algorithm1`).
"""

from .board import BoardObservation, BoardSpec, board_image, parse_board
from .board_pose import BoardPose, estimate_board_pose, pose_from_observation
from .calibrate import CalibrationResult, calibrate_camera
from .pnp import Correspondences, ObjectPose, load_points, pnp_from_points, save_points

__all__ = [
    "BoardObservation", "BoardSpec", "board_image", "parse_board",
    "BoardPose", "estimate_board_pose", "pose_from_observation",
    "CalibrationResult", "calibrate_camera",
    "Correspondences", "ObjectPose", "load_points", "pnp_from_points", "save_points",
]
