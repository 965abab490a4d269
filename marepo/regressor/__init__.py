"""marepo's map-relative pose regressor: scene coordinates + intrinsics -> camera-to-world pose."""

from marepo.regressor.model import MarepoRegressor, RegressorConfig
from marepo.regressor.optim import RegressorOptimConfig, build_optimizer, build_scheduler, for_finetuning, train_step

__all__ = ["MarepoRegressor", "RegressorConfig", "RegressorOptimConfig", "build_optimizer", "build_scheduler",
           "for_finetuning", "train_step"]
