"""``persense keys``: the keys and broker files of configs/gcs-secure.yaml (docs/security.md).

Writes into ``--out DIR`` (default ``keys``, where configs/gcs-secure.yaml looks for them,
relative to the directory the daemon is started from):

==========================  =================================================================
``signing.key``             the MAVLink 2 signing passphrase (gcs.signing.key_file, and
                            ``persense sim --signing-key`` / MAVProxy ``signing setup``)
``persense-gcs.pass``,      the broker accounts' passwords, one per file (gcs.mqtt.password_file,
``vision.pass``,            ``persense sim --mqtt-password-file``)
``operator.pass``
``console.token``           the operator's console token (gcs.http.token_file)
``passwd``                  mosquitto's password file (PBKDF2-SHA512, ``mosquitto_passwd``'s
                            ``$7$`` format)
``acl``                     who writes what: :data:`ACL`
``mosquitto.conf``          a TLS-only listener, no anonymous clients, the ACL, and
                            ``use_username_as_clientid true``
``ca.crt`` ``ca.key``       a self-signed CA (``openssl``), the broker's certificate for
``server.crt`` ``server.key`` ``--host``, and a client certificate for the daemon
``client.crt`` ``client.key``
==========================  =================================================================

Every secret is created readable by its owner only; an existing file is never overwritten.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import ipaddress
import os
import pwd
import re
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from planner.errors import ConfigError

__all__ = ["ACL", "USERS", "add_parser", "mosquitto_conf", "password_line", "run"]

USERS = ("persense-gcs", "vision", "operator")
"""The broker accounts: the daemon, the vision pipeline (and ``persense sim --mqtt``), an
operator's client."""

ACL = """\
# mosquitto ACL of persense (docs/security.md): each account writes only its own topics.
user persense-gcs
topic read persense/detections/#
topic read persense/cmd
topic write persense/status

user vision
topic write persense/detections/#

user operator
topic write persense/cmd
topic read persense/status
"""

# mosquitto_passwd's $7$ hashes: PBKDF2-SHA512, 101 iterations, a 12-byte salt.
_PBKDF2_ITERATIONS = 101
_SALT_BYTES = 12
_FILES = ("signing.key", *(f"{u}.pass" for u in USERS), "console.token", "passwd", "acl",
          "mosquitto.conf", "ca.crt", "ca.key", "server.crt", "server.key", "client.crt",
          "client.key")


def password_line(user: str, password: str, *, salt: bytes | None = None) -> str:
    """One line of a mosquitto password file, as ``mosquitto_passwd -b`` writes it:
    ``user:$7$101$<salt, base64>$<PBKDF2-SHA512 of the password, base64>``."""
    salt = secrets.token_bytes(_SALT_BYTES) if salt is None else salt
    digest = hashlib.pbkdf2_hmac("sha512", password.encode("utf-8"), salt, _PBKDF2_ITERATIONS)
    return (f"{user}:$7${_PBKDF2_ITERATIONS}${base64.b64encode(salt).decode()}"
            f"${base64.b64encode(digest).decode()}")


def mosquitto_conf(directory: Path, *, host: str, port: int, user: str | None = None) -> str:
    """The broker configuration for the files in ``directory`` (absolute paths)."""
    d = directory.resolve()
    lines = [
        "# mosquitto configuration of persense, written by `persense keys` (docs/security.md)",
        f"listener {port} {host}",
        "allow_anonymous false",
        f"password_file {d / 'passwd'}",
        f"acl_file {d / 'acl'}",
        # Without it, any account may connect with the daemon's client id, and the broker
        # then disconnects the daemon (MQTT 3.1.1 section 3.1.4: a second connection with a
        # client id takes it over). With it, each client's id is its username.
        "use_username_as_clientid true",
        f"cafile {d / 'ca.crt'}",
        f"certfile {d / 'server.crt'}",
        f"keyfile {d / 'server.key'}",
        "tls_version tlsv1.2",
    ]
    if user is not None:
        lines.append(f"user {user}")
    return "\n".join(lines) + "\n"


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "keys", help="create the signing key, broker passwords, ACL and TLS files of "
                     "configs/gcs-secure.yaml",
        description="Creates in --out: the MAVLink signing key, a password for each broker "
                    f"account ({', '.join(USERS)}), mosquitto's password file, ACL and "
                    "configuration (TLS only, no anonymous clients, use_username_as_clientid)"
                    ", and a self-signed CA with the broker's and the daemon's certificates "
                    "(needs the openssl command). Start the broker with "
                    "`mosquitto -c DIR/mosquitto.conf` and the daemon with "
                    "`persense gcs --config configs/gcs-secure.yaml` from the directory "
                    "holding DIR (default keys).")
    p.add_argument("--out", default="keys", metavar="DIR",
                   help="where the files go (default keys, as configs/gcs-secure.yaml "
                        "expects); created, and no file in it is overwritten")
    p.add_argument("--host", default="127.0.0.1",
                   help="the broker's address: its listener and certificate (default "
                        "127.0.0.1)")
    p.add_argument("--port", type=int, default=8883, help="the broker's TLS port (default 8883)")
    p.add_argument("--broker-user", metavar="NAME",
                   help="the user mosquitto runs as, written to mosquitto.conf (started as "
                        "root it drops to 'mosquitto', who must be able to read the files)")
    p.set_defaults(run=run)


def _write_secret(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


def _certificates(d: Path, host: str) -> None:
    """A CA, the broker's certificate for ``host`` and the daemon's client certificate."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise ConfigError("openssl", "the openssl command is needed for the TLS files")

    def run(*args: str) -> None:
        try:
            subprocess.run([openssl, *args], check=True, capture_output=True, timeout=60)
        except subprocess.CalledProcessError as exc:
            raise ConfigError("openssl", exc.stderr.decode(errors="replace").strip()[:200]
                              ) from None

    try:
        ipaddress.ip_address(host)
        san = f"subjectAltName=IP:{host}\n"
    except ValueError:
        san = f"subjectAltName=DNS:{host}\n"
    old = os.umask(0o077)  # the keys: readable by their owner only
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t = Path(tmp)
            run("req", "-x509", "-newkey", "rsa:3072", "-nodes", "-days", "825", "-subj",
                "/CN=persense CA", "-keyout", str(d / "ca.key"), "-out", str(d / "ca.crt"))
            for name, subject, ext in (("server", f"/CN={host}", san),
                                       ("client", "/CN=persense-gcs",
                                        "extendedKeyUsage=clientAuth\n")):
                (t / f"{name}.ext").write_text(ext)
                run("req", "-newkey", "rsa:3072", "-nodes", "-subj", subject,
                    "-keyout", str(d / f"{name}.key"), "-out", str(t / f"{name}.csr"))
                run("x509", "-req", "-in", str(t / f"{name}.csr"), "-CA", str(d / "ca.crt"),
                    "-CAkey", str(d / "ca.key"), "-CAcreateserial", "-CAserial",
                    str(t / "ca.srl"), "-days", "825", "-extfile", str(t / f"{name}.ext"),
                    "-out", str(d / f"{name}.crt"))
    finally:
        os.umask(old)
    for name in ("ca.crt", "server.crt", "client.crt"):
        (d / name).chmod(0o644)


_HOSTNAME = re.compile(r"(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


def _check_host(host: str) -> None:
    """An IP address or a DNS host name (RFC 1123): the value goes into mosquitto.conf and
    the certificate, so nothing else (a newline would add configuration lines) is let in."""
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME.fullmatch(host):
            raise ConfigError("--host", f"{host[:60]!r} is neither an IP address nor a host "
                                        "name") from None


def _check_user(user: str | None) -> None:
    if user is None:
        return
    try:
        pwd.getpwnam(user)
    except KeyError:
        raise ConfigError("--broker-user", f"{user[:60]!r} is not a user of this "
                                           "system") from None


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.port <= 65535:
        raise ConfigError("--port", f"{args.port} is not in 1..65535")
    _check_host(args.host)
    _check_user(args.broker_user)
    d = Path(args.out)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("--out", f"cannot create {d}: {exc.strerror or exc}") from None
    taken = [name for name in _FILES if (d / name).exists()]
    if taken:
        raise ConfigError("--out", f"{d} already holds {', '.join(taken)}; nothing was "
                                   "overwritten (remove them or choose another directory)")
    # Every file is made in a private directory beside --out and moved in at the end, so
    # a failure (openssl missing or refusing) leaves nothing behind.
    with tempfile.TemporaryDirectory(prefix=".persense-keys-", dir=d) as tmp:
        staged = Path(tmp)
        _write_secret(staged / "signing.key", secrets.token_urlsafe(32) + "\n")
        lines = []
        for user in USERS:
            password = secrets.token_urlsafe(24)
            _write_secret(staged / f"{user}.pass", password + "\n")
            lines.append(password_line(user, password))
        _write_secret(staged / "console.token", secrets.token_urlsafe(24) + "\n")
        _write_secret(staged / "passwd", "\n".join(lines) + "\n")
        (staged / "acl").write_text(ACL, encoding="utf-8")
        (staged / "mosquitto.conf").write_text(
            mosquitto_conf(d, host=args.host, port=args.port, user=args.broker_user),
            encoding="utf-8")
        _certificates(staged, args.host)
        if args.broker_user is not None and os.geteuid() == 0 and args.broker_user != "root":
            for name in ("passwd", "acl", "server.key"):
                shutil.chown(staged / name, user=args.broker_user)
        for name in _FILES:
            os.replace(staged / name, d / name)
    print(f"persense keys: wrote {len(_FILES)} files to {d}; start the broker with "
          f"`mosquitto -c {d / 'mosquitto.conf'}` and the daemon with "
          "`persense gcs --config configs/gcs-secure.yaml` from the directory holding "
          f"{d.name}/ (docs/security.md)")
    return 0
