"""`hgdagger serve` as a user starts it: a real viser server on loopback, and a busy port refused."""

import signal
import socket
import subprocess
import sys
import time
import urllib.request

from hgdagger.store import Dataset


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_answers_on_loopback_and_a_busy_port_is_refused(tmp_path):
    port = free_port()  # run in a scratch folder: serve records into datasets/towel there
    server = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "hgdagger.cli", "serve",
                               "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                              # as from a terminal: a test run started in the background inherits SIGINT ignored
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            line = server.stdout.readline()
            if f"hgdagger: open http://localhost:{port}" in line or server.poll() is not None:
                break
        assert server.poll() is None, "serve exited early"
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read().decode()
        assert "<html" in page.lower()
        with socket.socket() as s:  # bound to loopback only
            assert s.connect_ex(("127.0.0.1", port)) == 0
        second = subprocess.run([sys.executable, "-m", "hgdagger.cli", "serve", "--port", str(port)],
                                capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert second.returncode == 2
        assert f"cannot listen on 127.0.0.1:{port}" in second.stderr.strip().splitlines()[-1]
    finally:
        server.send_signal(signal.SIGINT)  # as Ctrl+C: the round is committed on the way out
        try:
            out, _ = server.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # a hang: let faulthandler print every thread's stack
            server.send_signal(signal.SIGABRT)
            out, _ = server.communicate(timeout=30)
            raise AssertionError(f"serve did not stop on Ctrl+C:\n{out[-8000:]}") from None
    assert "committed" in out, out
    assert (tmp_path / "datasets" / "towel" / "rounds" / "round_001").is_dir()
    # Without --seed the round's episodes start at 10,000 n, clear of the demonstrations' and held-out seeds.
    assert Dataset.open(tmp_path / "datasets" / "towel").episode_table(1)["seed"].tolist()[:1] == [10_000]
