"""Networks: touch actor/critic, fixation actor/critic (pixels), hand-eye MLP, scene autoencoder."""

from stagewise_trl.models.autoencoder import (
    ConvAutoencoder,
    autoencoder_metrics,
    load_autoencoder,
    save_autoencoder,
    to_float_image,
)
from stagewise_trl.models.fixation import (
    FixationActorNet,
    FixationCriticNet,
    StereoEncoder,
    make_fixation_actor,
    make_fixation_actor_critic,
    make_fixation_critic,
)
from stagewise_trl.models.mlp import (
    MLP,
    HandEyeMLP,
    TouchActorNet,
    TouchCriticNet,
    make_touch_actor,
    make_touch_critic,
)

__all__ = ["MLP", "HandEyeMLP", "TouchActorNet", "TouchCriticNet", "make_touch_actor", "make_touch_critic",
           "StereoEncoder", "FixationActorNet", "FixationCriticNet", "make_fixation_actor",
           "make_fixation_critic", "make_fixation_actor_critic",
           "ConvAutoencoder", "load_autoencoder", "save_autoencoder", "autoencoder_metrics", "to_float_image"]
