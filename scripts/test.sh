#!/usr/bin/env bash
# The project's test command: `scripts/test.sh [cargo test args]`.
#
# Installs what the tests need into <repo>/.venv (Blender's bpy, numpy, scikit-learn,
# jsonschema; idempotent), then runs the whole workspace's tests. The tests read the real
# ICT-FaceKit data from ../shared (unpacked once into target/ict) and call Blender and
# scikit-learn as oracles.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup-render.sh
scripts/setup-python.sh
exec cargo test --workspace "$@"
