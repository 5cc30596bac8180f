from __future__ import annotations

import json
import socket

import cv2
import numpy as np
import pytest
import yaml

from detection.training.dataset import (
    NOVEL_SPECIES,
    TEST_SEED_START,
    RenderConfig,
    ViewRenderer,
    all_species_ids,
    build_dataset,
    look_at,
    read_yolo_labels,
    split_for_seed,
    world_config_for_split,
)
from mapping.cli_args import parse_seed_range, parse_wxh
from mapping.errors import ConfigError
from mapping.tasks import TaskRunner
from sim.world import World


def test_split_is_fixed_by_seed():
    assert split_for_seed(0) == "train"
    assert split_for_seed(4) == "val" and split_for_seed(9) == "val"
    assert split_for_seed(TEST_SEED_START) == "test" and split_for_seed(123456) == "test"
    with pytest.raises(ValueError):
        split_for_seed(-1)
    # train/val worlds never hold the held-out species, test worlds hold every species
    assert not set(NOVEL_SPECIES) & set(world_config_for_split("train").specimens.species)
    assert set(world_config_for_split("test").specimens.species) == set(all_species_ids())


def test_layout_is_yolo(tiny_dataset):
    data = yaml.safe_load((tiny_dataset / "data.yaml").read_text())
    assert data["train"] == "images/train" and data["nc"] == len(data["names"])
    names = [data["names"][i] for i in range(data["nc"])]
    images = sorted((tiny_dataset / "images" / "train").glob("*.jpg"))
    assert len(images) == 6 and len(list((tiny_dataset / "images" / "val").glob("*.jpg"))) == 6
    total = 0
    for image in images:
        boxes, classes = read_yolo_labels(
            tiny_dataset / "labels" / "train" / f"{image.stem}.txt", 160, 120, len(names)
        )
        total += len(boxes)
        assert (
            np.all(boxes[:, 2] > boxes[:, 0]) and np.all(boxes[:, :2] >= 0) and np.all(boxes[:, 2] <= 160.01)
        )
        assert not {names[k] for k in classes} & set(NOVEL_SPECIES)
    assert total >= 3
    meta = [json.loads(line) for line in (tiny_dataset / "meta" / "train.jsonl").read_text().splitlines()]
    assert {m["seed"] for m in meta} == {0}


def _files(root) -> dict[str, bytes]:
    files = {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    data = yaml.safe_load(files.pop("data.yaml"))
    assert data.pop("path") == str(root.resolve())
    files["data.yaml"] = yaml.safe_dump(data).encode()
    return files


def test_worker_processes_write_the_serial_dataset_byte_for_byte(tmp_path):
    config = RenderConfig(width_px=96, height_px=72, views_per_world=3, specimens_per_world=6)
    seeds = [4, 0, 1]  # a validation world between training worlds: the meta lines' order is the seeds'
    serial = build_dataset(tmp_path / "serial", seeds, config, progress=False)
    pooled = build_dataset(tmp_path / "pool", seeds, config, progress=False, runner=TaskRunner(workers=2))
    assert serial == pooled == {"train": 6, "val": 3, "test": 0}
    files = _files(tmp_path / "serial")
    assert files == _files(tmp_path / "pool")
    names = [json.loads(line)["name"] for line in files["meta/train.jsonl"].decode().splitlines()]
    assert names == [f"w{s:05d}_{k:04d}" for s in (0, 1) for k in range(3)]


def test_a_ray_address_that_does_not_answer_exits_2_before_anything_renders(tmp_path, caplog):
    import argparse

    from detection.training import cli

    parser = argparse.ArgumentParser()
    cli.add_subcommand(parser.add_subparsers())
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["train", "--data", str(tmp_path / "d"), "--render-seeds", "0-1", "--ray", f"127.0.0.1:{port}"]
    args = parser.parse_args(argv)
    assert args.func(args) == 2
    assert "does not answer" in caplog.text and not (tmp_path / "d").exists()


def test_boxes_match_the_specimens_ground_truth():
    config = RenderConfig(width_px=160, height_px=120)
    with World.build(world_config_for_split("train", 8), 3) as world:
        renderer = ViewRenderer(world, config)
        rng = np.random.default_rng(0)
        checked = 0
        for obj in [o for o in world.objects if o.kind == "specimen"][:4]:
            T = renderer.sample_pose(rng, obj, 8.0)
            view = renderer.render(T, rng)
            centre = obj.position_world_m + [0, 0, obj.height_m / 2]
            assert abs(np.linalg.norm(centre - T[:3, 3]) - 8.0) < 1.0
            p_cam = np.linalg.inv(T) @ np.append(centre, 1.0)
            u = renderer.camera.fx_px * p_cam[0] / p_cam[2] + renderer.camera.cx_px
            v = renderer.camera.fy_px * p_cam[1] / p_cam[2] + renderer.camera.cy_px
            for box, species, vis in zip(view.boxes_xyxy, view.species, view.visibility, strict=True):
                if species == obj.species_id and vis > 0.8 and box[0] <= u <= box[2]:
                    assert box[1] - 1 <= v <= box[3] + 1
                    checked += 1
                    break
        assert checked >= 2


def test_look_at_points_the_optical_axis():
    T = look_at(np.array([0.0, 0.0, 2.0]), np.array([10.0, 0.0, 2.0]))
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-9)  # image down = world down
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_bad_labels_and_seeds(tmp_path):
    bad = tmp_path / "x.txt"
    bad.write_text("0 0.5 0.5 0.1 0.1\n3 0.5 oops 0.1 0.1\n")
    with pytest.raises(ValueError, match="x.txt:2"):
        read_yolo_labels(bad, 100, 100, 8)
    assert parse_seed_range("3-5") == [3, 4, 5] and parse_seed_range("1,7") == [1, 7]
    with pytest.raises(ValueError):
        parse_seed_range("9-2")


def test_half_resolution_frame_is_what_a_camera_of_half_the_pixels_renders():
    from detection.training.training_set import half_resolution

    full = RenderConfig()
    half = full.at_resolution(320, 240)
    assert half.min_pixels == full.min_pixels // 4
    with World.build(world_config_for_split("train", 8), 3) as world:
        rng = np.random.default_rng(1)
        r_full, r_half = ViewRenderer(world, full), ViewRenderer(world, half)
        obj = next(o for o in world.objects if o.kind == "specimen")
        T = r_full.sample_pose(rng, obj, 8.0)
        big, small = r_full.render(T), r_half.render(T)
    image, boxes = half_resolution(big.image_rgb, big.boxes_xyxy)
    assert image.shape == small.image_rgb.shape and image.flags["C_CONTIGUOUS"]

    def detail(rgb):  # mean |Laplacian| of grey: how much pixel-scale texture (aliasing) a frame has
        return np.abs(cv2.Laplacian(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.CV_32F)).mean()

    # As sharp (as aliased) as the native render; an area average, which a renderer never does, is not.
    area = cv2.resize(big.image_rgb, (320, 240), interpolation=cv2.INTER_AREA)
    assert abs(detail(image) / detail(small.image_rgb) - 1) < 0.05
    assert detail(area) / detail(small.image_rgb) < 0.8
    assert len(small.boxes_xyxy) >= 1
    for box, species in zip(small.boxes_xyxy, small.species, strict=True):
        same = [b for b, s in zip(boxes, big.species, strict=True) if s == species]
        assert np.min(np.abs(np.asarray(same) - box).max(1)) <= 1.0


def test_camera_size_is_validated():
    assert RenderConfig().at_resolution(320, 240).min_pixels == 10
    with pytest.raises(ValueError):
        RenderConfig().at_resolution(8, 8)
    assert parse_wxh("320x240", "camera size") == (320, 240)
    with pytest.raises(ConfigError, match="WxH"):
        parse_wxh("320-240", "camera size")
