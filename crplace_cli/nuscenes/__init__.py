"""nuScenes format, both directions: read a dataset (`open_dataset`, the radar/LiDAR/camera file
readers) and write one that the official devkit loads (`NuScenesWriter` and the file writers)."""
from crplace_cli.nuscenes.geometry import quat_to_rot, rot_to_quat, transform_matrix, yaw_to_quat, quat_yaw
from crplace_cli.nuscenes.images import img_aug_matrix, load_camera_image
from crplace_cli.nuscenes.lidar import read_lidar_bin, write_lidar_bin
from crplace_cli.nuscenes.pcd import (RADAR_DTYPE, RADAR_FIELDS, read_radar_pcd, read_radar_pcd_structured,
                                      write_radar_pcd)
from crplace_cli.nuscenes.tables import TABLES, Dataset, open_dataset
from crplace_cli.nuscenes.writer import NuScenesWriter

__all__ = ["open_dataset", "Dataset", "TABLES", "read_radar_pcd", "read_radar_pcd_structured", "write_radar_pcd",
           "RADAR_FIELDS", "RADAR_DTYPE", "read_lidar_bin", "write_lidar_bin", "load_camera_image",
           "img_aug_matrix", "NuScenesWriter", "transform_matrix", "quat_to_rot", "rot_to_quat", "yaw_to_quat",
           "quat_yaw"]
