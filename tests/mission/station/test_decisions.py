"""Decisions as a history: nothing overwritten silently (conflicts, reasons), bulk decisions all or nothing,
a review-made species leaving with its last individual, a second reviewer's validation, provisional names,
the detector's own guess assignable; on SQLite and on PostgreSQL, through the store and the web app."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mission.station import auth
from mission.station.service import Station
from mission.station.store import DecisionConflictError, ReviewError, StationStore
from mission.station.web import create_app
from tests.mission.station._records import MODEL, send, sighting, unit
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL
from tests.mission.station.test_station_web import PASSWORD, login


def _store_with(station_db, count: int, species_id: str | None = None):  # noqa: F811
    """A store with sp-1 in its catalogue and ``count`` individuals far apart (never merged)."""
    rng = np.random.default_rng(21)
    store = StationStore(station_db)
    store.add_species("sp-1", "Gentiana lutea", "great yellow gentian")
    records = [
        sighting(rng, f"drone-{i}", east_m=200.0 * i, species_id=species_id, embedding=unit(1, i))
        for i in range(count)
    ]
    send(store, *records)
    return store, [r.sighting_id for r in records]


def _decisions(store: StationStore) -> int:
    return store.conn.one("SELECT count(*) FROM decisions")[0]


def test_a_changed_decision_is_a_conflict_and_a_change_needs_a_reason(station_db):  # noqa: F811
    store, (sid,) = _store_with(station_db, 1)
    with store:
        first = store.decide(sid, "assign", "ana", "looks right", species_id="sp-1")
        assert first["decision_id"] == first["decisions"][-1]["id"] and first["status"] == "assigned"
        # Bo's page still showed the individual undecided: refused, with Ana's decision to show.
        with pytest.raises(DecisionConflictError) as caught:
            store.decide(sid, "reject", "bo", reason="blurred")
        current = caught.value.current
        assert (current["id"], current["username"], current["action"], current["species_id"]) == (
            first["decision_id"], "ana", "assign", "sp-1"
        )  # fmt: skip
        assert current["decided_utc"] == first["reviewed_utc"] and "ana" in str(caught.value)
        assert _decisions(store) == 1 and store.get_sighting(sid)["status"] == "assigned"
        with pytest.raises(ReviewError, match="needs a reason"):
            store.decide(sid, "reject", "bo", expected_decision_id=first["decision_id"], reason="  ")
        assert _decisions(store) == 1
        changed = store.decide(
            sid, "reject", "bo", "tail is grey", expected_decision_id=first["decision_id"], reason="blurred"
        )
        history = changed["decisions"]
        assert [(d["action"], d["username"], d["kind"]) for d in history] == [
            ("assign", "ana", "decision"), ("reject", "bo", "decision")
        ]  # fmt: skip
        assert history[0]["reason"] is None and history[0]["supersedes"] is None
        assert (history[1]["reason"], history[1]["supersedes"], history[1]["note"]) == (
            "blurred", history[0]["id"], "tail is grey"
        )  # fmt: skip
        assert changed["decision_id"] == history[1]["id"] and changed["reviewed_by"] == "bo"
        # The reference embedding the assignment gave sp-1 left with it.
        assert store.catalogue_changes(0, MODEL)[-1].prototype is None


def test_bulk_decisions_are_all_or_nothing(station_db):  # noqa: F811
    store, ids = _store_with(station_db, 4, species_id=None)
    with store:
        store.decide(ids[0], "reject", "ana")
        stale = dict.fromkeys(ids)  # the page was loaded before ids[0] was decided
        revision = store.catalogue_revision()
        with pytest.raises(DecisionConflictError) as caught:
            store.decide_many(ids, "confirm_new", "bo", scientific_name="Saxifraga nova", expected=stale)
        assert (
            list(caught.value.conflicts) == [ids[0]] and caught.value.conflicts[ids[0]]["action"] == "reject"
        )
        assert _decisions(store) == 1 and store.catalogue_revision() == revision
        with pytest.raises(ReviewError, match="no sighting"):
            store.decide_many([ids[1], "not-a-sighting"], "reject", "bo")
        assert _decisions(store) == 1
        # Three as one new species: one catalogue entry, each individual's embedding a reference of it.
        decided = store.decide_many(ids[1:], "confirm_new", "bo", scientific_name="Saxifraga nova")
        assert [d["sighting_id"] for d in decided] == ids[1:]
        species_ids = {d["decided_species_id"] for d in decided}
        assert len(species_ids) == 1 and all(d["status"] == "confirmed_new" for d in decided)
        [new_species] = [c for c in store.catalogue() if c["species_id"] in species_ids]
        assert new_species["scientific_name"] == "Saxifraga nova" and new_species["provisional"]
        [change] = [c for c in store.catalogue_changes(0, MODEL) if c.species_id in species_ids]
        mean = sum(np.array(unit(1, i)) for i in (1, 2, 3))
        assert change.prototype == pytest.approx(mean / np.linalg.norm(mean), abs=1e-6)
        # A bulk change needs the reason and every decision seen.
        seen = {d["sighting_id"]: d["decision_id"] for d in decided} | {ids[0]: decided[0]["decision_id"]}
        with pytest.raises(DecisionConflictError):
            store.decide_many(ids, "assign", "ana", species_id="sp-1", expected=seen, reason="sp-1 after all")
        seen[ids[0]] = store.get_sighting(ids[0])["decision_id"]
        with pytest.raises(ReviewError, match="reason"):
            store.decide_many(ids, "assign", "ana", species_id="sp-1", expected=seen)
        store.decide_many(ids, "assign", "ana", species_id="sp-1", expected=seen, reason="sp-1 after all")
        assert {s["decided_species_id"] for s in store.list_sightings(None)} == {"sp-1"}
        assert not species_ids & {c["species_id"] for c in store.catalogue()}, "no one stands on it"


def test_undoing_a_new_species_takes_it_out_of_the_catalogue(station_db):  # noqa: F811
    store, (a, b, c) = _store_with(station_db, 3, species_id=None)
    with store:
        confirmed = store.decide(a, "confirm_new", "ana", species_id="new-a", scientific_name="Felis nova")
        assigned = store.decide(b, "assign", "ana", species_id="new-a")
        store.decide(c, "assign", "ana", species_id="sp-1")
        revision = store.catalogue_revision()
        # Another individual still stands on it: it stays.
        store.decide(a, "reject", "bo", expected_decision_id=confirmed["decision_id"], reason="a stone")
        assert "new-a" in {s["species_id"] for s in store.catalogue()}
        store.decide(
            b, "assign", "bo", species_id="sp-1", expected_decision_id=assigned["decision_id"], reason="sp-1"
        )
        assert "new-a" not in {s["species_id"] for s in store.catalogue()}
        [removed] = [ch for ch in store.catalogue_changes(revision, MODEL) if ch.species_id == "new-a"]
        assert removed.removed and removed.prototype is None
        assert store.conn.one("SELECT count(*) FROM catalogue_embeddings WHERE species_id='new-a'")[0] == 0
        # A catalogue species (not made by a review) stays when its last individual leaves it.
        store.decide(
            c, "reject", "bo", expected_decision_id=store.get_sighting(c)["decision_id"], reason="blurred"
        )
        store.decide(
            b, "reject", "bo", expected_decision_id=store.get_sighting(b)["decision_id"], reason="blurred"
        )
        assert "sp-1" in {s["species_id"] for s in store.catalogue()}
        # Confirming again brings the name back (it was removed, so the id is free).
        again = store.decide(
            a, "confirm_new", "ana", species_id="new-a", scientific_name="Felis nova",
            expected_decision_id=store.get_sighting(a)["decision_id"], reason="it moved",
        )  # fmt: skip
        assert again["decided_species_id"] == "new-a"
        assert "new-a" in {s["species_id"] for s in store.catalogue()}


def test_a_second_reviewer_validates_and_a_change_clears_it(station_db):  # noqa: F811
    store, (sid, other) = _store_with(station_db, 2)
    with store:
        with pytest.raises(ReviewError, match="no decision"):
            store.decide(other, "validate", "bo")
        decided = store.decide(sid, "assign", "ana", species_id="sp-1")
        with pytest.raises(ReviewError, match="another reviewer"):
            store.decide(sid, "validate", "ana", expected_decision_id=decided["decision_id"])
        with pytest.raises(DecisionConflictError):
            store.decide(sid, "validate", "bo")  # bo had not seen the decision
        validated = store.decide(sid, "validate", "bo", "agree", expected_decision_id=decided["decision_id"])
        assert validated["validated_by"] == "bo" and validated["validated_utc"]
        assert validated["decision_id"] == decided["decision_id"], "it stands on the decision validated"
        last = validated["decisions"][-1]
        assert (last["kind"], last["action"], last["species_id"], last["supersedes"]) == (
            "validation", "validate", "sp-1", decided["decision_id"]
        )  # fmt: skip
        assert validated["status"] == "assigned" and validated["reviewed_by"] == "ana"
        with pytest.raises(ReviewError, match="validated by bo"):
            store.decide(sid, "validate", "cy", expected_decision_id=decided["decision_id"])
        changed = store.decide(
            sid, "reject", "cy", expected_decision_id=decided["decision_id"], reason="a look-alike"
        )
        assert changed["validated_by"] is None and changed["validated_utc"] is None
        assert changed["decisions"][-1]["supersedes"] == decided["decision_id"]


def test_confirmed_new_species_get_a_provisional_name_until_an_admin_names_them(station_db):  # noqa: F811
    store, (a, b, c) = _store_with(station_db, 3, species_id=None)
    with store:
        first = store.decide(a, "confirm_new", "ana")
        second = store.decide(b, "confirm_new", "ana", note="striped")
        assert (first["scientific_name"], second["scientific_name"]) == (
            "Unnamed sp. 1 (Sylvan)", "Unnamed sp. 2 (Sylvan)"
        )  # fmt: skip
        species = store.species(first["decided_species_id"])
        assert (
            species["provisional"] and species["source"] == f"sighting:{a}" and species["added_by"] == "ana"
        )
        with pytest.raises(ReviewError, match="already"):
            store.decide(c, "confirm_new", "ana", scientific_name="unnamed SP. 2 (Sylvan)")
        revision = store.catalogue_revision()
        named = store.edit_species(first["decided_species_id"], "Mustela nova", "striped weasel", "tax")
        assert not named["provisional"] and named["edited_by"] == "tax" and named["edited_utc"]
        assert named["revision"] == store.catalogue_revision() == revision + 1
        [change] = store.catalogue_changes(revision, MODEL)
        assert (change.scientific_name, change.vernacular_name) == ("Mustela nova", "striped weasel")
        assert store.get_sighting(a)["scientific_name"] == "Mustela nova", "the individual takes the name"
        assert store.get_sighting(a)["decisions"][-1]["scientific_name"] == "Unnamed sp. 1 (Sylvan)"
        with pytest.raises(ReviewError, match="called"):
            store.edit_species(second["decided_species_id"], "mustela NOVA", None, "tax")
        # Confirming the provisional name as it is: final, but nothing new for the drones.
        kept = store.edit_species(second["decided_species_id"], "Unnamed sp. 2 (Sylvan)", None, "tax")
        assert not kept["provisional"] and store.catalogue_revision() == revision + 1


def test_the_detectors_guess_is_assignable_on_a_standalone_station(tmp_path):
    rng = np.random.default_rng(22)
    station = Station(tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        store = station.store
        duck, squirrel = sighting(rng, species_id="sim:duck"), sighting(rng, east_m=300.0, species_id="sp-x")
        send(store, duck, squirrel)
        assert "sim:duck" in {c["species_id"] for c in store.catalogue()}, "seeded from the shipped one"
        assert store.decide(duck.sighting_id, "assign", "ana", species_id="sim:duck")["scientific_name"] == (
            "Anas platyrhynchos"
        )
        with pytest.raises(ReviewError, match="the detector's guess 'sp-x' is unknown"):
            store.decide(squirrel.sighting_id, "assign", "ana", species_id="sp-x")
    finally:
        station.stop()


def test_the_web_app_shows_a_conflict_and_asks_for_a_reason(station_db):  # noqa: F811
    store, (sid, other) = _store_with(station_db, 2)
    with store:
        auth.add_user(store, "ana", PASSWORD)
        client = create_app(store).test_client()
        csrf = login(client)
        url, headers = f"/api/sightings/{sid}/decision", {"X-CSRF-Token": csrf}
        first = client.post(url, headers=headers, json={"action": "assign", "species_id": "sp-1"})
        assert first.status_code == 200 and first.json["decision_id"]
        stale = client.post(url, headers=headers, json={"action": "reject", "expected_decision_id": None})
        assert stale.status_code == 409 and stale.json["current_decision"]["id"] == first.json["decision_id"]
        assert stale.json["current_decision"]["username"] == "ana" and "ana" in stale.json["error"]
        body = {"action": "reject", "expected_decision_id": first.json["decision_id"]}
        assert client.post(url, headers=headers, json=body).status_code == 400, "no reason"
        boolean = client.post(url, headers=headers, json=body | {"expected_decision_id": True})
        assert boolean.status_code == 400
        changed = client.post(url, headers=headers, json=body | {"reason": "blurred"})
        assert changed.status_code == 200 and changed.json["decisions"][-1]["reason"] == "blurred"
        # The page's form carries the decision it showed, and asks for a reason once there is one.
        page = client.get(f"/sightings/{sid}").get_data(as_text=True)
        assert f'name="expected_decision_id" value="{changed.json["decision_id"]}"' in page
        assert 'name="reason"' in page
        assert 'name="reason"' not in client.get(f"/sightings/{other}").get_data(as_text=True)
        form = {"action": "assign", "species_id": "sp-1", "csrf_token": csrf, "reason": "sp-1 after all"}
        stale_form = client.post(
            f"/sightings/{sid}/decision", data=form | {"expected_decision_id": str(first.json["decision_id"])}
        )
        assert stale_form.status_code == 409 and "reject" in stale_form.get_data(as_text=True)
        fresh = form | {"expected_decision_id": str(changed.json["decision_id"])}
        assert client.post(f"/sightings/{sid}/decision", data=fresh).status_code == 303
        final = store.get_sighting(sid)
        assert final["status"] == "assigned" and len(final["decisions"]) == 3


def test_two_reviewers_at_once_one_wins_the_other_sees_its_decision(station_db):  # noqa: F811
    """Two stations on one database (two connections), the same individual, both having seen it undecided."""
    store, (sid,) = _store_with(station_db, 1)
    other = StationStore(station_db)
    barrier, outcomes = threading.Barrier(2), {}

    def decide(name: str, on: StationStore, action: str) -> None:
        barrier.wait(5.0)
        try:
            outcomes[name] = on.decide(sid, action, name, species_id="sp-1")["decision_id"]
        except DecisionConflictError as error:
            outcomes[name] = error.current

    with store, other:
        threads = [threading.Thread(target=decide, args=("ana", store, "assign")),
                   threading.Thread(target=decide, args=("bo", other, "reject"))]  # fmt: skip
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(30.0)
        winner = store.get_sighting(sid)
        assert len(winner["decisions"]) == 1
        loser = "bo" if winner["reviewed_by"] == "ana" else "ana"
        assert outcomes[winner["reviewed_by"]] == winner["decision_id"]
        assert outcomes[loser]["id"] == winner["decision_id"] and outcomes[loser]["username"] != loser
