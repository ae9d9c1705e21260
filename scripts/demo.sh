#!/usr/bin/env bash
# The longest path of the pipeline that works end to end, offline: `scripts/demo.sh [OUT]`.
#
# Builds the tools, imports the ICT-FaceKit model when ../shared/ict-facekit is beside the
# checkout (else uses the vendored assets/ict-lite.npz), poses a few faces with pictures,
# subdivides one, draws 24 synthetic scans, learns a 12-component identity basis from them,
# fits a Gaussian-mixture prior to the learned coefficients, samples 2 scenes and, when
# Blender is installed (scripts/setup-render.sh), renders them as 128-pixel previews with
# labels. Everything lands in OUT (default: demo/).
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

"$bin/facefit" synth --model "$model" --count 24 --seed 1 --out "$out/scans" --overwrite
"$bin/facefit" train --model "$model" --scans "$out/scans" --components 12 --out "$out/run" --max-iters 5 --overwrite
"$bin/facefit" gmm --coeffs "$out/run/params.json" --components 1 --out "$out/prior.json" --picture "$out/prior.png"
hdri="$root/../shared/hdri"
if [ -f "$hdri/studio.hdr" ]; then
    "$bin/facegen" sample --model "$out/run/model.npz" --prior "$out/prior.json" --hdri-dir "$hdri" \
        --count 2 --seed 1 --out "$out/scenes"
    "$bin/facegen" lighting --hdri "$hdri/studio.hdr" --out "$out/lighting.json" --picture "$out/lighting.png"
    if [ -x "$root/.venv/bin/python" ]; then
        "$bin/facegen" render --scenes "$out/scenes" --out "$out/renders" --resolution 128 --samples 16 --subdivision-levels 2
    else
        echo "demo: skipping the render (run scripts/setup-render.sh to install Blender)"
    fi
fi
echo "demo: outputs in $out (pictures: *.png, run/report/, renders/*/image.png)"
