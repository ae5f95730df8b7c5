"""A third party on the link: sends prepared MAVLink frames over UDP, holding no key.

Run as its own process by the signing tests::

    python tests/gcs/forger.py FRAMES.json

``FRAMES.json`` is ``{"frames": [[host, port, hex], ...], "repeat": N, "interval_s": S}``;
every frame is sent ``repeat`` times, ``interval_s`` apart. It prints
``{"sent": {"host:port": count}}`` when done.
"""

from __future__ import annotations

import json
import socket
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    spec = json.loads(Path(argv[1]).read_text(encoding="utf-8"))
    sent: dict[str, int] = {}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for _ in range(int(spec["repeat"])):
            for host, port, frame in spec["frames"]:
                sock.sendto(bytes.fromhex(frame), (host, int(port)))
                key = f"{host}:{port}"
                sent[key] = sent.get(key, 0) + 1
            time.sleep(float(spec["interval_s"]))
    print(json.dumps({"sent": sent}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
