"""``sylvan train policy dqn_contrastive``: the DQN's trainer from the policy command's parsed arguments
(:func:`mission.simulated.learning.cli.add_policy_parser` takes it through ``others``)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

logger = logging.getLogger(__name__)

POLICY = "dqn_contrastive"


def train_from_args(args: argparse.Namespace) -> dict:
    """Trains the shipped DQN (:func:`mission.simulated.rl.train.train_shipped`; state under
    ``--data/rl/seedN``, ``--resume`` continues it) -> its summary (``checkpoint``: the path written)."""
    from mission.onboard.learned import checkpoints
    from mission.simulated.rl.train import AgentTrainConfig, train_shipped

    config = AgentTrainConfig(
        seed=args.seed, threads=args.threads, **({"steps": args.steps} if args.steps else {})
    )
    out = Path(args.out) if args.out is not None else checkpoints.default_policy_path(POLICY)
    summary = train_shipped(
        out,
        Path(args.data) / "rl" / f"seed{args.seed}",
        config=config,
        resume=args.resume,
        progress=getattr(args, "progress", True),
    )
    logger.info("%s: agent %s, obstacle classifier %s", POLICY, summary["agent"], summary["obstacle"])
    return summary
