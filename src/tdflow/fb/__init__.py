"""tdflow.fb: the Forward-Backward representation (Touati & Ollivier 2021; Touati et al. 2023), trained
offline on a domain's reward-free dataset, with its z-conditioned actor (docs/fb.md).

Public API::

    from tdflow.fb import FBConfig, FBModel, train_fb, load_fb, get_fb_preset
    fb = train_fb(data, "maze", preset="cpu", seed=0)    # data: tdflow.Transitions of env observations
    w = fb.infer_z(next_obs, rewards)                    # zero-shot task embedding on the sphere
    returns = evaluate_return(fb.policy(w), "maze-loop")
"""

from tdflow.fb.config import PRESETS, FBConfig, get_fb_preset
from tdflow.fb.model import FBModel, FBPolicy, load_fb
from tdflow.fb.train import FBLearner, train_fb

__all__ = ["PRESETS", "FBConfig", "FBLearner", "FBModel", "FBPolicy", "get_fb_preset", "load_fb", "train_fb"]
