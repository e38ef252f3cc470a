"""diffcam: differentiable camera-and-kinematics modelling in JAX.

The front door uses OpenCV's names and layouts; the `eqx.Module` pytrees underneath (`Camera`,
`Intrinsics`, the distortion models) are what to jit, vmap and differentiate.
"""

from . import filters as filters
from . import frames as frames
from . import kinematics as kinematics
from . import mono as mono
from . import rotation as rotation
from . import stereo_eval as stereo_eval
from . import targets as targets
from .camera import Camera as Camera
from .distortion import AbstractDistortion as AbstractDistortion
from .distortion import FisheyeDistortion as FisheyeDistortion
from .distortion import NoDistortion as NoDistortion
from .distortion import OpenCVDistortion as OpenCVDistortion
from .distortion import make_distortion as make_distortion
from .homography import apply_homography as apply_homography
from .homography import find_homography as find_homography
from .matching import disparity as disparity
from .mono import ground_plane_range as ground_plane_range
from .mono import height_range as height_range
from .mono import known_size_range as known_size_range
from .mono import perspective_transform as perspective_transform
from .mono import warp_perspective as warp_perspective
from .pinhole import Intrinsics as Intrinsics
from .projection import camera_from_opencv as camera_from_opencv
from .projection import init_undistort_rectify_map as init_undistort_rectify_map
from .projection import project_points as project_points
from .projection import undistort_points as undistort_points
from .rotation import compose as compose
from .rotation import inverse as inverse
from .rotation import pose_matrix as pose_matrix
from .rotation import rodrigues as rodrigues
from .rotation import rvec_from_matrix as rvec_from_matrix
from .rotation import transform_points as transform_points
from .stereo import depth_from_disparity as depth_from_disparity
from .stereo import depth_sigma as depth_sigma
from .stereo import disparity_from_depth as disparity_from_depth
from .stereo import reproject_image_to_3d as reproject_image_to_3d
from .stereo import stereo_rectify as stereo_rectify
from .stereo import triangulate_points as triangulate_points
from .targets import bbox_measurements as bbox_measurements
from .targets import hsv_mask as hsv_mask
from .targets import mask_measurements as mask_measurements
from .undistort import undistort_normalized as undistort_normalized

__version__ = "0.1.0"
