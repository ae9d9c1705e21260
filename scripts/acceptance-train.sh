#!/usr/bin/env bash
# Acceptance run of issue 4: bash scripts/acceptance-train.sh [WORKDIR]
# Imports (or reuses) the ICT base model, draws 101 training scans (noise 0.5 mm, small
# expressions, neck ±10°) and 50 held-out neutral identities, trains K = 53 and prints the
# held-out RMS vertex error against the clean-PCA, oracle and mean-face references and the
# neck-angle error.
#
# PRIOR_MODES=k trains from a base model that keeps only ICT's first k identity modes (the
# registration prior of `init = "base"`), so the learned basis cannot simply inherit the
# generating one; the references still use the full model.
#
# CONFIG=path.toml trains with another recipe (default fit/default.toml; the run folder
# gets the recipe's name), e.g. one with products = "f32".
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-/tmp/facefit-acceptance}
F=./target/release/facefit
cargo build --release -p facefit-cli
mkdir -p "$W"
if [ ! -f "$W/base.npz" ]; then
  if [ ! -f target/ict/FaceXModel/vertex_indices.json ]; then
    mkdir -p target/ict && tar -xJf ../shared/ict-facekit/FaceXModel.tar.xz -C target/ict
  fi
  $F import-ict target/ict/FaceXModel --out "$W/base.npz"
fi
[ -f "$W/train/truth.json" ] || $F synth --model "$W/base.npz" --count 101 --seed 1 --noise-mm 0.5 --expression-intensity 0.3 --neck-deg 10 --out "$W/train"
[ -f "$W/heldout/truth.json" ] || $F synth --model "$W/base.npz" --count 50 --seed 2 --neutral --out "$W/heldout"
TRAIN_BASE="$W/base.npz"
RUN="$W/run"
if [ -n "${PRIOR_MODES:-}" ]; then
  TRAIN_BASE="$W/base_prior$PRIOR_MODES.npz"
  RUN="$W/run_prior$PRIOR_MODES"
  [ -f "$TRAIN_BASE" ] || $F import-ict target/ict/FaceXModel --identity-components "$PRIOR_MODES" --out "$TRAIN_BASE"
fi
CONFIG=${CONFIG:-fit/default.toml}
[ "$CONFIG" = fit/default.toml ] || RUN="$RUN-$(basename "$CONFIG" .toml)"
start=$(date +%s)
$F train --model "$TRAIN_BASE" --scans "$W/train" --components 53 --config "$CONFIG" --out "$RUN" --overwrite
echo "train wall time: $(( $(date +%s) - start )) s"
$F evaluate --model "$RUN/model.npz" --base "$W/base.npz" --train-truth "$W/train/truth.json" \
  --heldout "$W/heldout" --params "$RUN/params.json" --out "$RUN/acceptance.json" \
  --picture "$RUN/heldout.png"
