"""fitting: estimation on top of diffcam's models (calibration, depth curves, IK, hand-eye)."""

from .calibrate import CalibrationResult as CalibrationResult
from .calibrate import calibrate_camera as calibrate_camera
from .corners import board_points as board_points
from .corners import find_chessboard_corners as find_chessboard_corners
from .depth_curve import DepthCurve as DepthCurve
from .depth_curve import cross_validate as cross_validate
from .depth_curve import fit_depth_curve as fit_depth_curve
from .hand_eye import HandEyeResult as HandEyeResult
from .hand_eye import calibrate_hand_eye as calibrate_hand_eye
from .ik import IKSolution as IKSolution
from .ik import solve_ik as solve_ik
from .io import read_camera_yaml as read_camera_yaml
from .io import read_stereo_yaml as read_stereo_yaml
from .io import write_camera_yaml as write_camera_yaml
from .io import write_stereo_yaml as write_stereo_yaml
from .joint_calibration import JointCalibrationResult as JointCalibrationResult
from .joint_calibration import joint_calibration as joint_calibration
from .joint_calibration import sequential_calibration as sequential_calibration
from .lm import structured_lm as structured_lm
from .stereo_calibrate import StereoCalibrationResult as StereoCalibrationResult
from .stereo_calibrate import stereo_calibrate as stereo_calibrate
