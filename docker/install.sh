#!/bin/sh
# The image's install steps (docker/Dockerfile and docker/Dockerfile.bridge run them in their build
# stage; tests/test_docker_files.py runs them too, in a fresh virtual environment):
#
#   install.sh SRC WHEELS VENV CACHE
#
# 1. build the project's wheel from SRC into WHEELS (pip wheel: what a registry would publish);
# 2. a fresh virtual environment VENV with that wheel and its dependencies (pip resolves them);
# 3. the bundled CWH plant FMU (FMI 2.0 and 3.0) compiled once into CACHE (RTA_SERVICE_CACHE), so
#    the final image needs no compiler: the service finds the archives there.
#
# RTA_PIP_INSTALL: extra options for step 2 (the test: --no-deps --no-index, its dependencies are
# already installed). RTA_DEPS_SITE: test only: a site-packages folder whose packages the new
# environment may import (a .pth line, written after the install, so pip never sees them).
set -eu
SRC=$1
WHEELS=$2
VENV=$3
CACHE=$4
PYTHON=${PYTHON:-python3}

"$PYTHON" -m pip wheel --no-deps --wheel-dir "$WHEELS" "$SRC"
"$PYTHON" -m venv "$VENV"
# shellcheck disable=SC2086  # RTA_PIP_INSTALL is a list of options
"$VENV/bin/python" -m pip install --no-cache-dir ${RTA_PIP_INSTALL:-} "$WHEELS"/rta_service-*.whl
if [ -n "${RTA_DEPS_SITE:-}" ]; then
    site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    echo "$RTA_DEPS_SITE" > "$site/zz-rta-deps.pth"
fi
RTA_SERVICE_CACHE=$CACHE "$VENV/bin/rta-service" fmu build
RTA_SERVICE_CACHE=$CACHE "$VENV/bin/rta-service" fmu build --fmi-version 3.0
