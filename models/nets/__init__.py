"""Neural networks of SQPD-Net (thesis §2.3–2.5). Importing this package needs torch."""

from sqpd.models.nets.dynamics import (
    DynamicsConfig,
    DynamicsModel,
    DynamicsNetwork,
    DynamicsPrediction,
)

__all__ = ["DynamicsConfig", "DynamicsModel", "DynamicsNetwork", "DynamicsPrediction"]
