from stagewise_trl.transforms.detection import (  # noqa: F401
    AnomalyDetector,
    DifferenceDetector,
    Peak,
    kde_density,
    locate_peak,
    opening,
)
from stagewise_trl.transforms.fixation import FixationReward, fixation_reward  # noqa: F401
