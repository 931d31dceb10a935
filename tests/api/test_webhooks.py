"""Webhook egress rules (api/core/egress.py, api/core/webhooks.py).

Refusals of addresses outside loopback are tested with the validator alone (no job, no socket): a
fake resolver stands for DNS. Every test that sends does so to a listener on 127.0.0.1.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, HTTPServer
from ipaddress import ip_address

import pytest
from fastapi.testclient import TestClient

from api.core.egress import EgressPolicy, EgressRefused, check_url, numeric_ipv4
from api.core.services import Services
from api.core.webhooks import DELIVERED, FAILED, WebhookSender, deliver, notify_job
from tests.api.routes_support import (  # noqa: F401
    add_scan_rows,
    assert_problem,
    outfit_fixture,
    subject_fixture,
)
from tests.api.test_routes_jobs import template_job

PUBLIC = "93.184.216.34"  # never connected to: only handed to the validator


def resolver_of(table: dict[str, list[str]]):
    def resolve(host: str, port: int) -> list[str]:
        if host not in table:
            raise socket.gaierror(socket.EAI_NONAME, "unknown")
        return table[host]

    return resolve


NAMES = resolver_of(
    {
        "hooks.example.com": [PUBLIC],
        "inside.example.com": ["10.0.0.5"],
        "metadata.example.com": ["169.254.169.254"],
        "half.example.com": [PUBLIC, "127.0.0.1"],
        "mapped.example.com": ["::ffff:127.0.0.1"],
        "localhost": ["127.0.0.1", "::1"],
    }
)


@pytest.mark.parametrize(
    ("url", "kind"),
    [
        ("http://169.254.169.254/latest/meta-data/", "link-local"),
        ("http://127.0.0.1:6379/", "loopback"),
        ("http://10.0.0.5:5432/", "private"),
        ("http://192.168.1.1/", "private"),
        ("http://172.16.0.1/", "private"),
        ("http://localhost/hook", "loopback"),
        ("http://LOCALHOST./hook", "loopback"),
        ("http://[::1]/hook", "loopback"),
        ("http://2130706433/", "loopback"),
        ("http://0x7f.1/", "loopback"),
        ("http://127.1/", "loopback"),
        ("http://[::ffff:127.0.0.1]/", "v4-mapped loopback"),
        ("http://[::ffff:a9fe:a9fe]/", "v4-mapped link-local"),
        ("http://[::127.0.0.1]/", "v4-compatible loopback"),
        ("http://[fe80::1]/", "link-local"),
        ("http://[fc00::1]/", "private"),
        ("http://100.64.0.1/", "CGNAT"),
        ("http://224.0.0.1/", "multicast"),
        ("http://[ff02::1]/", "multicast"),
        ("http://0.0.0.0/", "unspecified"),
        ("http://[::]/", "unspecified"),
        ("http://240.0.0.1/", "reserved"),
        ("http://inside.example.com/", "private"),
        ("http://metadata.example.com/", "link-local"),
        ("http://half.example.com/", "loopback"),
        ("http://mapped.example.com/", "v4-mapped loopback"),
    ],
)
def test_internal_addresses_are_refused(url: str, kind: str) -> None:
    with pytest.raises(EgressRefused) as caught:
        check_url(url, EgressPolicy(), NAMES)
    assert f"a {kind}" in caught.value.problem, caught.value.problem
    assert "public" in caught.value.accepted


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("ftp://hooks.example.com/", "scheme 'ftp'"),
        ("file:///etc/passwd", "scheme 'file'"),
        ("http://user:pw@hooks.example.com/", "user info"),
        ("http://[::1", "not a valid URL"),
        ("http://hooks.example.com/\x00", "not a valid URL"),
        ("http:///path", "no host"),
        ("http://nowhere.example.com/", "does not resolve"),
        ("http://%31%32%37.0.0.1/", "not a valid host name"),
        ("http://0177.0.0.1/", "not a valid URL"),  # httpx refuses octal; numeric_ipv4 reads it as 127.0.0.1
    ],
)
def test_malformed_urls_are_refused(url: str, needle: str) -> None:
    with pytest.raises(EgressRefused) as caught:
        check_url(url, EgressPolicy(), NAMES)
    assert needle in caught.value.problem, caught.value.problem


def test_numeric_hosts_are_read_as_inet_aton_does() -> None:
    for text in ("2130706433", "0x7f.1", "127.1", "0177.0.0.1", "0x7f000001", "127.0.0.1"):
        assert str(numeric_ipv4(text)) == "127.0.0.1", text
    for text in ("256.1.1.1", "1.2.3.4.5", "example.com", "1.2.3.z"):
        assert numeric_ipv4(text) is None, text


def test_public_hosts_and_the_allow_settings() -> None:
    target = check_url("https://hooks.example.com:8443/h?x=1", EgressPolicy(), NAMES)
    assert (target.host, target.port, target.address) == ("hooks.example.com", 8443, PUBLIC)
    assert check_url(f"http://{PUBLIC}/", EgressPolicy(), NAMES).address == PUBLIC
    allowed = EgressPolicy(allow_hosts=frozenset({"inside.example.com"}))
    assert check_url("http://inside.example.com/", allowed, NAMES).address == "10.0.0.5"
    with pytest.raises(EgressRefused, match="private"):  # the allow list names hosts, not ranges
        check_url("http://10.0.0.5/", allowed, NAMES)
    dev = EgressPolicy(allow_private=True)
    assert check_url("http://127.0.0.1:9/", dev, NAMES).address == "127.0.0.1"
    assert ip_address(check_url("http://[::ffff:10.0.0.1]/", dev, NAMES).address).ipv4_mapped == ip_address("10.0.0.1")
    for still in ("http://224.0.0.1/", "http://0.0.0.0/", "http://240.0.0.1/"):
        with pytest.raises(EgressRefused):
            check_url(still, dev, NAMES)


def test_job_creation_refuses_internal_webhooks(client: TestClient, services: Services, outfit: dict) -> None:
    """Each SSRF address of issue 18 answers 422 problem+json naming its address class; nothing is queued."""
    add_scan_rows(services, outfit["id"], 2)
    cases = {
        "http://169.254.169.254/latest/meta-data/": "link-local",
        "http://127.0.0.1:6379/": "loopback",
        "http://10.0.0.5:5432/": "private",
        "http://localhost/": "loopback",
        "http://[::1]/": "loopback",
        "http://2130706433/": "loopback",
        "http://0x7f.1/": "loopback",
        "http://100.64.0.1/": "CGNAT",
        "http://[::ffff:127.0.0.1]/": "loopback",
    }
    for url, kind in cases.items():
        body = assert_problem(template_job(client, outfit["id"], webhook_url=url), 422, kind)
        assert body["field"] == "webhook_url" and "public" in body["accepted"]
    assert client.get("/v1/jobs").json()["items"] == []


def test_one_validator_for_every_body_and_the_url_kept_as_written(
    client: TestClient, services: Services, outfit: dict, monkeypatch
) -> None:
    """A JSON body's URL is refused with check_url's own words (the one validator, which the multipart
    upload and the sender use too; no second parser), and a job keeps its URL exactly as it was sent."""
    monkeypatch.setattr(services.settings, "webhook_allow_private", True)
    add_scan_rows(services, outfit["id"], 2)
    long = "http://127.0.0.1/" + "a" * 2000
    for url, needle in (("ftp://127.0.0.1/", "scheme 'ftp'"), (long, "2017 characters, more than 2000")):
        json_body = assert_problem(template_job(client, outfit["id"], webhook_url=url), 422, needle)
        assert json_body["field"] == "webhook_url"
        with pytest.raises(EgressRefused, match=needle.replace("(", r"\(")):
            check_url(url, EgressPolicy(allow_private=True), NAMES)
    job = template_job(client, outfit["id"], webhook_url="http://127.0.0.1:9").json()
    assert job["webhook_url"] == "http://127.0.0.1:9"  # not normalised to ".../" by a URL type
    client.post(f"/v1/jobs/{job['id']}/cancel")
    assert services.webhooks.join(10)


# ---- sending: loopback listeners only ------------------------------------------------------------


class _Hook(BaseHTTPRequestHandler):
    received: list[dict] = []

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        self.rfile.read(int(self.headers["Content-Length"]))
        _Hook.received.append(dict(self.headers))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


@contextmanager
def hook_server() -> Iterator[int]:
    _Hook.received = []
    server = HTTPServer(("127.0.0.1", 0), _Hook)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_port
    finally:
        server.shutdown()
        thread.join(timeout=10)
        server.server_close()


def _settings(services: Services, **changes: object):
    return services.settings.model_copy(update=changes)


def test_send_time_check_and_pinning(services: Services) -> None:
    """The connection goes to the address checked at send time, with the URL's Host header; a name that
    resolves to loopback then (allowed at creation, or rebound since) is refused and nothing is sent."""
    with hook_server() as port:
        url = f"http://hook.test:{port}/h"
        to_loopback = resolver_of({"hook.test": ["127.0.0.1"]})
        allowed = _settings(services, webhook_allow_hosts=["hook.test"])
        assert deliver(url, {"a": 1}, "k", allowed, to_loopback) == DELIVERED
        ((headers,),) = [_Hook.received]
        assert headers["Host"] == f"hook.test:{port}"
        # removed from the allow list since the job was made: refused at send time
        assert deliver(url, {"a": 1}, "k", _settings(services), to_loopback) == FAILED
        # DNS rebinding: public when the job was made, loopback when it is sent
        check_url(url, EgressPolicy(), resolver_of({"hook.test": [PUBLIC]}))
        assert deliver(url, {"a": 1}, "k", _settings(services), to_loopback) == FAILED
        assert len(_Hook.received) == 1


@contextmanager
def raw_server(answer) -> Iterator[int]:
    """A loopback TCP server: each connection's request is read, then ``answer(conn)`` writes."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(4)
    stop = threading.Event()

    def serve() -> None:
        sock.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = sock.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(5)
                try:
                    conn.recv(65536)
                    answer(conn, stop)
                except OSError:
                    pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield sock.getsockname()[1]
    finally:
        stop.set()
        thread.join(timeout=10)
        sock.close()


def _trickle(conn: socket.socket, stop: threading.Event) -> None:
    """The slow loris: one byte every 0.1 s for up to 30 s (each read answers long before a read timeout)."""
    reply = b"HTTP/1.1 200 OK\r\nContent-Length: 100000\r\n\r\n" + b"x" * 100000
    for i in range(300):
        if stop.is_set():
            return
        conn.sendall(reply[i : i + 1])
        time.sleep(0.1)


def _flood(conn: socket.socket, stop: threading.Event) -> None:
    conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: 10000000\r\n\r\n")
    for _ in range(100):
        if stop.is_set():
            return
        conn.sendall(b"x" * 100_000)


def test_a_trickling_receiver_is_cut_at_the_deadline(services: Services, monkeypatch) -> None:
    monkeypatch.setattr("api.core.webhooks.ATTEMPTS", 1)
    settings = _settings(services, webhook_allow_private=True, webhook_timeout_s=1.0)
    with raw_server(_trickle) as port:
        start = time.monotonic()
        assert deliver(f"http://127.0.0.1:{port}/h", {"a": 1}, "k", settings) == FAILED
        took = time.monotonic() - start
    assert 0.9 <= took < 2.0, took


def test_a_long_answer_is_cut_at_the_size_cap(services: Services, monkeypatch) -> None:
    monkeypatch.setattr("api.core.webhooks.ATTEMPTS", 1)
    settings = _settings(services, webhook_allow_private=True, webhook_timeout_s=20.0, webhook_max_response_kb=64)
    with raw_server(_flood) as port:
        start = time.monotonic()
        assert deliver(f"http://127.0.0.1:{port}/h", {"a": 1}, "k", settings) == FAILED
        assert time.monotonic() - start < 10


def test_webhook_status_holds_no_network_error_text(
    client: TestClient, services: Services, outfit: dict, monkeypatch
) -> None:
    """A refused connection and an HTTP error both read ``failed``: no port-scanner oracle."""
    monkeypatch.setattr(services.settings, "webhook_allow_private", True)
    monkeypatch.setattr("api.core.webhooks.ATTEMPTS", 1)
    add_scan_rows(services, outfit["id"], 2)
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    closed.close()  # nothing listens there: the connection is refused
    job = template_job(client, outfit["id"], webhook_url=f"http://127.0.0.1:{port}/h").json()
    client.post(f"/v1/jobs/{job['id']}/cancel")
    assert services.webhooks.join(10)
    assert client.get(f"/v1/jobs/{job['id']}").json()["webhook_status"] == "failed"
    with raw_server(lambda conn, stop: conn.sendall(b"HTTP/1.1 405 No\r\nContent-Length: 0\r\n\r\n")) as open_port:
        job = template_job(client, outfit["id"], webhook_url=f"http://127.0.0.1:{open_port}/h").json()
        client.post(f"/v1/jobs/{job['id']}/cancel")
        assert services.webhooks.join(10)
    assert client.get(f"/v1/jobs/{job['id']}").json()["webhook_status"] == "failed"
    notify_job(services, "no-such-job")  # nothing to send, nothing raised


def test_the_sender_queue_is_bounded_and_drops_with_a_log(caplog) -> None:
    started, release = threading.Event(), threading.Event()
    sent: list[str] = []
    dropped: list[str] = []

    def send(job_id: str) -> None:
        started.set()
        release.wait(10)
        sent.append(job_id)

    sender = WebhookSender(send, size=1, on_drop=dropped.append)
    t0 = time.monotonic()
    assert sender.submit("a")
    assert started.wait(10)  # "a" is being sent (the thread holds it), the queue is empty
    assert sender.submit("b")  # waits in the queue
    assert not sender.submit("c")  # the queue is full: dropped
    assert time.monotonic() - t0 < 1.0  # submitting never waits for a receiver
    assert dropped == ["c"] and "webhook of job c dropped" in caplog.text
    assert not sender.join(0.1)
    release.set()
    assert sender.join(10) and sent == ["a", "b"]


def test_the_default_secret_is_warned_about_at_start_up(caplog) -> None:
    from api.core.settings import Settings
    from api.core.webhooks import warn_default_secret

    assert warn_default_secret(Settings(webhook_secret="change-me"))
    assert "FITE_WEBHOOK_SECRET is the default 'change-me'" in caplog.text
    caplog.clear()
    assert not warn_default_secret(Settings(webhook_secret="s3cr3t-of-mine"))
    assert caplog.text == ""
