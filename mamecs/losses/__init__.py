"""Losses, one file per algorithm; each is a TorchRL ``LossModule``."""

from mamecs.losses.mamecs import MAMECSLoss

__all__ = ["MAMECSLoss"]
