"""Geometry for gphys-jax: quaternions, pinhole cameras, voxel grids, (un)projection, trilinear
sampling, the 3D spatial transformer, CROP / DRAW (eqs. 2-4), and 3D boxes. Conventions:
docs/ARCHITECTURE.md (wxyz quaternions, cameras look along -z, channels-last [X, Y, Z, C])."""
from .boxes import box_iou_3d, box_iou_matrix, box_volume, nms_3d
from .cameras import (backproject, camera_to_world, depth_to_points, intrinsics_from_fovy, pixel_grid,
                      project, scale_intrinsics, strided_intrinsics, world_to_camera)
from .grids import DEFAULT_GRID, GridSpec, voxel_to_world, world_to_voxel
from .quaternions import (check_quat, checked_quats, compose_motion, inverse_motion, mat_to_quat,
                          quat_angle_deg, quat_canonical, quat_conj, quat_from_axis_angle, quat_from_yaw,
                          quat_identity, quat_mul, quat_normalize, quat_relative, quat_rotate, quat_to_mat)
from .sampling import bilinear_image, nearest_image, trilinear, trilinear_lattice
from .transforms import (OBJECT_CROP, crop, crop_and_transform, depth_occupancy, draw, draw_objects,
                         frustum_mask, paste, project_to_view, rotate_crop, transform_grid, unproject,
                         voxel_axes, voxel_points)

__all__ = [n for n in dir() if not n.startswith("_") and n not in ("boxes", "cameras", "grids",
                                                                      "quaternions", "sampling", "transforms")]
