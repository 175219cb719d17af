#!/usr/bin/env bash
# Regenerate docs/results/*.md: `crfstereo table` on every dev validation set of ../shared/data
# (KITTI and FlyingThings3D split "val"; Middlebury 2003 cones, 2005 Dolls (splits/*-val.txt),
# 2014 Motorcycle, 2001 venus). The training pairs (splits/*-train.txt, KITTI/FT3D "train") are
# what tools/calibrate_dev.py and training use.
# Usage: tools/dev_results.sh [PIPELINES [SUFFIX]] (default: every available pipeline; SUFFIX
# names the output, e.g. tools/dev_results.sh wta,sgm,opencv-sgbm,census baselines).
# THREADS=N sets torch's CPU threads; WEIGHTS=FILE replaces every dataset's MC-CNN weights (e.g. a
# trained MC-CNN + CRF file: WEIGHTS=... tools/dev_results.sh crf,crf-sgm crf-trained).
# ONLY="kitti2015-val synthetic-val" runs just those sets. LATTICE_BUFFERS=float32 runs the CRF
# lattice with the float32 buffers of the tables published before 2026-12-20 (default: the
# pipelines' auto, float16 on the CPU).
# The full outputs (HTML report, images) go to runs/results/<dataset>/; only table.md and
# table.json are copied into docs/results/.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${CRFSTEREO_SHARED_DATA:-../shared/data}
PIPELINES=${1:-}
SUFFIX=${2:+-$2}
CLI=${CLI:-.venv/bin/crfstereo}
run() {  # name dataset root split weights [extra...]
  if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $1 "* ]]; then return 0; fi
  local name=$1$SUFFIX dataset=$2 root=$3 split=$4 weights=$5
  shift 5
  local args=(${THREADS:+--threads $THREADS} ${LATTICE_BUFFERS:+--lattice-buffers $LATTICE_BUFFERS} table --dataset "$dataset" --root "$DATA/$root" --output "runs/results/$name"
              --weights "${WEIGHTS:-$weights}" "$@")
  [ "$split" != "-" ] && args+=(--split "$split")
  [ -n "$PIPELINES" ] && args+=(--pipelines "$PIPELINES")
  echo "== $name: crfstereo ${args[*]}"
  "$CLI" "${args[@]}"
  mkdir -p docs/results
  { echo "# $name"; echo; echo "Command: \`crfstereo ${args[*]}\`"; echo;
    cat "runs/results/$name/table.md"; } > "docs/results/$name.md"
  cp "runs/results/$name/table.json" "docs/results/$name.json"
}
run kitti2015-val kitti2015 kitti2015 val mccnn-fast-kitti2012 --preset kitti2015-fast
run kitti2012-val kitti2012 kitti2012 val mccnn-fast-kitti2012
run flyingthings3d-val flyingthings3d flyingthings3d val mccnn-fast-kitti2012
run middlebury2014 middlebury2014 middlebury2014 - mccnn-fast-middlebury
run middlebury2003-val middlebury2003 middlebury2003-quarter splits/middlebury2003-val.txt \
  mccnn-fast-middlebury
run middlebury2005-val middlebury2005 middlebury2005-third splits/middlebury2005-val.txt \
  mccnn-fast-middlebury
run middlebury2001 middlebury2001 middlebury2001 - mccnn-fast-middlebury
# Synthetic validation pairs: seed 0 (training and calibration use seeds 100, 200, 300, 400, 500).
run synthetic-val synthetic synthetic - mccnn-fast-kitti2012 --max-disparity 64
