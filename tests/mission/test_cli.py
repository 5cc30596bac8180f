"""The sylvan command line: it writes what it says and turns bad input into a clear error."""

import logging

import cv2

from mission.cli import main


def test_world_picture_writes_a_png(tmp_path):
    out = tmp_path / "world.png"
    assert main(["world-picture", "--seed", "5", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 400 and image.shape[1] > 800
    assert image.std() > 20  # a map and a rendered view, not a blank page


def test_malformed_scenario_is_a_clear_error(tmp_path, caplog):
    scenario = tmp_path / "bad.yaml"
    scenario.write_text("world:\n  trees:\n    density_per_ha: -1\n")
    with caplog.at_level(logging.ERROR):
        assert main(["world-picture", "--scenario", str(scenario), "--out", str(tmp_path / "x.png")]) == 2
    assert "world.trees.density_per_ha" in caplog.text
    assert not (tmp_path / "x.png").exists()


def test_each_lazy_subcommand_is_registered_by_its_module():
    """The names listed for lazy import are the names the modules really register."""
    import argparse
    import importlib

    from mission.cli import MODULE_COMMANDS

    for name, (module, _) in MODULE_COMMANDS.items():
        commands = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).add_subcommand(commands)
        assert name in commands.choices, (name, module, list(commands.choices))
