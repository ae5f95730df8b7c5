"""Fixtures shared by every test package: a real mosquitto broker.

``mosquitto`` is an anonymous broker on a free loopback port. ``broker`` makes brokers with
password files, ACLs and TLS (a CA and certificates generated for the test with the
``openssl`` CLI), which a test may stop and start again on the same port.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

BROKER_START_S = 10.0


@pytest.fixture(autouse=True)
def _private_cache_dir(monkeypatch: pytest.MonkeyPatch, tmp_path_factory: pytest.TempPathFactory
                       ) -> None:
    """Commands that keep a cache (``persense campaign``) write it under the test's tmp dir,
    never the user's ``~/.cache``."""
    monkeypatch.setenv("PERSENSE_CACHE", str(tmp_path_factory.mktemp("persense-cache")))


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class TlsFiles:
    """A self-signed CA and a server and a client certificate signed by it (PEM)."""

    ca: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path


def make_tls_files(directory: Path) -> TlsFiles:
    """Generate a CA, a server certificate for 127.0.0.1 and a client certificate."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed")
    d = directory
    d.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], check=True, capture_output=True, timeout=30)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj",
        "/CN=persense test CA", "-keyout", str(d / "ca.key"), "-out", str(d / "ca.crt"))
    for name, subject in (("server", "/CN=127.0.0.1"), ("client", "/CN=persense-gcs")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-subj", subject,
            "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.csr"))
        ext = d / f"{name}.ext"
        ext.write_text("subjectAltName=IP:127.0.0.1\n" if name == "server" else
                       "extendedKeyUsage=clientAuth\n")
        run("x509", "-req", "-in", str(d / f"{name}.csr"), "-CA", str(d / "ca.crt"),
            "-CAkey", str(d / "ca.key"), "-CAcreateserial", "-days", "2",
            "-extfile", str(ext), "-out", str(d / f"{name}.crt"))
    return TlsFiles(d / "ca.crt", d / "server.crt", d / "server.key", d / "client.crt",
                    d / "client.key")


def write_password_file(path: Path, users: dict[str, str]) -> Path:
    """A mosquitto password file (``mosquitto_passwd``'s PBKDF2-SHA512 hashes)."""
    exe = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
    if not Path(exe).exists():
        pytest.skip("mosquitto_passwd is not installed")
    path.write_text("")
    for user, password in users.items():
        subprocess.run([exe, "-b", str(path), user, password], check=True,
                       capture_output=True, timeout=30)
    return path


class Broker:
    """A mosquitto process with its own configuration file, stoppable and restartable.

    Args:
        directory: where the configuration lives.
        passwords: username -> password; when given, anonymous clients are refused.
        acl: the text of an ACL file (mosquitto's ``user`` / ``topic`` lines), or None.
        tls: certificates; the listener then speaks TLS only.
    """

    def __init__(self, directory: Path, *, passwords: dict[str, str] | None = None,
                 acl: str | None = None, tls: TlsFiles | None = None) -> None:
        self.exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        if not Path(self.exe).exists():
            pytest.skip("mosquitto is not installed (make mosquitto installs it)")
        self.host = "127.0.0.1"
        self.port = _free_tcp_port()
        lines = [f"listener {self.port} {self.host}", "persistence false"]
        if os.geteuid() == 0:
            # Started as root, mosquitto drops to user "mosquitto", who cannot read the
            # test's private temporary directory.
            lines.append("user root")
        if passwords is not None:
            lines += ["allow_anonymous false",
                      f"password_file {write_password_file(directory / 'passwd', passwords)}"]
        else:
            lines.append("allow_anonymous true")
        if acl is not None:
            (directory / "acl").write_text(acl)
            lines.append(f"acl_file {directory / 'acl'}")
        if tls is not None:
            lines += [f"cafile {tls.ca}", f"certfile {tls.server_cert}",
                      f"keyfile {tls.server_key}", "tls_version tlsv1.2"]
        self.conf = directory / "mosquitto.conf"
        self.conf.write_text("\n".join(lines) + "\n")
        self.log = directory / "mosquitto.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> Broker:
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen([self.exe, "-c", str(self.conf), "-v"],
                                         stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + BROKER_START_S
        while True:
            with socket.socket() as s:
                if s.connect_ex((self.host, self.port)) == 0:
                    return self
            assert self.proc.poll() is None, f"mosquitto exited; see {self.log}"
            assert time.monotonic() < deadline, "mosquitto did not start"
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc = None


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Callable[..., Broker]]:
    """Make and start brokers (see :class:`Broker`); all are stopped after the test."""
    made: list[Broker] = []

    def make(**kwargs: object) -> Broker:
        directory = tmp_path / f"broker{len(made)}"
        directory.mkdir()
        b = Broker(directory, **kwargs)  # type: ignore[arg-type]
        made.append(b)
        return b.start()

    yield make
    for b in made:
        b.stop()


# paho leaves the TLS socket of a connection the broker refused to the garbage collector.
PAHO_REFUSED_TLS = pytest.mark.filterwarnings(
    "ignore:Exception ignored in. <ssl.SSLSocket:pytest.PytestUnraisableExceptionWarning")


def secured_broker(broker: Callable[..., Broker], tmp_path: Path, *,
                   passwords: dict[str, str], acl: str, user: str,
                   ) -> tuple[Broker, TlsFiles, Path]:
    """A broker with TLS, ``passwords`` and ``acl``; the TLS files, and a password file
    holding ``user``'s password."""
    tls = make_tls_files(tmp_path / "tls")
    b = broker(passwords=passwords, acl=acl, tls=tls)
    secret = tmp_path / f"{user}.pass"
    secret.write_text(passwords[user] + "\n")
    return b, tls, secret


@pytest.fixture
def mosquitto(broker: Callable[..., Broker]) -> tuple[str, int]:
    """A real anonymous mosquitto broker on a free loopback port."""
    b = broker()
    return b.host, b.port


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB tmpfs mounted for the test (a disk the test can fill), unmounted after it.
    Skipped when not root or when the mount fails (no CAP_SYS_ADMIN, e.g. in a container)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    where = tmp_path / "tmpfs"
    where.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(where)],
                           capture_output=True, text=True, timeout=30)
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mount.stderr.strip()}")
    try:
        yield where
    finally:
        if subprocess.run(["umount", str(where)], capture_output=True, timeout=30).returncode:
            subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def fill_disk(directory: Path, *, leave: int) -> Path:
    """A file that fills ``directory``'s file system up to ``leave`` bytes (whole pages)."""
    filler = directory / "filler"
    block = b"\0" * 4096
    with filler.open("wb", buffering=0) as f:
        while True:
            try:
                f.write(block)
            except OSError:
                break
    os.truncate(filler, max(0, filler.stat().st_size - leave))
    return filler
