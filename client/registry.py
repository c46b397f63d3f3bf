"""Every operation of API v1: its name, its request model and its response model.

The service's routes and queryables, its validation and the clients' request building all
look operations up here. The models live in :mod:`sqpd.client.schema` (predict, repulse,
recognize, rollout) and :mod:`sqpd.client.plan_schema` (plan).
"""

from __future__ import annotations

from typing import Literal

from sqpd.client.plan_schema import PlanRequest, PlanResponse
from sqpd.client.schema import (
    PredictRequest,
    PredictResponse,
    RecognizeRequest,
    RecognizeResponse,
    RepulseRequest,
    RepulseResponse,
    RolloutRequest,
    RolloutResponse,
    WireModel,
)

OPERATIONS = ("predict", "repulse", "recognize", "rollout", "plan")
Operation = Literal["predict", "repulse", "recognize", "rollout", "plan"]
REQUEST_MODELS: dict[str, type[WireModel]] = {
    "predict": PredictRequest,
    "repulse": RepulseRequest,
    "recognize": RecognizeRequest,
    "rollout": RolloutRequest,
    "plan": PlanRequest,
}
RESPONSE_MODELS: dict[str, type[WireModel]] = {
    "predict": PredictResponse,
    "repulse": RepulseResponse,
    "recognize": RecognizeResponse,
    "rollout": RolloutResponse,
    "plan": PlanResponse,
}
