"""`hgdagger serve` as a user starts it: a real viser server on loopback, and a busy port refused."""

import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

from hgdagger.store import Dataset


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening_addresses(port: int) -> set[str]:
    """The local IPv4 and IPv6 addresses the kernel has a listening TCP socket on `port` for (/proc/net/tcp*)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(address)
                if len(raw) == 4:
                    found.add(socket.inet_ntop(socket.AF_INET, raw[::-1]))
                else:  # four little-endian 32-bit words
                    words = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
                    found.add(socket.inet_ntop(socket.AF_INET6, words))
    return found


def test_serve_answers_on_loopback_and_a_busy_port_is_refused(tmp_path):
    port = free_port()  # run in a scratch folder: serve records into datasets/towel there
    server = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "hgdagger.cli", "serve",
                               "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                              # as from a terminal: a test run started in the background inherits SIGINT ignored
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = ""
        while "hgdagger: open http://" not in line and server.poll() is None:  # pytest-timeout bounds a hang
            line = server.stdout.readline()
        assert server.poll() is None, "serve exited early"
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=120).read().decode()
        assert "<html" in page.lower()
        # Bound to 127.0.0.1 alone: the kernel lists that one listening address, and a connection to any other
        # address of the machine is refused (127.0.0.2 stands for them: a server bound to 0.0.0.0 answers there).
        assert listening_addresses(port) == {"127.0.0.1"}
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.2", port)) != 0
        assert f"hgdagger: open http://localhost:{port} " in line, line
        second = subprocess.run([sys.executable, "-m", "hgdagger.cli", "serve", "--port", str(port)],
                                capture_output=True, text=True, timeout=300, cwd=tmp_path)  # start-up on busy cores
        assert second.returncode == 2
        assert f"cannot listen on 127.0.0.1:{port}" in second.stderr.strip().splitlines()[-1]
    finally:
        server.send_signal(signal.SIGINT)  # as Ctrl+C: the round is committed on the way out
        try:
            out, _ = server.communicate(timeout=300)
        except subprocess.TimeoutExpired:  # a hang: let faulthandler print every thread's stack
            server.send_signal(signal.SIGABRT)
            out, _ = server.communicate(timeout=30)
            raise AssertionError(f"serve did not stop on Ctrl+C:\n{out[-8000:]}") from None
    assert "committed" in out, out
    assert (tmp_path / "datasets" / "towel" / "rounds" / "round_001").is_dir()
    # Without --seed the round's episodes start at 10,000 n, clear of the demonstrations' and held-out seeds.
    assert Dataset.open(tmp_path / "datasets" / "towel").episode_table(1)["seed"].tolist()[:1] == [10_000]
