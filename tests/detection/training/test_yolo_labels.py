"""bench/yolo_peer.py's label conversion: Sylvan's labels to Ultralytics rows and back (no Ultralytics)."""

from __future__ import annotations

import numpy as np
import yaml

from bench.yolo_peer import format_rows, write_yolo_dataset, xyxy_from_yolo_rows, yolo_label_rows
from detection.training.dataset import read_yolo_labels, yolo_lines

WIDTH, HEIGHT = 640, 480


def random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    x0, y0 = rng.uniform(0, WIDTH - 40, n), rng.uniform(0, HEIGHT - 40, n)
    return np.stack([x0, y0, x0 + rng.uniform(2, 40, n), y0 + rng.uniform(2, 40, n)], 1)


def test_rows_round_trip_to_pixel_boxes() -> None:
    boxes = random_boxes(np.random.default_rng(0), 50)
    classes = np.arange(50) % 6
    rows = yolo_label_rows(boxes, classes, WIDTH, HEIGHT)
    assert np.all((rows[:, 1:] >= 0) & (rows[:, 1:] <= 1))
    back, back_classes = xyxy_from_yolo_rows(rows, WIDTH, HEIGHT)
    np.testing.assert_allclose(back, boxes, atol=1e-9)
    np.testing.assert_array_equal(back_classes, classes)


def test_boxes_past_the_edge_are_clipped_to_the_image() -> None:
    rows = yolo_label_rows(np.array([[-5.0, 470.0, 30.0, 490.0]]), np.array([2]), WIDTH, HEIGHT)
    back, _ = xyxy_from_yolo_rows(rows, WIDTH, HEIGHT)
    np.testing.assert_allclose(back, [[0.0, 470.0, 30.0, 480.0]], atol=1e-9)


def test_dataset_conversion_keeps_the_source_boxes_and_renumbers_the_classes(tmp_path) -> None:
    """A Sylvan dataset of 6 species to a YOLO one of the 4 trained, in the detector's class order."""
    names = ["sim:duck", "sim:teddy", "shared:fish", "sim:cat", "shared:mandrill", "shared:plant"]
    class_names = ("sim:cat", "sim:duck", "shared:mandrill", "sim:teddy")
    source = tmp_path / "sylvan"
    rng = np.random.default_rng(1)
    truth = {}
    for split in ("train", "val"):
        (source / "images" / split).mkdir(parents=True)
        (source / "labels" / split).mkdir(parents=True)
        for k in range(3):
            name = f"w{k:05d}_{split}"
            (source / "images" / split / f"{name}.jpg").write_bytes(b"not decoded here")
            boxes, species = random_boxes(rng, 5), rng.integers(len(names), size=5)
            lines = yolo_lines(boxes, species.tolist(), WIDTH, HEIGHT)
            (source / "labels" / split / f"{name}.txt").write_text("".join(line + "\n" for line in lines))
            truth[(split, name)] = (boxes, [names[s] for s in species])
    (source / "data.yaml").write_text(
        yaml.safe_dump({"names": dict(enumerate(names)), "sylvan_image_size": [WIDTH, HEIGHT]})
    )

    data_yaml = write_yolo_dataset(source, tmp_path / "yolo", class_names)

    spec = yaml.safe_load(data_yaml.read_text())
    assert spec["names"] == dict(enumerate(class_names))
    for (split, name), (boxes, species) in truth.items():
        image = tmp_path / "yolo" / "images" / split / f"{name}.jpg"
        assert image.resolve() == (source / "images" / split / f"{name}.jpg").resolve()
        text = (tmp_path / "yolo" / "labels" / split / f"{name}.txt").read_text()
        rows = np.array([[float(f) for f in line.split()] for line in text.splitlines()]).reshape(-1, 5)
        got_boxes, got_classes = xyxy_from_yolo_rows(rows, WIDTH, HEIGHT)
        keep = [i for i, s in enumerate(species) if s in class_names]
        source_boxes, _ = read_yolo_labels(
            source / "labels" / split / f"{name}.txt", WIDTH, HEIGHT, len(names)
        )
        # Within the 6 decimals of both label files (1e-6 of 640 px), of the source labels and the boxes.
        np.testing.assert_allclose(got_boxes, source_boxes[keep], atol=2e-3)
        np.testing.assert_allclose(got_boxes, boxes[keep], atol=2e-3)
        assert [class_names[c] for c in got_classes] == [species[i] for i in keep]
    assert format_rows(np.zeros((0, 5))) == ""
