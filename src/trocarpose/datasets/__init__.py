"""Dataset I/O: BOP (poses, masks, boxes) and COCO (detection labels)."""

from .bop import (
    BopDataset,
    BopInstance,
    BopSample,
    BopWriter,
    ImageRecord,
    calc_2d_bbox,
    gt_info_from_masks,
    load_bop,
    mask_bbox,
    write_camera_json,
    write_image_files,
)
from .coco import bop_to_coco, coco_from_records, load_coco, mask_to_rle, rle_to_mask

__all__ = [
    "BopDataset", "BopInstance", "BopSample", "BopWriter", "ImageRecord", "calc_2d_bbox",
    "gt_info_from_masks", "load_bop", "mask_bbox", "write_camera_json", "write_image_files",
    "bop_to_coco", "coco_from_records", "load_coco", "mask_to_rle", "rle_to_mask",
]
