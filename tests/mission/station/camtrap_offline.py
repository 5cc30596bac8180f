"""Validating a Camtrap DP package with frictionless without internet: the published Camtrap DP 1.0 URLs the
package names are answered from the station's copies (``mission/station/camtrap_dp/``); any other URL fails,
so nothing is fetched."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import frictionless
import requests
from requests.adapters import BaseAdapter
from requests.structures import CaseInsensitiveDict

from mission.station.exports.camtrap_dp import CAMTRAP_DP, vendored


class VendoredCamtrapDP(BaseAdapter):
    """A requests transport that serves the Camtrap DP 1.0 profile and table schemas from the package."""

    def send(self, request, **kwargs):
        if not request.url.startswith(CAMTRAP_DP):
            raise requests.ConnectionError(f"offline: {request.url} is not a Camtrap DP 1.0 file")
        response = requests.Response()
        response.status_code = 200
        response.url = request.url
        response.request = request
        response.headers = CaseInsensitiveDict({"Content-Type": "application/json"})
        response.raw = io.BytesIO(vendored(request.url.removeprefix(CAMTRAP_DP)))
        return response

    def close(self) -> None:
        """Nothing to release."""


def offline_session() -> requests.Session:
    session = requests.Session()
    for scheme in ("https://", "http://"):
        session.mount(scheme, VendoredCamtrapDP())
    return session


def validate_package(archive: bytes, directory: Path) -> frictionless.Report:
    """Unpack a Camtrap DP zip into ``directory`` and validate its datapackage.json with frictionless."""
    zipfile.ZipFile(io.BytesIO(archive)).extractall(directory)
    with frictionless.system.use_context(http_session=offline_session()):
        return frictionless.validate(str(directory / "datapackage.json"))
