"""Three drones surveying side by side into one station, over a lossy radio: each specimen is one individual
in the queue, and a species a reviewer confirms mid-flight is no longer novel to any drone after its next
contact. Real Spotters (on rendered test frames), outboxes, senders, receiver and SQLite store; the radio is
the simulated lossy channel on a simulated clock."""

from __future__ import annotations

import numpy as np

from detection.runtime.catalogue_updates import OnboardCatalogue
from detection.runtime.novelty import NoveltyChecker
from detection.runtime.sighting import Sighting
from detection.runtime.spotter import Spotter, SpotterConfig
from mission.link.lossy_channel import ChannelProfile, SimChannel, run_fleet
from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender, SenderConfig
from mission.station.store import StationStore
from tests.detection.runtime.test_spotter import HOME, RIG, StubDetector, frame, nav, pixel_of
from tests.mission.link.test_link import KEY

DUCK = np.array([10.0, 1.0, 0.3])  # red: a catalogue species
BLUE_1 = np.array([9.0, -2.0, 0.3])  # blue: no catalogue species yet
BLUE_2 = np.array([9.0, 6.0, 0.3])  # another blue animal, seen after the species is confirmed
RED, BLUE = (255, 0, 0), (0, 0, 255)
FRAME_S = 0.1


class Drone:
    """One drone: Spotter with its onboard catalogue, outbox, sender and radio channels."""

    def __init__(self, k: int, tmp_path) -> None:
        checker = NoveltyChecker(
            ["sim:duck", "sim:cat"], np.array([[1.0, 0, 0], [0, 1.0, 0]]), {"distance": 0.3}
        )
        self.catalogue = OnboardCatalogue(checker, StubDetector.version)
        config = SpotterConfig(burst_size=2, drone_id=f"drone-{k}")
        self.spotter = Spotter(StubDetector(), self.catalogue, RIG, HOME, config)
        self.outbox = Outbox(tmp_path / f"outbox-{k}.db")
        self.sender = DroneSender(self.outbox, KEY, SenderConfig.radio(), catalogue=self.catalogue)
        profile = ChannelProfile(
            bandwidth_bps=57_600, latency_s=0.05, jitter_s=0.02, loss=0.1, bits_per_byte=10
        )
        self.up = SimChannel(profile, np.random.default_rng([k, 1]))
        self.down = SimChannel(profile, np.random.default_rng([k, 2]))
        self.x_m = -1.5 * k  # side by side: parallel lines 1.5 m apart
        self.records = []

    def see(self, t: int, specimens: list[tuple[tuple[int, int, int], np.ndarray]]) -> None:
        """Frame t, flying north at 1 m/s from y = -3 m, facing east."""
        state = nav(t, self.x_m, y_m=-3.0 + t * FRAME_S)
        squares = [(colour, *pixel_of(point, state)) for colour, point in specimens]
        records = self.spotter.process(frame(t, squares), state)
        for record in records:
            assert self.outbox.put(record)
        self.records += records


def fly(drones, receiver, frames: range, specimens, start_s: float) -> float:
    """The drones see ``frames`` (the radio runs a frame time after each); returns the link clock then (s)."""
    now = start_s
    for t in frames:
        for drone in drones:
            drone.see(t, specimens)
        run_fleet(
            [(d.sender, d.up, d.down) for d in drones], receiver, until_s=now + FRAME_S, start_s=now,
            stop_when=lambda now: False,
        )  # fmt: skip
        now += FRAME_S
    return now


def drain(drones, receiver, start_s: float) -> float:
    """Runs the radio until every outbox is empty and every drone has the station's catalogue revision;
    returns the link time then (s)."""
    revision = receiver.store.catalogue_revision()
    result = run_fleet(
        [(d.sender, d.up, d.down) for d in drones], receiver, until_s=start_s + 300.0, start_s=start_s,
        stop_when=lambda now: all(d.sender.idle() and d.catalogue.revision == revision for d in drones),
    )  # fmt: skip
    assert result.delivered_all, "the radio did not drain within 300 s"
    return start_s + result.sim_time_s


def distance_m(row, point: np.ndarray) -> float:
    """Horizontal distance (m) of a record's or a station row's position from a point (ENU)."""
    get = row.get if isinstance(row, dict) else lambda name: getattr(row, name)
    return float(np.linalg.norm(HOME.to_enu(get("lat_deg"), get("lon_deg"), get("alt_m"))[:2] - point[:2]))


def first_records(drone: Drone) -> list[Sighting]:
    return [r for r in drone.records if isinstance(r, Sighting)]


def queue_near(store: StationStore, point: np.ndarray) -> list[dict]:
    """The individuals the station shows (all but the merged) within 2 m of a point."""
    rows = [r for r in store.list_sightings(None, 1000) if r["status"] != "merged"]
    return [r for r in rows if distance_m(r, point) < 2.0]


def test_three_drones_one_individual_per_specimen_and_a_confirmed_species_reaches_every_drone(tmp_path):
    store = StationStore(tmp_path / "station.db")
    for species, vector in (("sim:duck", [1.0, 0, 0]), ("sim:cat", [0, 1.0, 0])):
        store.add_species(species, species.split(":")[1].title())
        store.add_reference_embedding(species, StubDetector.version, np.array(vector))
    receiver = StationReceiver(store, KEY, mtu_bytes=255, catalogue=store)
    drones = [Drone(k, tmp_path) for k in range(3)]

    # All three fly past the duck and the first blue animal: each reports both; the station merges them.
    now = drain(drones, receiver, fly(drones, receiver, range(40), [(RED, DUCK), (BLUE, BLUE_1)], 0.0))
    (duck,) = queue_near(store, DUCK)
    (blue,) = queue_near(store, BLUE_1)
    assert not duck["novel"] and duck["species_id"] == "sim:duck" and blue["novel"]
    assert store.counts()["merged"] == 4  # the other two drones' duck and blue animal
    assert all(sum(s.novel for s in first_records(d)) == 1 for d in drones)

    # Mid-flight, a reviewer confirms the blue animal as a new species.
    store.decide(
        blue["sighting_id"],
        "confirm_new",
        "reviewer",
        species_id="new:bluebird",
        scientific_name="Cyanornis novus",
    )
    revision = store.catalogue_revision()

    # Every drone learns it at its next contact (the test's clock waits for the last), then the drones fly on
    # and meet a second blue animal.
    contact_s = drain(drones, receiver, now)
    assert contact_s - now < 10.0  # a routine contact: the drones' in-step status goes every 5 s
    drain(drones, receiver, fly(drones, receiver, range(40, 90), [(RED, DUCK), (BLUE, BLUE_2)], contact_s))
    for drone in drones:
        assert drone.catalogue.revision == revision
        assert drone.spotter.stats.relabelled == 1  # its report of the first blue animal, now the new species
        (blue_2,) = [s for s in first_records(drone) if distance_m(s.metadata, BLUE_2) < 2.0]
        assert not blue_2.novel and blue_2.metadata.species_id == "new:bluebird"
    (second_blue,) = queue_near(store, BLUE_2)
    assert second_blue["status"] == "pending" and not second_blue["novel"]
    assert second_blue["species_id"] == "new:bluebird"
    # Each specimen once among the individuals the station shows; the rest merged into them.
    assert len(queue_near(store, DUCK)) == len(queue_near(store, BLUE_1)) == 1
    shown = [r for r in store.list_sightings(None, 1000) if r["status"] != "merged"]
    assert len(shown) == 3, [(r["status"], r["species_id"], r["novel"]) for r in shown]
    store.close()
    for drone in drones:
        drone.outbox.close()
