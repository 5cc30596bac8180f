"""The seed paper's Tables 3 and 4 in the Sylvan forest: DQN, double DQN, dueling DQN and the self-supervised
DQN without and with the obstacle classifier, each trained with the same budget, flown greedy from a
mid-path start on worlds none trained on; and the obstacle classifier's per-class accuracy.

    nice -n 10 .venv/bin/python bench/rl_agents.py --steps 30000 --work /tmp/rl-bench

Every agent trains ``--steps`` environment steps (``mission.simulated.rl.train.train_agent``, resumable from
``--work/VARIANT``; the same seed), then :func:`mission.simulated.rl.evaluate.evaluate` flies it on
``EVAL_WORLD_SEEDS`` x ``EVAL_REPEATS`` (moving worlds). Prints the table and writes it into BENCHMARKS.md's
"Reinforcement learning (issue 20)" section, subsection "DQN variants" (``--no-write``: print only).
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import sys
from pathlib import Path

from benchmarks_md import write_subsection  # the sibling module (bench/ is on sys.path)

from mission.simulated.rl.evaluate import EVAL_REPEATS, EVAL_WORLD_SEEDS, evaluate_agent
from mission.simulated.rl.train import VARIANTS, AgentTrainConfig, train_agent, train_obstacle_classifier

SECTION = "## Reinforcement learning (issue 20)"
SUBSECTION = "### DQN variants"
LABELS = {
    "dqn": "DQN",
    "double": "double DQN",
    "dueling": "dueling DQN",
    "contrastive": "self-supervised DQN",
    "contrastive+classifier": "self-supervised DQN + obstacle classifier",
}


def run(args) -> tuple[dict, dict]:
    from mission.simulated.rl.agent import export_q_network

    results, trained = {}, {}
    for variant in VARIANTS:
        config = AgentTrainConfig(variant=variant, steps=args.steps, seed=args.seed, envs=args.envs)
        model, summary = train_agent(config, args.work / variant, resume=True, progress=not args.no_progress)
        trained[variant] = summary
        q_net = export_q_network(model)
        results[variant] = evaluate_agent(q_net, None, EVAL_WORLD_SEEDS, args.repeats)
        if variant == "contrastive":
            classifier, obstacle = train_obstacle_classifier({}, args.obstacle_samples, args.seed)
            trained["classifier"] = {k: v for k, v in obstacle.items() if k != "history"}
            results["contrastive+classifier"] = evaluate_agent(
                q_net, classifier, EVAL_WORLD_SEEDS, args.repeats
            )
    return results, trained


def table(results: dict, trained: dict, repeats: int, command: str, machine: str) -> str:
    lines = [
        SUBSECTION,
        "",
        f"Command: `{command}` ({datetime.date.today().isoformat()}; {machine}). Greedy agents from a "
        f"mid-path start, moving worlds {list(EVAL_WORLD_SEEDS)} x {repeats} repeats; an episode ends at the "
        "goal (3 m), a collision, the corridor's edge or 60 steps.",
        "",
        "| agent | episodes | mean distance from the goal at the end (m) | mean collisions | goal rate "
        "| training steps | training s |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, label in LABELS.items():
        r = results.get(key)
        if r is None:
            continue
        t = trained.get(key.split("+")[0], {})
        lines.append(
            f"| {label} | {r['episodes']} | {r['mean_final_distance_m']:.2f} | {r['mean_collisions']:.2f} "
            f"| {r['goal_rate']:.2f} | {t.get('steps', '')} | {t.get('train_s', 0):.0f} |"
        )
    c = trained.get("classifier")
    if c:
        v = c["validation"]
        lines += [
            "",
            f"Obstacle classifier, validation worlds {c['validation_samples']} samples: crash "
            f"{100 * v['crash']:.1f} %, no crash {100 * v['no_crash']:.1f} % (the paper: 80 % / 95 %).",
        ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=EVAL_REPEATS)
    parser.add_argument("--obstacle-samples", type=int, default=2_000)
    parser.add_argument("--work", type=Path, default=Path("/tmp/sylvan-rl-bench"))
    parser.add_argument("--machine", default="2-core AMD EPYC VM, shared with other jobs")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    results, trained = run(args)
    (args.work / "results.json").write_text(json.dumps({"results": results, "trained": trained}, indent=1))
    text = table(
        results,
        trained,
        args.repeats,
        "nice -n 10 .venv/bin/python bench/rl_agents.py " + " ".join(sys.argv[1:]),
        args.machine,
    )
    print(text)
    if not args.no_write:
        write_subsection(SECTION, SUBSECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
