"""The hardened station: login throttling and lockout, constant-time refusal, roles and the admin page, the
host allow-list, where the review page may listen (TLS, proxy), the production servers, 0600 files and the
link key sealed outside the database."""

from __future__ import annotations

import datetime as dt
import http.client
import ipaddress
import json
import re
import socket
import ssl
import statistics
import subprocess
import sys
import time
from collections import Counter
from http.cookies import SimpleCookie
from pathlib import Path
from urllib.parse import urlencode

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from mission.link.packet import new_key
from mission.station import auth
from mission.station.admin import run_key
from mission.station.cli import main as station_main
from mission.station.http_server import ExposureError, HttpOptions
from mission.station.link_key import PLAIN_SETTING, SEALED_SETTING, StationSecretError
from mission.station.service import Station
from mission.station.store import StationStore
from mission.station.throttle import LoginThrottle, ThrottlePolicy
from mission.station.web import create_app
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL

PASSWORD = "a long enough password"
ATTACKER, USER_ADDRESS = "203.0.113.7", "198.51.100.2"
ROOT = Path(__file__).resolve().parents[3]


class FakeClock:
    """An aware UTC clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = dt.datetime(2026, 6, 1, 12, 0, tzinfo=dt.UTC)

    def __call__(self) -> dt.datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += dt.timedelta(seconds=seconds)


def _login_token(client) -> str:
    page = client.get("/login").get_data(as_text=True)
    return re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)


def _try_login(client, username: str, password: str):
    return client.post(
        "/login", data={"username": username, "password": password, "csrf_token": _login_token(client)}
    )


def _client(app, address: str):
    client = app.test_client()
    client.environ_base["REMOTE_ADDR"] = address
    return client


@pytest.fixture()
def store(station_db):  # noqa: F811 - every test using it runs on SQLite and on PostgreSQL
    store = StationStore(station_db)
    auth.add_user(store, "ana", PASSWORD)
    yield store
    store.close()


def test_fifty_wrong_passwords_lock_for_a_growing_time_and_the_right_one_then_works_elsewhere(store):
    clock = FakeClock()
    app = create_app(store, throttle=LoginThrottle(store, clock=clock), login_rate="1000 per minute")
    attacker, user = _client(app, ATTACKER), _client(app, USER_ADDRESS)
    statuses, lockouts = [], []
    for _ in range(50):  # one guess every 10 s: 50 guesses over 500 s
        response = _try_login(attacker, "ana", "wrong password")
        statuses.append(response.status_code)
        if response.status_code == 429:
            wait_s = int(response.headers["Retry-After"])
            assert 0 < wait_s <= 15 * 60
            if statuses[-2] == 401:  # the first refusal after a counted failure: the lockout it caused
                lockouts.append(wait_s)
        clock.advance(10)
    assert statuses[:5] == [401] * 5, "five failures before the first lockout"
    assert statuses.count(401) == 9 and statuses.count(429) == 41, "locked guesses are refused unchecked"
    assert lockouts == [20, 50, 110, 230], "30 s, doubling with each failure (minus the 10 s waited)"
    # The user is locked from every address while the attacker's lockout runs...
    response = _try_login(user, "ana", PASSWORD)
    assert response.status_code == 429 and int(response.headers["Retry-After"]) > 0
    # ...and logs in from another address once it has passed.
    clock.advance(int(response.headers["Retry-After"]))
    assert _try_login(user, "ana", PASSWORD).status_code == 303
    # The success cleared the user's counter (and the user's address's): one wrong password is a 401 again.
    assert _try_login(user, "ana", "a typo password").status_code == 401
    remaining = {row["key"]: row["failures"] for row in LoginThrottle(store, clock=clock).entries()}
    assert remaining == {"user:ana": 1, f"addr:{USER_ADDRESS}": 1, f"addr:{ATTACKER}": 9}


def test_unknown_names_lock_as_known_ones_do(store):
    clock = FakeClock()
    app = create_app(store, throttle=LoginThrottle(store, clock=clock), login_rate="1000 per minute")
    for i in range(5):
        assert _try_login(_client(app, f"192.0.2.{i}"), "nobody", "wrong password").status_code == 401
    response = _try_login(_client(app, "192.0.2.99"), "nobody", "wrong password")
    assert response.status_code == 429, "a lockout does not tell whether a name exists"


def test_a_lockout_holds_across_a_restart_and_a_second_station_process(store, station_db):  # noqa: F811
    first = create_app(store, login_rate="1000 per minute")
    for _ in range(5):
        assert _try_login(_client(first, ATTACKER), "ana", "wrong password").status_code == 401
    # A second store on the same database: a restarted station, or another station process on PostgreSQL.
    other = StationStore(station_db)
    try:
        response = _try_login(_client(create_app(other), ATTACKER), "ana", PASSWORD)
    finally:
        other.close()
    assert response.status_code == 429 and 0 < int(response.headers["Retry-After"]) <= 30


def test_the_login_rate_limit_answers_429_per_address(tmp_path):
    with StationStore(tmp_path / "station.db") as store:
        app = create_app(store)  # the default: 10 logins a minute per address
        flood, other = _client(app, ATTACKER), _client(app, USER_ADDRESS)
        answers = [flood.post("/login", data={"username": "ana"}).status_code for _ in range(10)]
        assert answers == [403] * 10, "without the login form's token: refused, but counted"
        limited = flood.post("/login", data={"username": "ana"})
        assert limited.status_code == 429 and 1 <= int(limited.headers["Retry-After"]) <= 60
        assert other.post("/login", data={"username": "ana"}).status_code == 403, "per address"


def test_refusing_an_unknown_name_takes_as_long_as_a_wrong_password(tmp_path):
    """What a refusal costs in this thread's CPU seconds (what its wall time is made of, without the time
    other processes take), as the median over rounds of each name's cost over the known name's in the same
    round: a burst of load elsewhere (memory traffic slows even this thread's CPU seconds) then falls on both
    sides of a ratio, not on one name's median (before the dummy hash, an unknown name cost twice)."""
    with StationStore(tmp_path / "station.db") as store:
        auth.add_user(store, "ana", PASSWORD)
        auth.add_user(store, "old", PASSWORD)
        auth.set_disabled(store, "old", True)
        never_locks = LoginThrottle(store, ThrottlePolicy(max_failures=10**6))
        client = _client(create_app(store, throttle=never_locks, login_rate="1000 per minute"), ATTACKER)
        token = _login_token(client)
        times: dict[str, list[float]] = {"ana": [], "nobody": [], "old": []}
        for _ in range(25):  # interleaved, so whatever else runs hits all alike
            for name, samples in times.items():
                start = time.thread_time()
                response = client.post(
                    "/login", data={"username": name, "password": "x" * 12, "csrf_token": token}
                )
                samples.append(time.thread_time() - start)
                assert response.status_code == 401
    for name in ("nobody", "old"):
        ratio = statistics.median(cost / known for cost, known in zip(times[name], times["ana"]))
        assert 0.9 < ratio < 1.1, f"{name}: {ratio:.3f} of a known name's refusal"


class _Lines:
    """A stdin holding one line."""

    def __init__(self, line: str) -> None:
        self.line = line

    def readline(self) -> str:
        return self.line + "\n"


def test_roles_admin_routes_and_the_adduser_command(tmp_path, monkeypatch):
    db = tmp_path / "station.db"
    for argv, stdin in (
        (["station", "adduser", "--db", str(db), "--username", "ana", "--password-stdin"], PASSWORD),
        (["station", "adduser", "--db", str(db), "--username", "eva", "--password-stdin", "--role", "admin"],
         PASSWORD),
    ):  # fmt: skip
        monkeypatch.setattr(sys, "stdin", _Lines(stdin))
        assert station_main(argv) == 0
    with pytest.raises(SystemExit):
        station_main(["station", "adduser", "--db", str(db), "--username", "bob", "--role", "owner"])
    with StationStore(db) as store:
        assert (auth.user_role(store, "ana"), auth.user_role(store, "eva")) == ("reviewer", "admin")
        assert auth.user_role(store, "bob") is None
        app = create_app(store, link_stats=Counter(bad_auth=3, replayed=2, chunks_received=40))
        reviewer, admin = app.test_client(), app.test_client()
        _sign_in(reviewer, "ana")
        _sign_in(admin, "eva")
        for path in ("/admin", "/api/admin/link-stats", "/api/admin/users", "/api/admin/login-failures"):
            assert reviewer.get(path).status_code == 403, path
            assert admin.get(path).status_code == 200, path
        stats = admin.get("/api/admin/link-stats").json
        assert stats["bad_auth"] == 3 and stats["replayed"] == 2 and stats["malformed"] == 0
        page = admin.get("/admin").get_data(as_text=True)
        assert re.search(r"bad_auth \(dropped\)</td><td>3<", page) and 'data-user="ana"' in page


def _sign_in(client, username: str, password: str = PASSWORD) -> str:
    assert _try_login(client, username, password).status_code == 303
    home = client.get("/").get_data(as_text=True)
    return re.search(r'name="csrf_token" value="([^"]+)"', home).group(1)


def test_the_admin_page_manages_users_and_unlocks(store):
    auth.add_user(store, "eva", PASSWORD, role=auth.ADMIN)
    clock = FakeClock()
    app = create_app(store, throttle=LoginThrottle(store, clock=clock), login_rate="1000 per minute")
    admin = app.test_client()
    csrf = _sign_in(admin, "eva")

    def post(path, **form):
        return admin.post(path, data={"csrf_token": csrf, **form})

    assert post("/admin/users", username="bob", password=PASSWORD, role="admin").status_code == 303
    assert auth.user_role(store, "bob") == "admin"
    assert post("/admin/users", username="bob", password=PASSWORD).status_code == 400, "exists"
    assert post("/admin/users", username="cy", password="short").status_code == 400
    assert post("/admin/users/bob/role", role="reviewer").status_code == 303
    assert auth.user_role(store, "bob") == "reviewer"
    # Disabling ends the user's sessions and refuses its password; enabling gives both back.
    ana = app.test_client()
    _sign_in(ana, "ana")
    assert post("/admin/users/ana/disable").status_code == 303
    assert ana.get("/api/counts").status_code == 401 and auth.user_role(store, "ana") is None
    assert _try_login(app.test_client(), "ana", PASSWORD).status_code == 401
    assert post("/admin/users/ana/enable").status_code == 303
    _sign_in(app.test_client(), "ana")
    assert post("/admin/users/bob/remove").status_code == 303
    assert [u["username"] for u in admin.get("/api/admin/users").json] == ["ana", "eva"]
    # The last admin can be neither demoted nor removed nor disabled.
    assert post("/admin/users/eva/role", role="reviewer").status_code == 400
    assert post("/admin/users/eva/remove").status_code == 400
    assert auth.user_role(store, "eva") == "admin"
    # A locked user is unlocked by the admin: the lockout is shown, and gone after the unlock.
    attacker = _client(app, ATTACKER)
    for _ in range(5):
        _try_login(attacker, "ana", "wrong password")
    assert _try_login(app.test_client(), "ana", PASSWORD).status_code == 429
    locked = {row["key"]: row["retry_after_s"] for row in admin.get("/api/admin/login-failures").json}
    assert locked["user:ana"] == 30 and locked[f"addr:{ATTACKER}"] == 30
    assert "user:ana" in admin.get("/admin").get_data(as_text=True)
    assert post("/admin/unlock", key="user:ana").status_code == 303
    assert _try_login(app.test_client(), "ana", PASSWORD).status_code == 303
    assert _try_login(attacker, "ana", PASSWORD).status_code == 429, "the attacker's address stays locked"


def test_hosts_outside_the_allow_list_get_400(tmp_path):
    with StationStore(tmp_path / "station.db") as store:
        client = create_app(store, allowed_hosts=["station.example.org"]).test_client()
        for host in ("localhost", "127.0.0.1:8080", "station.example.org"):
            assert client.get("/login", headers={"Host": host}).status_code == 200, host
        for host in ("evil.example", "station.example.org.evil.example", "127.0.0.2"):
            assert client.get("/login", headers={"Host": host}).status_code == 400, host
            assert client.post("/login", headers={"Host": host}).status_code == 400, host


# -- a real station: servers, TLS, proxy, files ------------------------------------------------------------


def _request(address, method: str, path: str, headers=None, body=None, context=None):
    host, port = address
    if context is None:
        conn = http.client.HTTPConnection(host, port, timeout=10)
    else:
        conn = http.client.HTTPSConnection(host, port, timeout=10, context=context)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        response = conn.getresponse()
        return response.status, response.headers, response.read().decode()
    finally:
        conn.close()


def _cookies(headers) -> SimpleCookie:
    jar = SimpleCookie()
    for line in headers.get_all("Set-Cookie") or []:
        jar.load(line)
    return jar


def _http_login(address, username: str, password: str, headers=None, context=None):
    """A login over real HTTP: (status, response headers)."""
    headers = dict(headers or {})
    _, got, _ = _request(address, "GET", "/login", headers, context=context)
    token = _cookies(got)["sylvan_login_csrf"].value
    form = urlencode({"username": username, "password": password, "csrf_token": token})
    headers |= {"Cookie": f"sylvan_login_csrf={token}", "Content-Type": "application/x-www-form-urlencoded"}
    status, got, _ = _request(address, "POST", "/login", headers, form, context)
    return status, got


def _self_signed(directory: Path) -> tuple[Path, Path]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=1))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName(
            [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        .sign(key, hashes.SHA256())
    )  # fmt: skip
    cert_path, key_path = directory / "cert.pem", directory / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    key_path.write_bytes(pem)
    return cert_path, key_path


def _stop_with_an_idle_connection(station: Station, context=None) -> float:
    """Seconds ``stop()`` takes while a browser keeps a connection open."""
    sock = socket.create_connection(station.http_address, timeout=5)
    if context is not None:
        sock = context.wrap_socket(sock, server_hostname="127.0.0.1")
    try:
        start = time.monotonic()
        station.stop(timeout_s=3.0)
        return time.monotonic() - start
    finally:
        sock.close()


def test_beyond_loopback_only_with_tls_or_a_proxy(tmp_path, caplog):
    with pytest.raises(ExposureError, match="--tls-cert"):
        Station(tmp_path / "a.db", http="0.0.0.0:0", link="udp:127.0.0.1:0")
    with pytest.raises(ExposureError, match="together"):
        Station(tmp_path / "a.db", http="127.0.0.1:0", http_options=HttpOptions(tls_cert=tmp_path / "c.pem"))
    with pytest.raises(ExposureError, match="tls"):
        missing = HttpOptions(tls_cert=tmp_path / "none.pem", tls_key=tmp_path / "none.key")
        Station(tmp_path / "a.db", http="127.0.0.1:0", http_options=missing)
    with pytest.raises(ExposureError, match="not an IP"):
        Station(tmp_path / "a.db", http="127.0.0.1:0",
                http_options=HttpOptions(behind_proxy=True, trusted_proxy="proxy.example"))  # fmt: skip
    caplog.set_level("WARNING")
    station = Station(tmp_path / "b.db", http="0.0.0.0:0", link="udp:0.0.0.0:0",
                      http_options=HttpOptions(behind_proxy=True)).start()  # fmt: skip
    try:
        assert _request(("127.0.0.1", station.http_address[1]), "GET", "/login")[0] == 200
    finally:
        station.stop()
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("review page listens beyond loopback" in w for w in warnings)
    assert any("link listens beyond loopback" in w for w in warnings)


def test_the_cli_refuses_a_plain_page_beyond_loopback(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "mission.station.cli", "station", "--db", str(tmp_path / "s.db"),
         "--http", "0.0.0.0:0", "--link", "udp:127.0.0.1:0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2 and "--behind-proxy" in result.stderr


def test_https_station_secure_cookies_host_check_and_a_prompt_stop(tmp_path):
    cert, key = _self_signed(tmp_path)
    options = HttpOptions(tls_cert=cert, tls_key=key)
    station = Station(
        tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0", http_options=options
    )
    auth.add_user(station.store, "ana", PASSWORD)
    station.start()
    context = ssl.create_default_context(cafile=str(cert))
    try:
        with pytest.raises(ssl.SSLError):
            _request(station.http_address, "GET", "/login", context=ssl.create_default_context())
        try:  # plain HTTP to the TLS port: refused, or answered 400 by the server
            plain = _request(station.http_address, "GET", "/login")[0]
        except (ssl.SSLError, http.client.HTTPException, ConnectionError):
            plain = None
        assert plain in (None, 400)
        status, headers, _ = _request(station.http_address, "GET", "/login", context=context)
        assert status == 200 and _cookies(headers)["sylvan_login_csrf"]["secure"]
        assert headers["Strict-Transport-Security"]
        status, headers = _http_login(station.http_address, "ana", PASSWORD, context=context)
        assert status == 303 and _cookies(headers)["sylvan_session"]["secure"]
        evil = _request(station.http_address, "GET", "/login", {"Host": "evil.example"}, context=context)
        assert evil[0] == 400
    finally:
        assert _stop_with_an_idle_connection(station, context) < 4.0


def test_waitress_station_proxy_headers_link_counters_and_a_prompt_stop(tmp_path):
    plain = Station(tmp_path / "plain.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        assert _request(plain.http_address, "GET", "/login")[1]["Server"] == "sylvan", (
            "waitress, not werkzeug"
        )
        assert _request(plain.http_address, "GET", "/login", {"Host": "evil.example"})[0] == 400
        forwarded = {"X-Forwarded-For": "203.0.113.9", "X-Forwarded-Proto": "https"}
        got = _request(plain.http_address, "GET", "/login", forwarded)[1]
        assert not _cookies(got)["sylvan_login_csrf"]["secure"]
        assert _http_login(plain.http_address, "nobody", "wrong password", forwarded)[0] == 401
        keys = {row["key"] for row in LoginThrottle(plain.store).entries()}
        assert "addr:127.0.0.1" in keys and "addr:203.0.113.9" not in keys, "no proxy: headers ignored"
    finally:
        assert _stop_with_an_idle_connection(plain) < 4.0
    proxied = Station(tmp_path / "proxied.db", http="127.0.0.1:0", link="udp:127.0.0.1:0",
                      http_options=HttpOptions(behind_proxy=True))  # fmt: skip
    auth.add_user(proxied.store, "eva", PASSWORD, role=auth.ADMIN)
    proxied.start()
    try:
        # The proxy on this host forwards the client's address and scheme.
        status, headers = _http_login(proxied.http_address, "nobody", "wrong password", forwarded)
        assert status == 401
        assert "addr:203.0.113.9" in {row["key"] for row in LoginThrottle(proxied.store).entries()}
        status, headers = _http_login(proxied.http_address, "eva", PASSWORD, forwarded)
        session = _cookies(headers)["sylvan_session"]
        assert status == 303 and session["secure"]
        # Forged packets are dropped and counted where an admin sees them.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
            for _ in range(3):
                udp.sendto(b"\x00" * 48, proxied.link_address)
        deadline = time.monotonic() + 10
        while sum(proxied.receiver.stats.values()) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        cookie = {"Cookie": f"sylvan_session={session.value}"}
        status, _, body = _request(proxied.http_address, "GET", "/api/admin/link-stats", cookie)
        shown = json.loads(body)
        assert status == 200 and sum(shown.values()) == 3
        assert {name: n for name, n in shown.items() if n} == dict(proxied.receiver.stats)
    finally:
        proxied.stop()
    # A proxy elsewhere is trusted only from its own address: this host's forwarded headers are dropped.
    elsewhere = HttpOptions(behind_proxy=True, trusted_proxy="192.0.2.80")
    remote = Station(tmp_path / "remote.db", "127.0.0.1:0", "udp:127.0.0.1:0", http_options=elsewhere).start()
    try:
        assert _http_login(remote.http_address, "nobody", "wrong password", forwarded)[0] == 401
        assert {row["key"] for row in LoginThrottle(remote.store).entries()} == {
            "user:nobody",
            "addr:127.0.0.1",
        }
    finally:
        remote.stop()


def test_database_and_secret_files_are_private(tmp_path, monkeypatch):
    monkeypatch.setenv("SYLVAN_STATION_SECRET_FILE", str(tmp_path / "config" / "sylvan" / "station-secret"))
    db = tmp_path / "station.db"
    station = Station(db, http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        for path in (
            db,
            Path(f"{db}-wal"),
            Path(f"{db}-shm"),
            tmp_path / "config" / "sylvan" / "station-secret",
        ):
            assert path.stat().st_mode & 0o777 == 0o600, path
        assert (tmp_path / "config" / "sylvan").stat().st_mode & 0o777 == 0o700
    finally:
        station.stop()
    db.chmod(0o644)  # as an older Sylvan left it
    StationStore(db).close()
    assert db.stat().st_mode & 0o777 == 0o600, "tightened on opening"
    (tmp_path / "config" / "sylvan" / "station-secret").chmod(0o644)
    with pytest.raises(StationSecretError, match="chmod 600"):
        Station(db, http="127.0.0.1:0", link="udp:127.0.0.1:0")


def test_a_plain_link_key_is_sealed_on_first_open_and_gone_from_the_file(tmp_path, station_db):  # noqa: F811
    key = new_key()
    with StationStore(station_db) as store:
        store.set_setting(PLAIN_SETTING, key.hex())  # as schema 3 and before kept it
    secret = tmp_path / "secret"
    station = Station(station_db, http="127.0.0.1:0", link="udp:127.0.0.1:0", secret_file=secret).start()
    try:
        assert station.link_key == key, "the drones holding the key still deliver"
        assert station.store.setting(PLAIN_SETTING) is None
        assert key.hex() not in station.store.setting(SEALED_SETTING)
    finally:
        station.stop()
    assert bytes.fromhex(run_key(station_db, tmp_path / "link.key", secret).read_text()) == key
    with pytest.raises(StationSecretError, match="secret"):
        run_key(station_db, tmp_path / "other.key", tmp_path / "another-secret")
    if isinstance(station_db, Path):
        files = b"".join(p.read_bytes() for p in tmp_path.glob("station.db*"))
        assert key.hex().encode() not in files and key not in files
    # A key handed to a station is sealed too.
    handed = new_key()
    Station(station_db, http="127.0.0.1:0", link="udp:127.0.0.1:0", key=handed, secret_file=secret).stop()
    assert bytes.fromhex(run_key(station_db, tmp_path / "link.key", secret).read_text()) == handed
    if isinstance(station_db, Path):
        files = b"".join(p.read_bytes() for p in tmp_path.glob("station.db*"))
        assert handed.hex().encode() not in files and handed not in files
