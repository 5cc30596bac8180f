"""What a published export says about itself: public base URL, licence, contact, organisation, language,
title. Kept in the station's ``settings`` table (so the web download and ``sylvan station export`` agree),
overridden per export by command-line options.
"""

from __future__ import annotations

import dataclasses
import re
import uuid
from dataclasses import dataclass
from urllib.parse import urlsplit

from mapping.errors import StationError

SETTING_PREFIX = "export."
DATASET_ID_SETTING = "export.dataset_id"

# The licences GBIF accepts for a dataset (and so for its images): the identifier Camtrap DP and SPDX use,
# the legal-code URL Darwin Core and EML carry, and the title EML's intellectualRights shows.
LICENCES = {
    "CC0-1.0": ("http://creativecommons.org/publicdomain/zero/1.0/legalcode", "Public Domain (CC0 1.0)"),
    "CC-BY-4.0": (
        "http://creativecommons.org/licenses/by/4.0/legalcode",
        "Creative Commons Attribution (CC-BY) 4.0",
    ),
    "CC-BY-NC-4.0": (
        "http://creativecommons.org/licenses/by-nc/4.0/legalcode",
        "Creative Commons Attribution Non Commercial (CC-BY-NC) 4.0",
    ),
}
DEFAULT_LICENCE = "CC-BY-4.0"
_EMAIL = re.compile(r"^[^@\s]+@[^@\s]+\.[^@\s]+$")
_LANGUAGE = re.compile(r"^[a-z]{2,3}$")


class ExportError(StationError, ValueError):
    """An export cannot be built as asked (a bad setting, an unknown format); the message says which."""


@dataclass(frozen=True)
class ExportSettings:
    """The metadata of an export, as a publisher would fill it in GBIF's IPT.

    Attributes:
        public_url: the station's public base URL (``https://station.example.org/``, ending in ``/``);
            media identifiers are this plus ``media/<link_id>/<part_index>.jpg``. Empty: identifiers are the
            photos' paths inside the archive (not absolute, so not what GBIF wants).
        licence: one of :data:`LICENCES` (identifier or legal-code URL), for the data and every image.
        contact_name, contact_email: the person to ask about the data (EML contact and creator).
        organisation: who publishes it; also the images' rights holder unless ``rights_holder`` is set.
        rights_holder: who holds the rights to the images and records (default: the organisation).
        language: ISO 639-1 (or -2) code of the metadata's language.
        title: the dataset's title.
    """

    public_url: str = ""
    licence: str = DEFAULT_LICENCE
    contact_name: str = ""
    contact_email: str = ""
    organisation: str = "Sylvan base station"
    rights_holder: str = ""
    language: str = "en"
    title: str = "Sylvan drone survey sightings"

    def __post_init__(self) -> None:
        url = self.public_url.strip()
        if url:
            parts = urlsplit(url)
            if parts.scheme not in ("http", "https") or not parts.netloc or parts.query or parts.fragment:
                raise ExportError(f"public URL {url!r} is not an absolute http(s) base URL")
            url = url if url.endswith("/") else url + "/"
        object.__setattr__(self, "public_url", url)
        object.__setattr__(self, "licence", licence_id(self.licence))
        if self.contact_email and not _EMAIL.match(self.contact_email):
            raise ExportError(f"contact email {self.contact_email!r} is not an e-mail address")
        if not _LANGUAGE.match(self.language):
            raise ExportError(f"language {self.language!r} is not an ISO 639 code such as 'en'")
        if not self.title.strip():
            raise ExportError("an export needs a title")

    @property
    def licence_url(self) -> str:
        """The licence's legal-code URL."""
        return LICENCES[self.licence][0]

    @property
    def licence_title(self) -> str:
        return LICENCES[self.licence][1]

    @property
    def holder(self) -> str:
        """The rights holder of the records and images."""
        return self.rights_holder or self.organisation or self.contact_name

    def media_url(self, link_id: str, part_index: int, archive_path: str) -> str:
        """A photo's identifier: the station's absolute URL for it, or ``archive_path`` without a base URL."""
        if not self.public_url:
            return archive_path
        return f"{self.public_url}media/{link_id}/{part_index}.jpg"

    @classmethod
    def from_store(cls, store, **overrides: str | None) -> ExportSettings:
        """The settings stored in ``store``, each replaced by an override that is not None.

        Raises:
            ExportError: a stored or given value is invalid, or an override names no setting.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(overrides) - names
        if unknown:
            raise ExportError(f"no export setting {sorted(unknown)[0]!r}")
        values = {}
        for name in names:
            given = overrides.get(name)
            stored = store.setting(SETTING_PREFIX + name)
            if given is not None:
                values[name] = given
            elif stored is not None:
                values[name] = stored
        return cls(**values)

    def save(self, store) -> None:
        """Store every setting in ``store`` (the web download then uses them)."""
        for field in dataclasses.fields(self):
            store.set_setting(SETTING_PREFIX + field.name, getattr(self, field.name))


def licence_id(value: str) -> str:
    """The :data:`LICENCES` identifier of a licence given by identifier or legal-code URL.

    Raises:
        ExportError: a licence GBIF would not accept.
    """
    text = value.strip()
    for key, (url, _) in LICENCES.items():
        if text.lower() in (
            key.lower(),
            url,
            url.replace("http://", "https://"),
            url.removesuffix("/legalcode"),
        ):
            return key
    raise ExportError(f"licence {value!r} is not one GBIF accepts: {', '.join(LICENCES)} (or their URLs)")


def dataset_id(store) -> str:
    """The station's dataset UUID (made once): EML ``packageId`` and the Camtrap DP ``id``, so a republished
    export updates the same dataset."""
    return store.setdefault_setting(DATASET_ID_SETTING, str(uuid.uuid4()))
