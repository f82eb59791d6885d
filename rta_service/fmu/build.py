"""Build the project's source FMUs (C, FMI 2.0) into ``.fmu`` archives.

The C sources live at ``<repo>/fmu/<model>/`` (one folder per model: ``*.c``,
``*.h`` and ``modelDescription.xml``). The package reaches them through
``rta_service/fmu/_sources`` (a symlink to ``../../fmu`` in the repository, a
real folder in an installed wheel when the package data below is declared):

    [tool.setuptools.package-data]
    rta_service = ["py.typed", "fmu/_sources/*/*.c", "fmu/_sources/*/*.h",
                   "fmu/_sources/*/modelDescription.xml"]

The environment variable ``RTA_SERVICE_FMU_SOURCES`` overrides the location.

Headers come from fmpy (``fmpy/c-code``), the compiler is ``$CC`` or ``cc``.
Builds are cached: an archive is rebuilt only when the fingerprint of its
inputs (sources, headers, compiler, flags, FMI version) changes.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import platform as _platform
import shutil
import subprocess
import sys
import tempfile
import zipfile

from .errors import FMUBuildError

__all__ = ["build_fmu", "source_dir", "default_cache_dir", "available_models"]

_CFLAGS = ["-std=c99", "-O2", "-fPIC", "-shared", "-Wall"]
_FINGERPRINT_NAME = "sources/rta_service_fingerprint.txt"


def _candidate_source_roots() -> list[pathlib.Path]:
    roots = []
    env = os.environ.get("RTA_SERVICE_FMU_SOURCES")
    if env:
        roots.append(pathlib.Path(env))
    here = pathlib.Path(__file__).resolve().parent
    roots.append(here / "_sources")
    roots.append(here.parent.parent / "fmu")  # <repo>/fmu when run from a checkout
    return roots


def source_dir(model: str = "cwh") -> pathlib.Path:
    """The folder holding the C sources and modelDescription.xml of ``model``."""
    tried = []
    for root in _candidate_source_roots():
        d = root / model
        tried.append(str(d))
        if (d / "modelDescription.xml").is_file():
            return d
    raise FMUBuildError(f"sources of FMU model {model!r} not found; looked in: {', '.join(tried)}")


def available_models() -> list[str]:
    """Names of the source FMUs that can be built."""
    for root in _candidate_source_roots():
        if root.is_dir():
            found = sorted(p.name for p in root.iterdir() if (p / "modelDescription.xml").is_file())
            if found:
                return found
    return []


def default_cache_dir() -> pathlib.Path:
    """``$RTA_SERVICE_CACHE/fmu``, else ``$XDG_CACHE_HOME/rta-service/fmu``, else ``~/.cache/rta-service/fmu``."""
    base = os.environ.get("RTA_SERVICE_CACHE")
    if base:
        return pathlib.Path(base) / "fmu"
    xdg = os.environ.get("XDG_CACHE_HOME")
    root = pathlib.Path(xdg) if xdg else pathlib.Path.home() / ".cache"
    return root / "rta-service" / "fmu"


def _header_dir() -> pathlib.Path:
    import fmpy

    d = pathlib.Path(fmpy.__file__).resolve().parent / "c-code"
    if not (d / "fmi2Functions.h").is_file():
        raise FMUBuildError(f"fmpy's FMI headers not found in {d}")
    return d


def _platform_folder(fmi_version: str) -> tuple[str, str]:
    """(binaries sub-folder, shared-library suffix) for this machine."""
    machine = _platform.machine().lower()
    is64 = sys.maxsize > 2**32
    if sys.platform.startswith("linux"):
        suffix = ".so"
        if fmi_version.startswith("2"):
            if machine in ("x86_64", "amd64"):
                return "linux64", suffix
            return f"{machine}-linux", suffix  # not standard in FMI 2; fmpy uses it
        arch = {"amd64": "x86_64", "arm64": "aarch64"}.get(machine, machine)
        return f"{arch}-linux", suffix
    if sys.platform == "darwin":
        if fmi_version.startswith("2"):
            return "darwin64", ".dylib"
        return ("aarch64-darwin" if machine == "arm64" else "x86_64-darwin"), ".dylib"
    if sys.platform.startswith("win"):
        if fmi_version.startswith("2"):
            return ("win64" if is64 else "win32"), ".dll"
        return "x86_64-windows", ".dll"
    raise FMUBuildError(f"unsupported platform {sys.platform}")


def _compiler() -> list[str]:
    cc = os.environ.get("CC")
    if cc:
        return cc.split()
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return [name]
    raise FMUBuildError("no C compiler found (set $CC, or install gcc)")


def _model_identifier(md_text: str) -> str:
    import re

    m = re.search(r'modelIdentifier\s*=\s*"([^"]+)"', md_text)
    if not m:
        raise FMUBuildError("modelDescription.xml has no modelIdentifier")
    return m.group(1)


def _fingerprint(src: pathlib.Path, files: list[pathlib.Path], headers: pathlib.Path, cc: list[str], fmi_version: str) -> str:
    h = hashlib.sha256()
    h.update(f"fmi={fmi_version}\ncc={' '.join(cc)}\nflags={' '.join(_CFLAGS)}\n".encode())
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    prefix = "fmi2" if fmi_version.startswith("2") else "fmi3"
    for hdr in sorted(headers.glob(f"{prefix}*.h")):
        h.update(hdr.name.encode() + b"\0" + hdr.read_bytes() + b"\0")
    return h.hexdigest()


def _cached_fingerprint(path: pathlib.Path) -> str | None:
    try:
        with zipfile.ZipFile(path) as z:
            return z.read(_FINGERPRINT_NAME).decode().strip()
    except Exception:  # missing, corrupt, or an older archive
        return None


def build_fmu(out_dir: str | os.PathLike | None = None, *, fmi_version: str = "2.0", model: str = "cwh", force: bool = False) -> pathlib.Path:
    """Compile the source FMU ``model`` and return the path of the ``.fmu``.

    Args:
        out_dir: where the archive goes (default: :func:`default_cache_dir`).
        fmi_version: ``"2.0"`` (the models are written against FMI 2.0).
        model: the folder name under ``fmu/`` (``"cwh"``, ``"msd"``).
        force: rebuild even when the cached archive is up to date.

    Returns:
        ``<out_dir>/<model>.fmu``; rebuilt only when its inputs changed.

    Raises:
        FMUBuildError: sources or compiler missing, or compilation failed.
    """
    if fmi_version not in ("2.0", "2"):
        raise FMUBuildError(f"fmi_version {fmi_version!r} not available: the bundled models are FMI 2.0")
    fmi_version = "2.0"
    src = source_dir(model)
    out = pathlib.Path(out_dir) if out_dir is not None else default_cache_dir()
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{model}.fmu"

    md_path = src / "modelDescription.xml"
    c_files = sorted(src.glob("*.c"))
    h_files = sorted(src.glob("*.h"))
    if not c_files:
        raise FMUBuildError(f"no C sources in {src}")
    headers = _header_dir()
    cc = _compiler()
    fp = _fingerprint(src, [md_path, *c_files, *h_files], headers, cc, fmi_version)
    if not force and target.is_file() and _cached_fingerprint(target) == fp:
        return target

    md_text = md_path.read_text(encoding="utf-8")
    ident = _model_identifier(md_text)
    plat, suffix = _platform_folder(fmi_version)
    with tempfile.TemporaryDirectory(prefix="rta-fmu-build-") as tmp:
        lib = pathlib.Path(tmp) / f"{ident}{suffix}"
        cmd = [*cc, *_CFLAGS, f"-I{headers}", f"-I{src}", *map(str, c_files), "-o", str(lib), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise FMUBuildError(f"compiling {model} failed ({' '.join(cmd)}):\n{proc.stderr}")
        # write atomically: a concurrent reader sees either the old or the new archive
        fd, tmp_zip = tempfile.mkstemp(prefix=f".{model}-", suffix=".fmu.tmp", dir=out)
        os.close(fd)
        try:
            with zipfile.ZipFile(tmp_zip, "w", zipfile.ZIP_DEFLATED) as z:
                z.writestr("modelDescription.xml", md_text)
                for f in [*c_files, *h_files]:
                    z.write(f, f"sources/{f.name}")
                z.write(lib, f"binaries/{plat}/{lib.name}")
                z.writestr(_FINGERPRINT_NAME, fp + "\n")
            os.replace(tmp_zip, target)
        except BaseException:
            pathlib.Path(tmp_zip).unlink(missing_ok=True)
            raise
    return target
