"""Losses: DDPG and TD3 with inverting gradients, and the fixation stages' auxiliary regression."""

from stagewise_trl.objectives.inverting_ddpg import (
    FastSoftUpdate,
    InvertGradientFn,
    InvertingGradientDDPGLoss,
    InvertingGradientTD3Loss,
    invert_gradients,
)

__all__ = ["FastSoftUpdate", "InvertGradientFn", "InvertingGradientDDPGLoss", "InvertingGradientTD3Loss",
           "invert_gradients"]
