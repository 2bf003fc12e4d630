#!/usr/bin/env bash
# CNN region proposals (issue 7): the data, training runs and scores reported in the README.
# Every step is a finepose command; run from the repository root (takes hours on 2 CPU cores).
set -euo pipefail
F=".venv/bin/finepose"
D=${CNN_WORK:-/tmp}
LMO=../shared/data/lmo
COMMON="--lr 0.01 --warmup 200 --lr-step 1600 --min-side-px 384 --max-side-px 512 --threads 1"

# Data: 1200 training images (seed 1), 30 validation images (seed 2) for crf-tune, and the
# held-out test set (seed 0, 100 images: the one the pose benchmarks use).
[ -d $D/cnn_train ] || $F synth --models $LMO/models --out $D/cnn_train --scenes 240 --images-per-scene 5 --split train --seed 1
[ -d $D/cnn_val ] || $F synth --models $LMO/models --out $D/cnn_val --scenes 6 --images-per-scene 5 --seed 2
[ -d $D/synth_lmo ] || $F synth --models $LMO/models --out $D/synth_lmo --scenes 20 --images-per-scene 5

mkdir -p $D/cnn_runs
# The shipped network (run in parallel with the two below, one thread each, on 2 cores);
# its checkpoint at iteration 300 is the table's deconv row (copied when reached).
$F train-seg $D/cnn_train --out $D/cnn_runs/deconv_resnet18.pt --variant deconv --backbone resnet18 \
   --iterations 2400 --keep-every 300 --time-budget-min 92 $COMMON &
for v in vkn-hole vkn-hole-skip; do
  $F train-seg $D/cnn_train --out $D/cnn_runs/${v}_resnet18.pt --variant $v --backbone resnet18 --iterations 300 \
     --time-budget-min 30 $COMMON
done
wait
