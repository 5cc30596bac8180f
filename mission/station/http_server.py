"""The station's production HTTP servers, and the rule for where the review page may listen.

Plain HTTP is served by waitress (a pure-Python production WSGI server; threads, no development-server
debugger). Waitress has no TLS of its own (its maintainers leave TLS to a reverse proxy), so a station
given a certificate (``--tls-cert``/``--tls-key``) is served by cheroot, the CherryPy project's WSGI server,
with the standard library's ``ssl`` (TLS 1.2 at least).

Where it may listen: on a loopback address always. Beyond loopback only with TLS, or with
``behind_proxy``: a reverse proxy terminates TLS, e.g. nginx on the same host with ``proxy_pass
http://127.0.0.1:8080; proxy_set_header Host $host; proxy_set_header X-Forwarded-For $remote_addr;
proxy_set_header X-Forwarded-Proto $scheme;`` (then the station can stay on loopback, and the public name
goes in ``allowed_hosts``). Behind a proxy, waitress takes the client address and the scheme from
``X-Forwarded-For``/``X-Forwarded-Proto`` only when the connection comes from ``trusted_proxy`` (127.0.0.1
unless the proxy runs elsewhere), and drops those headers from anyone else; without ``behind_proxy`` it
always drops them, so no client can forge the address the login throttle counts. A station bound beyond
loopback logs a warning whatever protects it.
"""

from __future__ import annotations

import ipaddress
import logging
import ssl
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import waitress
from cheroot import wsgi as cheroot_wsgi
from cheroot.ssl.builtin import BuiltinSSLAdapter
from waitress import wasyncore

from mapping.errors import StationError
from mapping.network import is_loopback

log = logging.getLogger(__name__)

TRUSTED_PROXY = "127.0.0.1"


class ExposureError(StationError, ValueError):
    """The review page may not be served as asked: beyond loopback without TLS or a proxy, or with unusable
    TLS files."""


@dataclass(frozen=True)
class HttpOptions:
    """How the review page is exposed.

    Attributes:
        tls_cert: PEM certificate (chain) file: serve HTTPS. Needs ``tls_key``.
        tls_key: PEM private key file of ``tls_cert``.
        behind_proxy: a reverse proxy terminates TLS and forwards from ``trusted_proxy``.
        trusted_proxy: the proxy's IP address, the one peer whose ``X-Forwarded-*`` headers are believed.
        allowed_hosts: extra names the ``Host`` header may carry (the bound host, ``localhost`` and
            ``127.0.0.1`` always may); any other host is answered 400.
        threads: worker threads of the server.
    """

    tls_cert: Path | None = None
    tls_key: Path | None = None
    behind_proxy: bool = False
    trusted_proxy: str = TRUSTED_PROXY
    allowed_hosts: tuple[str, ...] = ()
    threads: int = 4

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None


def check_exposure(host: str, port: int, options: HttpOptions) -> None:
    """Refuse to listen beyond loopback without TLS or a proxy; warn whenever it listens beyond loopback.

    Raises:
        ExposureError: ``host`` is not loopback and neither TLS nor ``behind_proxy`` is configured, only
            one of ``tls_cert``/``tls_key`` is given, or ``trusted_proxy`` is not an IP address.
    """
    if (options.tls_cert is None) != (options.tls_key is None):
        raise ExposureError("--tls-cert and --tls-key go together")
    try:
        ipaddress.ip_address(options.trusted_proxy)
    except ValueError:
        raise ExposureError(f"--trusted-proxy {options.trusted_proxy!r} is not an IP address") from None
    if is_loopback(host):
        return
    if not (options.tls or options.behind_proxy):
        raise ExposureError(
            f"--http {host}:{port} is reachable beyond this machine: give --tls-cert and --tls-key, or run "
            "behind a TLS reverse proxy on this host with --behind-proxy (or bind 127.0.0.1)"
        )
    how = "HTTPS" if options.tls else "a reverse proxy (--behind-proxy)"
    log.warning("the review page listens beyond loopback on %s:%d, protected by %s", host, port, how)


class HttpServer(Protocol):
    """A WSGI server bound at construction: ``address`` is the (host, port) bound."""

    address: tuple[str, int]

    def serve_forever(self) -> None:
        """Serve until :meth:`shutdown`, in the calling thread (returns at once after a shutdown)."""

    def shutdown(self, timeout_s: float) -> None:
        """Stop serving, from any thread, served or not (idempotent): :meth:`serve_forever` returns, having
        given requests in progress at most ``timeout_s`` and closed the sockets."""


class _Lifecycle:
    """Serve once, shut down once, in either order and from two threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._serving = False
        self._closed = False

    def begin_serving(self) -> bool:
        """True if the server may serve now (it was not shut down first)."""
        with self._lock:
            self._serving = not self._closed
            return self._serving

    def close(self) -> str:
        """Marks the server shut down: ``"serving"`` or ``"idle"`` (it never served) the first time, then
        ``"closed"``."""
        with self._lock:
            was = "closed" if self._closed else "serving" if self._serving else "idle"
            self._closed = True
            return was


class WaitressServer:
    """Plain HTTP by waitress (see the module doc for the proxy headers)."""

    POLL_S = 0.2  # how soon the loop sees a shutdown

    def __init__(self, app: Callable, host: str, port: int, options: HttpOptions) -> None:
        proxy = (
            {
                "trusted_proxy": options.trusted_proxy,
                "trusted_proxy_headers": {"x-forwarded-for", "x-forwarded-proto"},
            }
            if options.behind_proxy
            else {}
        )
        self._server = waitress.create_server(
            app, host=host, port=port, threads=options.threads, ident="sylvan", **proxy
        )
        self.address = (self._server.effective_host, int(self._server.effective_port))
        self._state = _Lifecycle()
        self._stopping = threading.Event()
        self._drain_s = 0.0

    def serve_forever(self) -> None:
        if not self._state.begin_serving():
            return
        # waitress's own run() loops until its channels are gone; this loop also ends on a shutdown, and
        # then closes the channels in the thread that owns them (the trigger included, which no other
        # thread writes to once the shutdown is set).
        try:
            while not self._stopping.is_set():
                wasyncore.loop(self.POLL_S, self._server.adj.asyncore_use_poll, self._server._map, count=1)
        finally:
            self._server.task_dispatcher.shutdown(timeout=self._drain_s)
            self._close_all()

    def _close_all(self) -> None:
        for channel in list(self._server._map.values()):
            channel.close()

    def shutdown(self, timeout_s: float) -> None:
        """Stops the loop (its thread drains the workers for up to ``timeout_s``, then closes the sockets;
        join it), or closes the sockets of a server that never served."""
        self._drain_s = timeout_s
        state = self._state.close()
        if state == "serving":
            self._server.pull_trigger()  # wakes the loop now; the stop below is seen within POLL_S
            self._stopping.set()
        elif state == "idle":
            self._close_all()
            self._server.task_dispatcher.shutdown(timeout=0)


class TlsServer:
    """HTTPS by cheroot with the standard library's ``ssl``; certificate errors surface at construction."""

    def __init__(self, app: Callable, host: str, port: int, options: HttpOptions) -> None:
        try:
            adapter = BuiltinSSLAdapter(str(options.tls_cert), str(options.tls_key))
        except (ssl.SSLError, OSError) as error:
            raise ExposureError(
                f"--tls-cert {options.tls_cert} / --tls-key {options.tls_key}: {error}"
            ) from error
        adapter.context.minimum_version = ssl.TLSVersion.TLSv1_2
        self._server = cheroot_wsgi.Server(
            (host, port), app, numthreads=options.threads, server_name="sylvan"
        )
        self._server.ssl_adapter = adapter
        self._server.prepare()  # binds and starts the worker threads
        self.address = tuple(self._server.bind_addr[:2])
        self._state = _Lifecycle()

    def serve_forever(self) -> None:
        if self._state.begin_serving():
            self._server.serve()

    def shutdown(self, timeout_s: float) -> None:
        self._state.close()
        self._server.shutdown_timeout = timeout_s
        self._server.stop()


def make_server(app: Callable, host: str, port: int, options: HttpOptions) -> HttpServer:
    """The server for ``options``, bound (port 0: a free one).

    Raises:
        ExposureError: the exposure is refused (:func:`check_exposure`), or a TLS file cannot be used.
        OSError: the address cannot be bound (the message names ``--http``).
    """
    check_exposure(host, port, options)
    server = TlsServer if options.tls else WaitressServer
    try:
        return server(app, host, port, options)
    except OSError as error:
        reason = error.strerror or str(error)
        raise OSError(error.errno, f"--http {host}:{port}: cannot listen there ({reason})") from error
