"""Perception geometry: RGB-D to heightmaps, masks and their geometry, crops, rotations.

Numpy and OpenCV only; never imports a simulator, so a real camera and the simulator share it.
"""

from unveiler.perception.camera import CameraIntrinsics, PerceptionError, depth_to_points, look_at_pose
from unveiler.perception.crops import DEFAULT_CROP_SIZE, object_crops, paste_reference, placed_target, target_crop
from unveiler.perception.heightmap import (
    NO_LABEL,
    CameraView,
    FusedHeightmap,
    fill_unseen,
    fuse_views,
    heightmap_from_points,
    normalise_heightmap,
    to_network_input,
    unseen_regions,
)
from unveiler.perception.masks import (
    boundary_distance,
    dilate_mask,
    mask_areas,
    mask_bboxes,
    mask_centroids,
    mask_contours,
    masks_from_labels,
)
from unveiler.perception.rgbd import (
    RGBDFrame,
    RGBDHeightmap,
    TableCalibration,
    calibrate_table,
    depth_in_metres,
    heightmap_from_frames,
    heightmap_from_rgbd,
)
from unveiler.perception.rotation import (
    Padding,
    pad_for_rotation,
    padded_size,
    rotate_all_bins,
    rotate_from_bin,
    rotate_to_bin,
    unrotate_score_maps,
)

__all__ = [
    "DEFAULT_CROP_SIZE",
    "NO_LABEL",
    "CameraIntrinsics",
    "CameraView",
    "FusedHeightmap",
    "Padding",
    "PerceptionError",
    "RGBDFrame",
    "RGBDHeightmap",
    "TableCalibration",
    "boundary_distance",
    "calibrate_table",
    "depth_in_metres",
    "depth_to_points",
    "dilate_mask",
    "fill_unseen",
    "fuse_views",
    "heightmap_from_frames",
    "heightmap_from_points",
    "heightmap_from_rgbd",
    "look_at_pose",
    "mask_areas",
    "mask_bboxes",
    "mask_centroids",
    "mask_contours",
    "masks_from_labels",
    "normalise_heightmap",
    "object_crops",
    "pad_for_rotation",
    "padded_size",
    "paste_reference",
    "placed_target",
    "rotate_all_bins",
    "rotate_from_bin",
    "rotate_to_bin",
    "target_crop",
    "to_network_input",
    "unrotate_score_maps",
    "unseen_regions",
]
