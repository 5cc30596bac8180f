"""``sylvan train policy NAME --seeds A-B``: a seed sweep gives the serial runs' results in worker processes;
the rendered worlds a run reads are the serial choice whichever executor renders them."""

from __future__ import annotations

import argparse
import json
import pickle
import socket
import time
from pathlib import Path

import pytest
import torch

from mapping.errors import ConfigError, SimulationError
from mission.onboard.learned.checkpoints import load_policy
from mission.simulated.learning import cli, dataset, sweep

WALL_CLOCK = ("render_s", "train_s", "size_mb", "checkpoint")
TINY = ["--samples-per-world", "6", "--train-worlds", "1", "--validation-worlds", "1", "--epochs", "1"]


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_policy_parser(parser.add_subparsers(dest="target"))
    args = parser.parse_args(["policy", *argv])
    args.progress = False
    return args


def _without_wall_clock(run: dict) -> dict:
    return {k: v for k, v in run.items() if k not in WALL_CLOCK}


def _weights(path) -> dict[str, torch.Tensor]:
    net, _ = load_policy("lrf_cnn", path)
    return net.state_dict()


def _shards(data_dir) -> dict[str, bytes]:
    return {str(p.relative_to(data_dir)): p.read_bytes() for p in sorted(data_dir.rglob("*.npz"))}


def run_tiny_sweep(out, *more: str) -> dict:
    """Two tiny lrf_cnn runs (seeds 3 and 4) into ``out``, their data in ``out/data`` -> sweep.json."""
    argv = ["lrf_cnn", "--seeds", "3-4", "--data", str(out / "data"), "--out", str(out), *TINY, *more]
    assert cli._main(_parse(argv)) == 0
    return json.loads((out / sweep.SWEEP_FILE).read_text())


def assert_same_sweep(a: dict, b: dict) -> None:
    """The same runs, but for wall-clock figures and where the checkpoints are; the same networks."""
    assert a["seeds"] == b["seeds"] and a["validation"] == b["validation"]
    assert [_without_wall_clock(r) for r in a["runs"]] == [_without_wall_clock(r) for r in b["runs"]]
    for run_a, run_b in zip(a["runs"], b["runs"], strict=True):
        wa, wb = _weights(run_a["checkpoint"]), _weights(run_b["checkpoint"])
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert _shards(Path(a["runs"][0]["checkpoint"]).parent / "data") == _shards(
        Path(b["runs"][0]["checkpoint"]).parent / "data"
    )


@pytest.fixture(scope="module")
def serial_sweep(tmp_path_factory):
    return run_tiny_sweep(tmp_path_factory.mktemp("serial-sweep"))


def test_a_sweep_writes_one_checkpoint_per_seed_and_the_metrics_spread(serial_sweep, capsys):
    out = Path(serial_sweep["runs"][0]["checkpoint"]).parent
    assert serial_sweep["seeds"] == [3, 4] and serial_sweep["policy"] == "lrf_cnn"
    assert [r["checkpoint"] for r in serial_sweep["runs"]] == [
        str(out / f"lrf_cnn-seed{s}.pt") for s in (3, 4)
    ]
    assert len(_shards(out / "data")) == 2  # one train and one validation world, rendered once
    first, second = (_weights(r["checkpoint"]) for r in serial_sweep["runs"])
    assert not all(torch.equal(first[k], second[k]) for k in first)  # two seeds, two networks
    metric = next(iter(serial_sweep["validation"]))
    values = [r["validation"][metric] for r in serial_sweep["runs"]]
    assert serial_sweep["validation"][metric]["mean"] == pytest.approx(sum(values) / 2)
    args = _parse(["lrf_cnn", "--seeds", "3-4", "--workers", "2", "--data", str(out / "data")])
    jobs = pickle.loads(pickle.dumps(sweep.run_jobs(args)))  # what travels to a worker
    assert [(j.seed, j.workers, j.ray, j.progress, j.seeds) for j in jobs] == [
        (3, 1, None, False, None),
        (4, 1, None, False, None),
    ]


@pytest.mark.slow
def test_a_sweep_in_two_workers_gives_the_serial_runs(serial_sweep, tmp_path):
    assert_same_sweep(serial_sweep, run_tiny_sweep(tmp_path, "--workers", "2"))


def test_a_world_that_cannot_be_rendered_gives_its_place_to_the_next_seed(tmp_path, monkeypatch):
    render_world = dataset.render_world
    bad = dataset.TRAIN_SEEDS[1]

    def refusing(world_seed, *args):
        if world_seed == bad:
            raise SimulationError(f"no poses in world {world_seed}")
        return render_world(world_seed, *args)

    monkeypatch.setattr(dataset, "render_world", refusing)
    paths, seeds = cli.render_split("train", 2, 3, tmp_path, progress=False)
    assert seeds == [dataset.TRAIN_SEEDS[0], dataset.TRAIN_SEEDS[2]]
    assert [p.name for p in paths] == [dataset.shard_path(tmp_path, s, 3, cli.DATA_SEED).name for s in seeds]
    note = dataset.shard_path(tmp_path / "train", bad, 3, cli.DATA_SEED).with_suffix(".failed")
    assert "no poses" in note.read_text()


def test_a_sweep_needs_distinct_seeds(tmp_path):
    with pytest.raises(ConfigError, match="distinct"):
        sweep.run_jobs(_parse(["dronet", "--seeds", "1,1", "--data", str(tmp_path)]))
    with pytest.raises(SystemExit):
        _parse(["dronet", "--seed", "1", "--seeds", "1-2"])  # one or the other


def test_a_ray_address_that_does_not_answer_exits_2_within_30_s_with_nothing_written(tmp_path, caplog):
    pytest.importorskip("ray")
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    started = time.monotonic()
    args = _parse(
        ["dronet", "--seeds", "0-1", "--data", str(tmp_path / "data"), "--ray", f"127.0.0.1:{port}"]
    )
    assert cli._main(args) == 2
    assert time.monotonic() - started < 30.0
    assert f"127.0.0.1:{port} does not answer" in caplog.text
    assert not list(tmp_path.iterdir())


def test_sylvan_train_takes_the_sweep_and_executor_options():
    from mission.cli import build_parser

    argv = ["train", "policy", "dqn_contrastive", "--seeds", "0-3", "--workers", "2"]
    args = build_parser(argv).parse_args(argv)
    assert (args.seeds, args.workers, args.ray) == ([0, 1, 2, 3], 2, None)
    argv = ["train", "--data", "D", "--render-seeds", "0-1", "--ray", "auto"]
    args = build_parser(argv).parse_args(argv)
    assert (args.render_seeds, args.ray, args.workers) == ([0, 1], "auto", 1)
