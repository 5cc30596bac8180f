"""The shipped ``dqn_contrastive`` checkpoint in the seed paper's evaluation (its Tables 3 and 4 protocol):
greedy from a mid-path start on moving worlds no agent trained on, without and with its obstacle classifier,
and what the checkpoint records of its training.

    .venv/bin/python bench/rl_shipped.py [CHECKPOINT]

(default: the shipped ``mission/onboard/weights/dqn_contrastive.pt``). Prints JSON. The full comparison of
the DQN variants, each trained with the same budget, is ``bench/rl_agents.py``.
"""

from __future__ import annotations

import json
import sys
import time

import torch

from mission.onboard.learned.checkpoints import load_policy
from mission.simulated.rl.evaluate import EVAL_REPEATS, EVAL_WORLD_SEEDS, evaluate_agent


def main(argv: list[str]) -> int:
    torch.set_num_threads(1)
    agent, data = load_policy("dqn_contrastive", argv[0] if argv else None)
    out = {"training": data["training"]["agent"], "obstacle": data["training"]["obstacle"]}
    for name, classifier in (("self-supervised DQN", None), ("+ obstacle classifier", agent.obstacle)):
        started = time.perf_counter()
        out[name] = evaluate_agent(agent.q, classifier, EVAL_WORLD_SEEDS, EVAL_REPEATS)
        out[name]["wall_s"] = time.perf_counter() - started
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
