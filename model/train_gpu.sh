#!/usr/bin/env bash
# A whole training run on one CUDA GPU, from the first step to exported weights and the bench:
# bfloat16 autocast on the GPU, training windows made by CPU worker processes, chained windows
# (drift control), the held-still loss, the motion-similarity term (alpha fixed at 0.1), the varied world,
# and for a quarter of the scenes the lifter's own
# Lucas-Kanade supports on rendered images (rendered first into RUN_DIR/lk_cache, LK_SCENES scenes by the
# worker processes). Resumable: run it again with the same RUN_DIR to go on.
#
#   bash model/train_gpu.sh [RUN_DIR] [MINUTES] [EXTRA seurat train OPTIONS...]
#
# Environment: PY (default .venv/bin/python), WORKERS (default: cores - 2), BATCH (default 16),
# LK_SCENES (default 8 per worker; ~12 s a scene a core).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-runs/gpu}
MINUTES=${2:-120}
shift $(( $# > 2 ? 2 : $# ))
PY=${PY:-.venv/bin/python}
WORKERS=${WORKERS:-$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))}
BATCH=${BATCH:-16}
LK_SCENES=${LK_SCENES:-$(( 8 * WORKERS ))}
"$PY" -m seurat_ros.model.lk_data --out "$RUN/lk_cache" --scenes "$LK_SCENES" --frames 32 --workers "$WORKERS"
resume=()
[ -f "$RUN/last.pt" ] && resume=(--resume)
"$PY" -m seurat_ros.cli train --out "$RUN" "${resume[@]}" --device cuda --bf16 --workers "$WORKERS" --threads 2 \
    --config model/weights/config.json --batch "$BATCH" --chain 3 --stride 4 --reverse-prob 0.5 \
    --grid 16 --grid-max 24 --queries 128 --frames 32 --lr 5e-4 --warmup 1000 --steps 200000 --still-weight 1.0 \
    --motion-bias --motion-init 0.1 --motion-fixed \
    --lk-cache "$RUN/lk_cache" --lk-fraction 0.25 --time-budget "$MINUTES" --val-every 1000 --ckpt-every 500 --no-progress "$@"
"$PY" -m seurat_ros.cli train --out "$RUN" --export "$RUN/export"
"$PY" -m seurat_ros.cli bench --scenes 5 --checkpoint "$RUN/export/seurat.pt" --no-progress \
    --json "$RUN/bench.json" --png "$RUN/bench.png" | tee "$RUN/bench.txt"
