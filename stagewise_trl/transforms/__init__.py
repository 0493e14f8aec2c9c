from stagewise_trl.transforms._reward import RewardTransform  # noqa: F401
from stagewise_trl.transforms.backtrack import ContactBacktrack  # noqa: F401
from stagewise_trl.transforms.detection import (  # noqa: F401
    AnomalyDetector,
    DifferenceDetector,
    Peak,
    kde_density,
    locate_peak,
    opening,
)
from stagewise_trl.transforms.fixation import FixationReward, fixation_reward  # noqa: F401
from stagewise_trl.transforms.hand_eye import HandEyeLookup  # noqa: F401
from stagewise_trl.transforms.images import DownsampleImages  # noqa: F401
from stagewise_trl.transforms.touch_rewards import (  # noqa: F401
    C_CAM,
    C_CART,
    SPARSE_PENALTY,
    SPARSE_SUCCESS,
    CameraSpaceShaping,
    CartesianShaping,
    FollowingCameraSpaceShaping,
    SparsePenalty,
    sparse_reward,
)
