#!/usr/bin/env bash
# Creates the project's Blender venv at <repo>/.venv: `scripts/setup-render.sh`.
#
# Installs PyPI's `bpy==5.0.1` (Blender as a Python module, ~374 MB, CPython 3.11 only)
# and numpy. Idempotent: when the venv already imports bpy 5.0.1 and numpy it does nothing.
# Override the interpreter with PYTHON=/path/to/python3.11.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python="${PYTHON:-python3}"
bpy_version="5.0.1"

if [ -x "$venv/bin/python" ] &&
    "$venv/bin/python" -c "import bpy, numpy, sys; sys.exit(bpy.app.version_string.split()[0] != '$bpy_version')" \
        >/dev/null 2>&1; then
    echo "setup-render: $venv already has bpy $bpy_version and numpy"
    exit 0
fi

version="$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
if [ "$version" != "3.11" ]; then
    echo "setup-render: bpy $bpy_version needs CPython 3.11, $python is $version (set PYTHON=)" >&2
    exit 1
fi

if [ ! -x "$venv/bin/python" ]; then
    "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --upgrade --quiet pip
"$venv/bin/python" -m pip install --quiet "bpy==$bpy_version" numpy
"$venv/bin/python" -c "import bpy, numpy; print('setup-render: bpy', bpy.app.version_string, 'numpy', numpy.__version__)"
