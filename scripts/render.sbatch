#!/usr/bin/env bash
# Renders a folder of scene specs as a Slurm job array, one shard per array task:
#   sbatch --array=0-99 scripts/render.sbatch scenes/ renders/
# facegen reads SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT and renders scene k when
# k mod COUNT == ID (scenes in name order). Re-submitting skips finished scenes.
#SBATCH --job-name=facegen-render
#SBATCH --cpus-per-task=16
#SBATCH --mem=16G
#SBATCH --time=24:00:00
#SBATCH --output=facegen-render-%A_%a.out
# For GPUs add: #SBATCH --gres=gpu:1 and set DEVICE=optix (or cuda).
set -euo pipefail

scenes="${1:?usage: sbatch --array=0-N scripts/render.sbatch SCENES_DIR OUT_DIR}"
out="${2:?usage: sbatch --array=0-N scripts/render.sbatch SCENES_DIR OUT_DIR}"
root="${SLURM_SUBMIT_DIR:-$(cd "$(dirname "$0")/.." && pwd)}"
cd "$root"
scripts/setup-render.sh
exec "${FACEGEN:-target/release/facegen}" render \
    --scenes "$scenes" --out "$out" \
    --device "${DEVICE:-cpu}" --workers "${WORKERS:-1}"
