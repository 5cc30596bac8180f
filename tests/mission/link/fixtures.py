"""Synthetic sightings with small real JPEGs, for tests and benchmarks (seeded)."""

from __future__ import annotations

import cv2
import numpy as np

from detection.runtime.sighting import Sighting


def small_jpeg(rng: np.random.Generator, size_px: int = 16, quality: int = 80) -> bytes:
    """A JPEG of a random smooth colour gradient (a few hundred bytes at 16 px)."""
    ramp = np.linspace(0.0, 1.0, size_px)[None, :, None]
    colour_a, colour_b = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
    image = (colour_a + (colour_b - colour_a) * ramp) * np.ones((size_px, 1, 1))
    ok, buffer = cv2.imencode(".jpg", image.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buffer.tobytes()


def make_sighting(
    rng: np.random.Generator, index: int = 0, novel: bool | None = None, thumb_px: int = 16,
    burst: int = 1, burst_px: int = 32, drone_id: str = "drone-1",
) -> Sighting:  # fmt: skip
    """A plausible sighting near 46.5 N 7.9 E with a thumbnail and ``burst`` frames."""
    novel = bool(rng.random() < 0.3) if novel is None else novel
    return Sighting.create(
        t_ns=index * 1_000_000_000,
        lat_deg=46.5 + float(rng.normal(0, 1e-3)),
        lon_deg=7.9 + float(rng.normal(0, 1e-3)),
        alt_m=1200.0 + float(rng.normal(0, 5)),
        uncertainty_m=float(rng.uniform(1.0, 10.0)),
        novel=novel,
        species_id=None if novel else f"sp-{int(rng.integers(1, 5))}",
        scores={"detector": float(rng.uniform(0.5, 1.0)), "novelty": float(rng.uniform(0, 1))},
        model_version="test-0",
        drone_id=drone_id,
        thumbnail_jpeg=small_jpeg(rng, thumb_px),
        burst_jpeg=[small_jpeg(rng, burst_px) for _ in range(burst)],
    )
