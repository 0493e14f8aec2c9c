"""Losses: DDPG with inverting gradients."""

from stagewise_trl.objectives.inverting_ddpg import (
    FastSoftUpdate,
    InvertGradientFn,
    InvertingGradientDDPGLoss,
    action_bounds,
    invert_gradients,
)

__all__ = ["FastSoftUpdate", "InvertGradientFn", "InvertingGradientDDPGLoss", "action_bounds", "invert_gradients"]
