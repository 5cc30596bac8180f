from __future__ import annotations

import sqlite3

import cv2
import numpy as np
import pytest

from detection.runtime.catalogue import Catalogue, CatalogueError, import_csv, run


def jpeg(seed: int) -> bytes:
    image = np.random.default_rng(seed).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", image)[1].tobytes()


def test_add_list_remove_and_prototypes(tmp_path):
    path = tmp_path / "c.sqlite"
    with Catalogue.open(path) as cat:
        cat.add_species("sim:duck", "Anas platyrhynchos", "mallard", "species")
        cat.add_species("sim:cat", "Felis catus", "cat")
        cat.add_image("sim:duck", jpeg(0), np.array([1.0, 0.0]), "v1")
        cat.add_image("sim:duck", jpeg(1), np.array([0.0, 1.0]), "v1")
        cat.add_image("sim:cat", jpeg(2), np.array([-1.0, 0.0]), "v1")
        cat.add_image("sim:cat", jpeg(3))  # no embedding yet
        cat.set_threshold("v1", "distance", 0.3)
    with Catalogue.open(path, create=False) as cat:
        entries = {e.species_id: e for e in cat.list_species()}
        assert (
            entries["sim:duck"].scientific_name == "Anas platyrhynchos"
            and entries["sim:duck"].num_images == 2
        )
        species, protos = cat.prototypes("v1")
        assert species == ["sim:cat", "sim:duck"]
        np.testing.assert_allclose(protos[1], [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-6)
        np.testing.assert_allclose(protos[0], [-1.0, 0.0])
        assert cat.prototypes("v2")[0] == []
        assert cat.threshold("v1", "distance") == pytest.approx(0.3) and cat.threshold("v1", "energy") is None
        assert cat.reembed(lambda image: np.array([0.0, -1.0]), "v1") == 1
        cat.remove_species("sim:cat")
        assert [e.species_id for e in cat.list_species()] == ["sim:duck"]
        assert len(cat.images()) == 2  # the cat's images went with it
        with pytest.raises(CatalogueError):
            cat.remove_species("sim:cat")


def test_bad_input(tmp_path):
    text = tmp_path / "notes.sqlite"
    text.write_text("hello, not a database")
    with pytest.raises(CatalogueError, match="not a Sylvan catalogue"):
        Catalogue.open(text)
    other = tmp_path / "other.sqlite"
    db = sqlite3.connect(other)
    db.execute("CREATE TABLE t (x)")
    db.commit()
    db.close()
    with pytest.raises(CatalogueError, match="not a Sylvan catalogue"):
        Catalogue.open(other)
    with pytest.raises(FileNotFoundError):
        Catalogue.open(tmp_path / "missing.sqlite", create=False)
    with Catalogue.open(tmp_path / "c.sqlite") as cat:
        with pytest.raises(CatalogueError):
            cat.add_image("nobody", jpeg(0))
        cat.add_species("a", "A a")
        with pytest.raises(CatalogueError, match="JPEG"):
            cat.add_image("a", jpeg(0)[:-40])
        with pytest.raises(CatalogueError):
            cat.add_image("a", b"\x00" * 100)
        with pytest.raises(CatalogueError):
            cat.add_species("b", "B b", taxon_rank="tribe")


def test_import_csv_and_run(tmp_path):
    (tmp_path / "a.jpg").write_bytes(jpeg(5))
    (tmp_path / "b.jpg").write_bytes(jpeg(6))
    csv = tmp_path / "species.csv"
    csv.write_text(
        "species_id,scientific_name,common_name,taxon_rank,images\n"
        "x:fox,Vulpes vulpes,red fox,species,a.jpg;b.jpg\n"
        "x:oak,Quercus,oak,genus,\n"
    )
    db = tmp_path / "c.sqlite"
    with Catalogue.open(db) as cat:
        assert import_csv(cat, csv, detector=None) == 2
    entries = run(db, "list")
    assert [(e.species_id, e.num_images, e.taxon_rank) for e in entries] == [
        ("x:fox", 2, "species"),
        ("x:oak", 0, "genus"),
    ]
    assert [e.species_id for e in run(db, "remove", species_id="x:oak")] == ["x:fox"]
    bad = tmp_path / "bad.csv"
    bad.write_text("species_id,scientific_name,images\nx:y,Y y,missing.jpg\n")
    with Catalogue.open(db) as cat, pytest.raises(CatalogueError, match="bad.csv:2"):
        import_csv(cat, bad, detector=None)
