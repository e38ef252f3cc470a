"""diffcam: differentiable camera-and-kinematics modelling in JAX.

The front door uses OpenCV's names and layouts; the `eqx.Module` pytrees underneath (`Camera`,
`Intrinsics`, the distortion models) are what to jit, vmap and differentiate.
"""

from . import rotation as rotation
from .camera import Camera as Camera
from .distortion import AbstractDistortion as AbstractDistortion
from .distortion import FisheyeDistortion as FisheyeDistortion
from .distortion import NoDistortion as NoDistortion
from .distortion import OpenCVDistortion as OpenCVDistortion
from .distortion import make_distortion as make_distortion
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
from .undistort import undistort_normalized as undistort_normalized

__version__ = "0.1.0"
