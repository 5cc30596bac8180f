"""Reinforcement learning in the Sylvan world: the ``Sylvan/ForestSurvey-v0`` Gymnasium environment.

Importing this package registers the environment (:func:`register_envs`), so with only gymnasium imported
``gymnasium.make("mission.simulated.rl:Sylvan/ForestSurvey-v0")`` works (Gymnasium's ``module:id`` form:
Gymnasium 1.x loads no plugin entry points), and after ``import mission.simulated.rl`` so does
``gymnasium.make("Sylvan/ForestSurvey-v0")``. The environment: :mod:`mission.simulated.rl.env`.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "Sylvan/ForestSurvey-v0"
ENTRY_POINT = "mission.simulated.rl.env:ForestSurveyEnv"


def register_envs() -> None:
    """Registers :data:`ENV_ID` with Gymnasium (idempotent). The environment truncates its own episodes at
    ``max_steps``: no ``TimeLimit`` wrapper is added."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)


register_envs()
