#!/usr/bin/env bash
# The longest path of the pipeline that works end to end, offline: `scripts/demo.sh [OUT]`.
#
# Builds the tools, imports the ICT-FaceKit model when ../shared/ict-facekit is beside the
# checkout (else uses the vendored assets/ict-lite.npz), poses a few faces with pictures and
# subdivides one. Everything lands in OUT (default: demo/).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="$(mkdir -p "${1:-demo}" && cd "${1:-demo}" && pwd)"
cd "$root"
cargo build --release --quiet -p facefit-cli
bin="$root/target/release"

archive="$root/../shared/ict-facekit/FaceXModel.tar.xz"
model="$root/assets/ict-lite.npz"
if [ -f "$archive" ]; then
    if [ ! -f target/ict/FaceXModel/vertex_indices.json ]; then
        mkdir -p target/ict && tar -xJf "$archive" -C target/ict
    fi
    "$bin/facefit" import-ict target/ict/FaceXModel --out "$out/base.npz"
    model="$out/base.npz"
fi
"$bin/facefit" info "$model" | head -8

cat > "$out/neutral.json" <<'JSON'
{}
JSON
cat > "$out/smile.json" <<'JSON'
{"identity": [1.2, -0.8, 0.5, 0.9],
 "expression": {"mouthSmile_L": 0.9, "mouthSmile_R": 0.9, "cheekSquint_L": 0.4, "cheekSquint_R": 0.4},
 "pose": {"neck": [0.1, 0.35, 0.0], "eye_l": [0.0, 0.3, 0.0], "eye_r": [0.0, 0.3, 0.0]}}
JSON
cat > "$out/surprise.json" <<'JSON'
{"identity": [-1.5, 1.0, -0.7, 0.0, 1.2],
 "expression": {"browInnerUp_L": 0.9, "browInnerUp_R": 0.9, "eyeWide_L": 0.7, "eyeWide_R": 0.7},
 "pose": {"jaw": [0.3, 0.0, 0.0], "neck": [-0.15, -0.3, 0.1]}}
JSON
for name in neutral smile surprise; do
    "$bin/facefit" pose --model "$model" --params "$out/$name.json" --out "$out/$name.obj" --picture "$out/$name.png"
done
"$bin/facefit" subdivide --levels 2 "$out/smile.obj" "$out/smile_level2.ply"
echo "demo: outputs in $out (pictures: neutral.png smile.png surprise.png)"
