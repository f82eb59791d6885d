"""Build the project's source FMUs (C, FMI 2.0 and 3.0) into ``.fmu`` archives.

The C sources live at ``<repo>/fmu/<model>/`` (one folder per model: ``*.c``,
``*.h`` and a model description per FMI version). The package reaches them
through ``rta_service/fmu/_sources`` (a symlink to ``../../fmu`` in the
repository, a real folder in an installed wheel when the package data below
is declared):

    [tool.setuptools.package-data]
    rta_service = ["py.typed", "fmu/_sources/*/*.c", "fmu/_sources/*/*.h",
                   "fmu/_sources/*/modelDescription.xml",
                   "fmu/_sources/*/modelDescription3.xml",
                   "fmu/_sources/*/buildDescription.xml",
                   "fmu/_sources/*/*.cc"]

Per FMI version (see ``_FLAVOURS``):

- **2.0**: ``modelDescription.xml``; the C files its ``<SourceFiles>`` lists
  (all ``*.c`` if it lists none); archive ``<model>.fmu``.
- **3.0**: ``modelDescription3.xml`` (stored as ``modelDescription.xml``);
  the C files ``buildDescription.xml`` lists (stored as
  ``sources/buildDescription.xml``; all ``*.c`` without one); archive
  ``<model>-fmi3.fmu``.

Every ``*.h`` of the folder goes into ``sources/`` of both.

The environment variable ``RTA_SERVICE_FMU_SOURCES`` overrides the location.

Headers come from fmpy (``fmpy/c-code``), the compiler is ``$CC`` or ``cc``.
Builds are cached: an archive is rebuilt only when the fingerprint of its
inputs (sources, headers, compiler, flags, FMI version) changes.

:func:`build_ffi_library` compiles the C++ XLA FFI handler of the FMU
rollout engine (``fmu/_xla/rta_fmu_ffi.cc``, against ``jax.ffi.include_dir()``,
compiler ``$CXX`` or ``c++``) into ``<cache>/xla/rta_fmu_ffi-<fingerprint>.so``.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import platform as _platform
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass

from .errors import FMUBuildError, FMUVersionUnavailableError

__all__ = ["build_fmu", "build_ffi_library", "source_dir", "default_cache_dir", "available_models"]

_CFLAGS = ["-std=c99", "-O2", "-fPIC", "-shared", "-Wall"]
_FINGERPRINT_NAME = "sources/rta_service_fingerprint.txt"


@dataclass(frozen=True)
class _Flavour:
    """What differs between the FMI 2.0 and FMI 3.0 builds of a model."""

    version: str  # "2.0" / "3.0"
    md_name: str  # the model description's file name in the source folder
    archive_suffix: str  # "<model><suffix>.fmu"
    header_prefix: str  # fmpy's headers: fmi2*.h / fmi3*.h
    build_description: str | None  # the FMI 3 buildDescription.xml listing the sources

    def sources_listed(self, src: pathlib.Path, md_text: str) -> list[str]:
        """C file names the model (or build) description lists; [] when it lists none."""
        try:
            if self.build_description is None:  # FMI 2: <CoSimulation|ModelExchange><SourceFiles><File name=.../>
                root = ET.fromstring(md_text)
                names = [f.get("name", "") for f in root.findall("./*/SourceFiles/File")]
                return [n for n in dict.fromkeys(names) if n.endswith(".c")]
            bd = src / self.build_description
            if not bd.is_file():
                return []
            root = ET.parse(bd).getroot()
            return [f.get("name") for f in root.iter("SourceFile") if f.get("name", "").endswith(".c")]
        except ET.ParseError as exc:
            raise FMUBuildError(f"cannot read the source list of {src.name} (FMI {self.version}): {exc}") from exc


_FLAVOURS = {
    "2.0": _Flavour("2.0", "modelDescription.xml", "", "fmi2", None),
    "3.0": _Flavour("3.0", "modelDescription3.xml", "-fmi3", "fmi3", "buildDescription.xml"),
}


def _flavour(fmi_version: str) -> _Flavour:
    v = str(fmi_version).strip()
    v = {"2": "2.0", "3": "3.0"}.get(v, v)
    try:
        return _FLAVOURS[v]
    except KeyError:
        raise FMUBuildError(f"fmi_version {fmi_version!r} not available: choose one of {', '.join(_FLAVOURS)}") from None


def _candidate_source_roots() -> list[pathlib.Path]:
    roots = []
    env = os.environ.get("RTA_SERVICE_FMU_SOURCES")
    if env:
        roots.append(pathlib.Path(env))
    here = pathlib.Path(__file__).resolve().parent
    roots.append(here / "_sources")
    roots.append(here.parent.parent / "fmu")  # <repo>/fmu when run from a checkout
    return roots


LAYOUT = ("a model folder holds the C sources (*.c, *.h) and modelDescription.xml (FMI 2.0: its "
          "<SourceFiles> lists the C files to compile, all *.c without one) and/or modelDescription3.xml (FMI 3.0, "
          "with an optional buildDescription.xml listing the C files)")


def _is_path(model: str) -> bool:
    return os.sep in model or "/" in model or model.startswith(".")


def source_dir(model: str = "cwh", fmi_version: str = "2.0") -> pathlib.Path:
    """The folder holding the C sources and the FMI ``fmi_version`` model description of ``model``.

    ``model`` is a folder name under ``fmu/`` (``"cwh"``), or a path to a model
    folder anywhere (anything with a ``/``, or starting with ``.``) laid out as
    :data:`LAYOUT` says.
    """
    fl = _flavour(fmi_version)
    if _is_path(model):
        d = pathlib.Path(model).expanduser()
        if not d.is_dir():
            raise FMUBuildError(f"FMU model folder {d} not found ({'a file, not a folder' if d.exists() else 'no such folder'}); "
                                f"{LAYOUT}")
        if (d / fl.md_name).is_file():
            return d
        have = [f.version for f in _FLAVOURS.values() if (d / f.md_name).is_file()]
        if have:
            raise FMUVersionUnavailableError(d.name, fl.version, fl.md_name, d, have)
        present = sorted(p.name for p in d.iterdir())[:12]
        raise FMUBuildError(f"{d} is not an FMU model folder: no {fl.md_name} (it holds: "
                            f"{', '.join(present) or 'nothing'}); {LAYOUT}")
    tried = []
    other = None
    for root in _candidate_source_roots():
        d = root / model
        tried.append(str(d))
        if (d / fl.md_name).is_file():
            return d
        if other is None and any((d / f.md_name).is_file() for f in _FLAVOURS.values()):
            other = d
    if other is not None:
        have = [f.version for f in _FLAVOURS.values() if (other / f.md_name).is_file()]
        raise FMUVersionUnavailableError(model, fl.version, fl.md_name, other, have)
    raise FMUBuildError(f"sources of FMU model {model!r} not found; looked in: {', '.join(tried)} "
                        f"(or give the path of a model folder: {LAYOUT})")


def available_models(fmi_version: str = "2.0") -> list[str]:
    """Names of the source FMUs that can be built for ``fmi_version``."""
    md_name = _flavour(fmi_version).md_name
    for root in _candidate_source_roots():
        if root.is_dir():
            found = sorted(p.name for p in root.iterdir() if (p / md_name).is_file())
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


def _header_dir(prefix: str = "fmi2") -> pathlib.Path:
    import fmpy

    d = pathlib.Path(fmpy.__file__).resolve().parent / "c-code"
    if not (d / f"{prefix}Functions.h").is_file():
        raise FMUBuildError(f"fmpy's {prefix.upper()} headers ({prefix}Functions.h) not found in {d}; reinstall fmpy")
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


def _find_compiler(env: str, names: tuple[str, ...], what: str, package: str) -> list[str]:
    """``$env`` (split into words), else the first of ``names`` on the PATH."""
    given = os.environ.get(env)
    if given:
        return given.split()
    for name in names:
        if shutil.which(name):
            return [name]
    raise FMUBuildError(f"no {what} compiler found (set ${env}, or install {package})")


def _compiler() -> list[str]:
    return _find_compiler("CC", ("cc", "gcc", "clang"), "C", "gcc")


def _cxx_compiler() -> list[str]:
    return _find_compiler("CXX", ("c++", "g++", "clang++"), "C++", "g++")


def _model_identifier(md_text: str) -> str:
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


def _c_sources(src: pathlib.Path, fl: _Flavour, md_text: str) -> list[pathlib.Path]:
    listed = fl.sources_listed(src, md_text)
    if not listed:
        files = sorted(src.glob("*.c"))
        if not files:
            raise FMUBuildError(f"no C sources in {src}")
        return files
    missing = [n for n in listed if not (src / n).is_file()]
    if missing:
        where = fl.build_description or fl.md_name
        raise FMUBuildError(f"{src / where} lists source file(s) {', '.join(missing)} that are not in {src}")
    return [src / n for n in listed]


def build_fmu(out_dir: str | os.PathLike | None = None, *, fmi_version: str = "2.0", model: str = "cwh", force: bool = False) -> pathlib.Path:
    """Compile the source FMU ``model`` and return the path of the ``.fmu``.

    Args:
        out_dir: where the archive goes (default: :func:`default_cache_dir`).
        fmi_version: ``"2.0"`` (every model) or ``"3.0"`` (models with a
            ``modelDescription3.xml``: ``cwh``).
        model: the folder name under ``fmu/`` (``"cwh"``, ``"msd"``), or the
            path of a model folder elsewhere (see :func:`source_dir`); the
            archive is named after the folder.
        force: rebuild even when the cached archive is up to date.

    Returns:
        ``<out_dir>/<model>.fmu`` (FMI 2.0) or ``<out_dir>/<model>-fmi3.fmu``
        (FMI 3.0); rebuilt only when its inputs changed.

    Raises:
        FMUBuildError: unknown FMI version, sources or compiler missing, or
        compilation failed.
    """
    fl = _flavour(fmi_version)
    src = source_dir(model, fl.version)
    model = src.name  # a model given by its path is named by its folder
    out = pathlib.Path(out_dir) if out_dir is not None else default_cache_dir()
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{model}{fl.archive_suffix}.fmu"

    md_path = src / fl.md_name
    md_text = md_path.read_text(encoding="utf-8")
    c_files = _c_sources(src, fl, md_text)
    h_files = sorted(src.glob("*.h"))
    extra = [src / fl.build_description] if fl.build_description and (src / fl.build_description).is_file() else []
    headers = _header_dir(fl.header_prefix)
    cc = _compiler()
    fp = _fingerprint(src, [md_path, *extra, *c_files, *h_files], headers, cc, fl.version)
    if not force and target.is_file() and _cached_fingerprint(target) == fp:
        return target

    ident = _model_identifier(md_text)
    plat, suffix = _platform_folder(fl.version)
    with tempfile.TemporaryDirectory(prefix="rta-fmu-build-") as tmp:
        lib = pathlib.Path(tmp) / f"{ident}{suffix}"
        cmd = [*cc, *_CFLAGS, f"-I{headers}", f"-I{src}", *map(str, c_files), "-o", str(lib), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise FMUBuildError(f"compiling {model} (FMI {fl.version}) failed ({' '.join(cmd)}):\n{proc.stderr}")
        # write atomically: a concurrent reader sees either the old or the new archive
        fd, tmp_zip = tempfile.mkstemp(prefix=f".{model}-", suffix=".fmu.tmp", dir=out)
        os.close(fd)
        try:
            with zipfile.ZipFile(tmp_zip, "w", zipfile.ZIP_DEFLATED) as z:
                z.writestr("modelDescription.xml", md_text)
                for f in [*c_files, *h_files, *extra]:
                    z.write(f, f"sources/{f.name}")
                z.write(lib, f"binaries/{plat}/{lib.name}")
                z.writestr(_FINGERPRINT_NAME, fp + "\n")
            os.replace(tmp_zip, target)
        except BaseException:
            pathlib.Path(tmp_zip).unlink(missing_ok=True)
            raise
    return target


# ------------------------------------------------- the XLA FFI rollout step ---
FFI_SOURCE = "_xla/rta_fmu_ffi.cc"  # under the FMU source root (``fmu/`` in the repository)
_CXXFLAGS = ["-std=c++17", "-O2", "-fPIC", "-shared", "-Wall", "-DNDEBUG"]


def ffi_source() -> pathlib.Path:
    """The C++ source of the XLA FFI handler that steps an FMU (``fmu/_xla/rta_fmu_ffi.cc``)."""
    tried = []
    for root in _candidate_source_roots():
        f = root / FFI_SOURCE
        tried.append(str(f))
        if f.is_file():
            return f
    raise FMUBuildError(f"the XLA FFI source {FFI_SOURCE} was not found; looked in: {', '.join(tried)}")


def build_ffi_library(out_dir: str | os.PathLike | None = None, *, force: bool = False) -> pathlib.Path:
    """Compile the XLA FFI handler of the FMU rollout engine and return the shared library's path.

    The library is ``<out_dir>/xla/rta_fmu_ffi-<fingerprint>.so`` (default
    ``out_dir``: :func:`default_cache_dir`); the fingerprint covers the
    source, jaxlib's FFI headers (``jax.ffi.include_dir()``) and version, the
    compiler command and the flags, so a library is built once per
    combination and then reused. The compiler is ``$CXX`` or ``c++``.

    Raises:
        FMUBuildError: no source, no C++ compiler, no JAX FFI headers, or
        compilation failed.
    """
    try:
        import jax
        import jax.ffi
        import jaxlib

        include = pathlib.Path(jax.ffi.include_dir())
    except Exception as exc:  # an old or broken JAX
        raise FMUBuildError(f"the JAX FFI headers are not available: {exc}") from exc
    headers = sorted((include / "xla" / "ffi" / "api").glob("*.h"))
    if not headers:
        raise FMUBuildError(f"the JAX FFI headers (xla/ffi/api/ffi.h) are missing in {include}")
    src = ffi_source()
    cxx = _cxx_compiler()
    h = hashlib.sha256()
    h.update(f"jax={jax.__version__} jaxlib={jaxlib.__version__}\ncxx={' '.join(cxx)}\nflags={' '.join(_CXXFLAGS)}\n".encode())
    for f in [src, *headers]:
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    fp = h.hexdigest()[:20]
    out = (pathlib.Path(out_dir) if out_dir is not None else default_cache_dir()) / "xla"
    out.mkdir(parents=True, exist_ok=True)
    suffix = ".dylib" if sys.platform == "darwin" else (".dll" if sys.platform.startswith("win") else ".so")
    target = out / f"rta_fmu_ffi-{fp}{suffix}"
    if target.is_file() and not force:
        return target
    fd, tmp = tempfile.mkstemp(prefix=".rta_fmu_ffi-", suffix=suffix + ".tmp", dir=out)
    os.close(fd)
    try:
        cmd = [*cxx, *_CXXFLAGS, "-isystem", str(include), str(src), "-o", tmp]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as exc:
            raise FMUBuildError(f"cannot run the C++ compiler {cxx[0]!r}: {exc}") from exc
        if proc.returncode != 0:
            raise FMUBuildError(f"compiling the XLA FFI handler failed ({' '.join(cmd)}):\n{proc.stderr}")
        os.replace(tmp, target)  # atomic: a concurrent reader sees no half-written library
    finally:
        pathlib.Path(tmp).unlink(missing_ok=True)
    return target
