"""``sylvan train``: the species detector (``sylvan train --data D ...``, as :mod:`detection.training.cli`
defines it) and, as a sub-command, the learned navigators' networks (``sylvan train policy NAME ...``,
:mod:`mission.simulated.learning.cli`; the DQN's from :mod:`mission.simulated.rl.cli`).

Composition level: the detector's training imports nothing of ``mission``, so the two meet here.
"""

from __future__ import annotations

from detection.training import cli as detector_cli
from mission.simulated.learning import cli as policy_cli
from mission.simulated.rl import cli as rl_cli


def add_subcommand(subparsers) -> None:
    """Registers ``sylvan train`` (the detector) with ``policy`` under it."""
    parser = detector_cli.add_subcommand(subparsers, data_required=False)
    targets = parser.add_subparsers(dest="train_target", metavar="policy", required=False)
    policy_cli.add_policy_parser(targets, others={rl_cli.POLICY: rl_cli.train_from_args})
