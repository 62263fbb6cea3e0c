"""No one in: the emulator's remote server refuses WebSocket upgrades with a
foreign Origin or without its token (raw HTTP over a socket to 127.0.0.1),
its trace web page is off by default, python-can's own ``remote`` client and
the bench tool get in with the token; the bench tool refuses ``udp_multicast``
off the host before it sends anything."""

from __future__ import annotations

import base64
import os
import signal
import socket
import subprocess
import sys
import time

import can
import pytest

from bench_tool.transport import (TransportPolicyError, check_loopback_bus, client_channel,
                                  read_token_file)
from procs import GROUP, REPO, Emulator, end_group, popen_group

TOKEN = "s3cret-T0ken"


def upgrade(port: int, path: str = "/", **headers: str) -> int:
    """The HTTP status the server answers to a WebSocket upgrade request."""
    lines = [f"GET {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Upgrade: websocket",
             "Connection: Upgrade", f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}",
             "Sec-WebSocket-Version: 13", "Sec-WebSocket-Protocol: can.json.v1"]
    lines += [f"{k.replace('_', '-')}: {v}" for k, v in headers.items()]
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        status = s.makefile("rb").readline().decode()
    return int(status.split()[1])


def plain_get(port: int, path: str) -> int:
    import http.client
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("GET", path)
        return conn.getresponse().status
    finally:
        conn.close()


@pytest.fixture(scope="module")
def token_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("token") / "remote.token"
    path.write_text(TOKEN + "\n")
    path.chmod(0o600)
    return path


@pytest.fixture(scope="module")
def guarded(token_file):
    emu = Emulator("--serve-remote-token-file", str(token_file))
    yield emu
    emu.stop()


@pytest.fixture(scope="module")
def open_server():
    """No token, trace web page on."""
    emu = Emulator("--serve-remote-web")
    yield emu
    emu.stop()


def test_a_foreign_origin_is_refused_even_with_the_token(guarded):
    port = guarded.port
    assert upgrade(port, f"/?token={TOKEN}", Origin="http://evil.example") == 403
    assert upgrade(port, f"/?token={TOKEN}", Origin=f"http://127.0.0.1:{port + 1}") == 403
    assert upgrade(port, f"/?token={TOKEN}", Origin=f"http://127.0.0.1:{port}") == 101
    assert upgrade(port, f"/?token={TOKEN}", Origin=f"http://localhost:{port}") == 101
    assert upgrade(port, f"/?token={TOKEN}") == 101        # no Origin: not a browser


def test_without_a_token_server_only_the_origin_is_checked(open_server):
    port = open_server.port
    assert upgrade(port, "/", Origin="http://evil.example") == 403
    assert upgrade(port, "/") == 101


def test_a_missing_or_wrong_token_is_refused(guarded):
    port = guarded.port
    assert upgrade(port, "/") == 401
    assert upgrade(port, "/?token=wrong") == 401
    assert upgrade(port, "/token/wrong") == 401
    assert upgrade(port, "/", Authorization="Bearer wrong") == 401
    # each form of the right token opens it
    assert upgrade(port, f"/token/{TOKEN}") == 101
    assert upgrade(port, "/", Authorization=f"Bearer {TOKEN}") == 101
    assert upgrade(port, "/", X_Can_Token=TOKEN) == 101


def test_the_trace_web_page_is_off_unless_asked_for(guarded, open_server):
    assert plain_get(guarded.port, "/") == 404
    assert plain_get(open_server.port, "/") == 200
    assert plain_get(open_server.port, "/../../../../etc/hostname") == 404


def test_python_can_remote_client_gets_in_with_the_token_in_the_path(guarded):
    # python-can-remote 0.3's client sends only the URL's path: the query form would be lost
    url = client_channel(f"{guarded.url}?token={TOKEN}")
    assert url.endswith(f"/token/{TOKEN}")
    with can.Bus(interface="remote", channel=url) as bus:
        msg = None
        deadline = time.monotonic() + 30
        while msg is None and time.monotonic() < deadline:
            msg = bus.recv(timeout=1.0)
    assert msg is not None and msg.arbitration_id >= 0x100
    # without the token the upgrade is refused: python-can-remote 0.3 asserts the 101 status
    with pytest.raises(AssertionError, match="Unexpected response status"):
        can.Bus(interface="remote", channel=guarded.url)


def run_bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench_tool.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_the_bench_tool_gets_in_with_the_token_in_the_url_or_a_file(guarded, token_file):
    ok = run_bench("mode", "closed_loop_2d", "--timeout", "10", "-i", "remote",
                   "-c", f"{guarded.url}?token={TOKEN}")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    ok = run_bench("mode", "closed_loop_2d", "--timeout", "10", "-i", "remote", "-c", guarded.url,
                   "--remote-token-file", str(token_file))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    refused = run_bench("mode", "closed_loop_2d", "-i", "remote", "-c", guarded.url)
    assert refused.returncode == 3 and "cannot open the CAN bus" in refused.stdout
    assert "Traceback" not in refused.stdout + refused.stderr


def test_a_token_file_others_can_read_is_refused(tmp_path):
    path = tmp_path / "t"
    path.write_text(TOKEN)
    path.chmod(0o644)
    with pytest.raises(TransportPolicyError, match="readable by others"):
        read_token_file(path)
    path.chmod(0o600)
    assert read_token_file(path) == TOKEN
    result = subprocess.run([sys.executable, "-m", "ecu_emulator.cli", "--interface", "virtual",
                             "--serve-remote", "127.0.0.1:0", "--serve-remote-token-file",
                             str(tmp_path / "missing")], cwd=REPO, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2 and "token file" in result.stderr


def test_loopback_policy_of_the_bench():
    with pytest.raises(TransportPolicyError, match="hop_limit=0"):
        check_loopback_bus({"interface": "udp_multicast", "channel": GROUP})
    with pytest.raises(TransportPolicyError, match="hop_limit=0"):
        check_loopback_bus({"interface": "udp_multicast", "channel": GROUP, "hop_limit": 1})
    with pytest.raises(TransportPolicyError, match="loopback"):
        check_loopback_bus({"interface": "remote", "channel": "ws://192.0.2.1:54701/"})
    check_loopback_bus({"interface": "udp_multicast", "channel": GROUP, "hop_limit": 0})
    check_loopback_bus({"interface": "remote", "channel": "ws://127.0.0.1:54701/"})
    check_loopback_bus({"interface": "udp_multicast", "channel": GROUP}, allow_non_loopback=True)


def test_the_bench_refuses_udp_multicast_off_the_host_before_sending(tmp_path):
    port = 40000 + os.getpid() % 20000
    with can.Bus(interface="udp_multicast", channel=GROUP, port=port, hop_limit=0, fd=False) as ear:
        refused = run_bench("monitor", "--plain", "--duration", "1", "-i", "udp_multicast", "-c", GROUP,
                            "--bus-kwargs", f"port={port}", "fd=False")
        t_refused = time.time()
        assert refused.returncode == 2, refused.stdout + refused.stderr
        assert "hop_limit=0" in refused.stdout and "Traceback" not in refused.stdout + refused.stderr
        # the positive control: the same command on the host-local bus is heard by the ear,
        # and nothing it heard is older than the end of the refused command
        allowed = popen_group([sys.executable, "-m", "bench_tool.cli", "monitor", "--plain",
                               "--duration", "3", "-i", "udp_multicast", "-c", GROUP,
                               "--bus-kwargs", "hop_limit=0", f"port={port}", "fd=False"],
                              cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            first = None
            deadline = time.monotonic() + 60
            while first is None and time.monotonic() < deadline:
                first = ear.recv(timeout=1.0)
        finally:
            end_group(allowed, signal.SIGKILL)
    assert first is not None, "the allowed bench sent nothing: the control failed"
    assert first.timestamp > t_refused
