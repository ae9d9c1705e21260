#!/usr/bin/env bash
# bash scripts/setup-python.sh
#
# Creates (or reuses) the project venv at <repo>/.venv and installs the Python
# packages the sampler's oracle tests and schema checks need: numpy,
# scikit-learn (GaussianMixture, the EM reference) and jsonschema.
# Idempotent: an existing venv is kept as it is (scripts/setup-render.sh installs
# bpy into the same venv); nothing is removed.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo/.venv"
python="${PYTHON:-python3}"

if [[ ! -x "$venv/bin/python" ]]; then
    "$python" -m venv "$venv"
fi

# Versions checked against PyPI with `pip index versions <name>`. numpy stays
# below 2.0 because bpy 5.0.1 (scripts/setup-render.sh) requires numpy<2.0,>=1.26;
# scipy 1.17.1 (pulled in by scikit-learn 1.9.1) needs numpy>=1.26.4.
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
    "numpy==1.26.4" \
    "scikit-learn==1.9.1" \
    "jsonschema==4.26.0"

"$venv/bin/python" -c 'import importlib.metadata as m; print(*(f"{p} {m.version(p)}" for p in ("numpy", "scikit-learn", "jsonschema")))'
