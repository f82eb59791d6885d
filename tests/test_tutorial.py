"""docs/tutorial.md runs as written: every code block, in order, in a fresh directory.

``<!-- file: NAME -->`` before a block: the block is written to NAME. A ``python`` block otherwise:
run as a script there (``runpy.run_path`` as ``__main__``, by one Python process kept for all
the blocks, so JAX is imported once rather than per block). A ``bash`` block: each line run by
bash there, except ``rta-service serve ... &``, which is started as a real service process
(stopped at the end) and waited for. The documented endpoint ``tcp/127.0.0.1:7447`` is replaced
by a free loopback port.
"""

from __future__ import annotations

import os
import pathlib
import re
import shlex
import subprocess
import queue
import sys
import threading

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


# The python blocks' runner: one script path a line in, its output and then a status line out.
# As `python SCRIPT` would: sys.path[0] is the directory (here the working directory, ''), a clean
# namespace named __main__, a failure is its traceback; sys.exit(0) or None is success.
RUNNER = r"""
import runpy, sys, traceback
for line in sys.stdin:
    try:
        runpy.run_path(line.strip(), run_name="__main__")
        ok = True
    except SystemExit as exc:
        ok = exc.code in (None, 0)
    except BaseException:
        traceback.print_exc()
        ok = False
    print("\0" + ("OK" if ok else "FAILED"), flush=True)
"""


class ScriptRunner:
    """One Python process that runs the scripts it is given, in order, each to its end."""

    def __init__(self, cwd, env):
        self.p = subprocess.Popen([sys.executable, "-u", "-c", RUNNER], cwd=cwd, env=env, text=True,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.put(line)
        self.lines.put(None)  # the runner exited

    def run(self, script, timeout=300.0) -> None:
        self.p.stdin.write(f"{script}\n")
        self.p.stdin.flush()
        out: list[str] = []
        while True:
            line = self.lines.get(timeout=timeout)  # queue.Empty: the block ran past the timeout
            assert line is not None, f"{script}: the runner exited {self.p.wait()}\n{''.join(out)[-4000:]}"
            if line.startswith("\0"):
                assert line == "\0OK\n", f"{script} failed\n{''.join(out)[-4000:]}"
                return
            out.append(line)

    def close(self):
        self.p.stdin.close()
        assert self.p.wait(60) == 0


def test_every_block_of_the_tutorial_runs(tmp_path):
    port = free_port()
    text = DOC.read_text().replace(DOC_ENDPOINT, f"127.0.0.1:{port}")
    env = dict(os.environ, JAX_PLATFORMS="cpu", **with_path(tmp_path))
    env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
    services: list[Proc] = []
    runner = ScriptRunner(tmp_path, env)
    try:
        for i, (name, lang, body) in enumerate(blocks(text)):
            if name:
                (tmp_path / name).write_text(body + "\n")
            elif lang == "python":
                script = tmp_path / f"block_{i}.py"
                script.write_text(body + "\n")
                runner.run(script)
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
        runner.close()
    finally:
        runner.p.kill()  # (already exited after close)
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
