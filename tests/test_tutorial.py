"""docs/tutorial.md runs as written: every code block, in order, in a fresh directory.

``<!-- file: NAME -->`` before a block: the block is written to NAME. A ``python`` block otherwise:
run as a script there. A ``bash`` block: each line run by bash there, except ``rta-service serve
... &``, which is started as a real service process (stopped at the end) and waited for. The
documented endpoint ``tcp/127.0.0.1:7447`` is replaced by a free loopback port.
"""

from __future__ import annotations

import os
import pathlib
import re
import shlex
import subprocess
import sys

from service_procs import Proc, free_port, with_path

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"
BLOCK = re.compile(r"(?:<!-- file: (?P<file>[\w./-]+) -->\n)?```(?P<lang>\w+)\n(?P<body>.*?)\n```", re.S)
DOC_ENDPOINT = "127.0.0.1:7447"


def blocks(text: str) -> list[tuple[str | None, str, str]]:
    """``(file or None, language, body)`` of every fenced block, in order."""
    return [(m.group("file"), m.group("lang"), m.group("body")) for m in BLOCK.finditer(text)]


def _run(cmd: list[str], cwd, env) -> None:
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{cmd} exited {done.returncode}\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"


def test_every_block_of_the_tutorial_runs(tmp_path):
    port = free_port()
    text = DOC.read_text().replace(DOC_ENDPOINT, f"127.0.0.1:{port}")
    env = dict(os.environ, JAX_PLATFORMS="cpu", **with_path(tmp_path))
    env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
    services: list[Proc] = []
    try:
        for i, (name, lang, body) in enumerate(blocks(text)):
            if name:
                (tmp_path / name).write_text(body + "\n")
            elif lang == "python":
                script = tmp_path / f"block_{i}.py"
                script.write_text(body + "\n")
                _run([sys.executable, str(script)], tmp_path, env)
            elif lang == "bash":
                for line in filter(None, (ln.strip() for ln in body.splitlines())):
                    words = shlex.split(line)
                    if words[:2] == ["rta-service", "serve"]:
                        assert words[-1] == "&", f"a service in the tutorial runs in the background: {line}"
                        proc = Proc(words[1:-1], tmp_path, env=with_path(tmp_path))
                        services.append(proc)
                        proc.wait_line("READY")
                    else:
                        _run(["bash", "-c", line], tmp_path, env)
            else:
                raise AssertionError(f"block {i}: a {lang!r} block the tutorial test cannot run")
    finally:
        for proc in services:
            proc.stop()


def test_the_tutorial_has_the_blocks_it_promises():
    found = blocks(DOC.read_text())
    files = [f for f, _, _ in found if f]
    assert files == ["cart_safety.py", "unicycle_safety.py", "test_unicycle.py", "docking_fmu.py"]
    assert sum(1 for f, lang, _ in found if not f and lang == "python") == 3
    # section 1, from the cart to a running sidecar and a client, in under 30 lines of code
    first = DOC.read_text().split("## 2.")[0]
    assert sum(len(body.splitlines()) for _, _, body in blocks(first)) < 30
    assert any("rta-service serve --filter cart_safety:make" in body for _, _, body in blocks(first))
