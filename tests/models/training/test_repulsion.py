"""Fitting the repulsion balance β (training.repulsion.fit_balance) on repulsed truth."""

from __future__ import annotations

import torch

from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.models.training.repulsion import RepulsionTrainConfig, fit_balance


def test_beta_is_learned_back_from_repulsed_truth() -> None:
    """Truth made by repulsing with β = 0.6: fitting from β = 1e-10 moves β towards 0.6."""
    scenes = random_scenes(48, SceneSpec(min_objects=2, max_objects=3), seed=8).to(torch.float64)
    target = RepulsionConfig(balance=0.6)
    truth = repulse(scenes, target)
    train = (scenes.select(slice(0, 32)), truth.positions[:32], truth.quaternions[:32])
    val = (scenes.select(slice(32, 48)), truth.positions[32:], truth.quaternions[32:])
    config = RepulsionTrainConfig(data="-", dynamics="-", out="-", epochs=4, batch_size=8,
                                  lr=0.1, train_iterations=50)  # fmt: skip
    beta, figures = fit_balance(train, val, config, RepulsionConfig())
    assert beta > 0.3
    assert figures["val_loss"] < figures["val_loss_without_repulsion"]
