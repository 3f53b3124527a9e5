"""VeteranAD in PyTorch, one file per section of the paper (see veteranad.py for the map)."""

from rl_veteranad.model.config import VeteranADConfig, load_model_config
from rl_veteranad.model.losses import veteranad_loss
from rl_veteranad.model.veteranad import ModelInputError, VeteranAD

__all__ = ["ModelInputError", "VeteranAD", "VeteranADConfig", "load_model_config", "veteranad_loss"]
