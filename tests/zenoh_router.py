"""``zenohd -c FILE`` for the tests: a Zenoh router opened from a json5 config file, in a Python process.

No ``zenohd`` binary installs here (docs/deploy.md), but a session opened in router mode from the
same file routes, authenticates and enforces ``access_control`` as zenohd does. Usage::

    python tests/zenoh_router.py CONFIG.json5 KEY=JSON5 ...   # e.g. listen/endpoints='["tcp/127.0.0.1:7"]'

Each ``KEY=JSON5`` is set over the file (the tests' free port, a temporary file's path). Prints
``READY <zid>`` once routing and ``STOPPED`` after SIGTERM.
"""

from __future__ import annotations

import signal
import sys
import threading


def main(argv: list[str]) -> int:
    import zenoh

    zenoh.init_log_from_env_or("error")  # RUST_LOG=zenoh=debug shows each access-control decision
    config = zenoh.Config.from_file(argv[0])
    config.insert_json5("mode", '"router"')
    for item in argv[1:]:
        key, _, value = item.partition("=")
        config.insert_json5(key, value)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = zenoh.open(config)
    print(f"READY {session.zid()}", flush=True)
    stop.wait()
    session.close()
    print("STOPPED", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
