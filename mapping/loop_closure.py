"""Loop closure: place recognition over VO keyframes, geometric verification, a pose graph off the thread.

Settings live in :class:`LoopClosureConfig` (``EstimatorConfig.loop_closure``).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class LoopClosureConfig(BaseModel):
    """Settings of loop closure and relocalisation in :class:`mapping.estimator.Estimator`.

    Attributes:
        enabled: look for loops at every VO keyframe (and relocalise against a prior map).
    """

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(False, description="look for loops at VO keyframes and relocalise on a prior map")
