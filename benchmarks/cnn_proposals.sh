#!/usr/bin/env bash
# CNN region proposals (issue 7): the data, training runs and scores reported in the README and
# docs/measurements.md. Every step is a finepose command; run from the repository root (takes
# about 2.5 hours on 2 CPU cores). The earlier SGD runs (docs/measurements.md: "SGD" rows) are
# this script's version before the AdamW commit in git history.
set -euo pipefail
F=".venv/bin/finepose"
D=${CNN_WORK:-/tmp}
LMO=../shared/data/lmo
COMMON="--optimizer adamw --lr 0.0003 --warmup 200 --weight-decay 0.01 --last-layer-lr-mult 1 --min-side-px 384 --max-side-px 512 --threads 1"

# Data: 1200 training images (seed 1), 30 validation images (seed 2) for crf-tune, and the
# held-out test set (seed 0, 100 images: the one the pose benchmarks use).
[ -d $D/cnn_train ] || $F synth --models $LMO/models --out $D/cnn_train --scenes 240 --images-per-scene 5 --split train --seed 1
[ -d $D/cnn_val ] || $F synth --models $LMO/models --out $D/cnn_val --scenes 6 --images-per-scene 5 --seed 2
[ -d $D/synth_lmo ] || $F synth --models $LMO/models --out $D/synth_lmo --scenes 20 --images-per-scene 5

mkdir -p $D/cnn_runs $D/cnn_eval
# The shipped network (one thread, about 2 CPU-hours), beside the Table 4.1 runs on the other core:
# each variant for 300 iterations (deconv's 300-iteration network is the same run stopped there:
# the schedule is the same up to iteration 1800).
$F train-seg $D/cnn_train --out $D/cnn_runs/deconv_resnet18.pt --variant deconv --backbone resnet18 \
   --iterations 2200 --lr-step 1800 --keep-every 500 --time-budget-min 120 $COMMON &
$F train-seg $D/cnn_train --out $D/cnn_runs/deconv300_resnet18.pt --variant deconv --backbone resnet18 --iterations 300 $COMMON
for v in vkn-hole vkn-hole-skip; do
  $F train-seg $D/cnn_train --out $D/cnn_runs/${v}_resnet18.pt --variant $v --backbone resnet18 --iterations 300 $COMMON
done

# The table (300 iterations each), CRF settings tuned on the validation split with the deconv row.
$F crf-tune $D/cnn_val --weights $D/cnn_runs/deconv300_resnet18.pt --out $D/cnn_eval/crf_deconv300.json --max-images 30
$F eval-seg $D/synth_lmo --weights $D/cnn_runs/deconv300_resnet18.pt --weights $D/cnn_runs/vkn-hole_resnet18.pt \
   --weights $D/cnn_runs/vkn-hole-skip_resnet18.pt --crf-params $D/cnn_eval/crf_deconv300.json --out $D/cnn_eval/table300.json
wait

# The shipped network: exported (fp16) and scored.
W=src/finepose/cnn/weights/lmo_deconv_resnet18.pt
.venv/bin/python -c "from finepose.cnn.checkpoint import export_weights; export_weights('$D/cnn_runs/deconv_resnet18.pt', '$W')"
$F crf-tune $D/cnn_val --weights $W --out $D/cnn_eval/crf_final.json --max-images 30
$F eval-seg $D/synth_lmo --weights $W --crf-params $D/cnn_eval/crf_final.json --out $D/cnn_eval/final_synth.json
$F eval-seg $LMO --weights $W --out $D/cnn_eval/final_real.json
# Full tier with CNN proposals (libraries as in the README's pose tables).
[ -f $D/lmo.npz ] || $F library build --models $LMO/models --out $D/lmo.npz
[ -f $D/lmo_full.npz ] || $F library build --models $LMO/models --out $D/lmo_full.npz --views thesis-full
$F eval $LMO --estimator pipeline --tier full --workers 2 --option library=$D/lmo.npz --option proposals=cnn --out $D/cnn_eval/lmo_full_cnn
$F eval $LMO --estimator pipeline --tier full --workers 2 --option library=$D/lmo.npz --option proposals=cnn \
   --option proposal_masks=cnn --out $D/cnn_eval/lmo_full_cnn_mask_held
$F eval $D/synth_lmo --estimator pipeline --tier full --workers 2 --option library=$D/lmo_full.npz --option proposals=cnn --out $D/cnn_eval/syn_full_cnn

# Stop 42 (not shipped; docs/measurements.md "Fewer mask RoIs per step"): the shipped recipe with the
# mask branch on 8 positive RoIs per image and the lr step at 2450, at lr 0.0003 and 0.0006 side by
# side; each kept checkpoint scored like the shipped one (results/cnn/cap8_runs_stop42.md).
if [ "${CNN_STOP42:-0}" = 1 ]; then
  CAP="--optimizer adamw --warmup 200 --weight-decay 0.01 --last-layer-lr-mult 1 --min-side-px 384 --max-side-px 512 --threads 1 --mask-rois-per-image 8 --iterations 3000 --lr-step 2450 --keep-every 500"
  $F train-seg $D/cnn_train --out $D/cnn_runs/deconv_cap8.pt --variant deconv --backbone resnet18 --lr 0.0003 --time-budget-min 110 $CAP &
  $F train-seg $D/cnn_train --out $D/cnn_runs/deconv_cap8_lr6.pt --variant deconv --backbone resnet18 --lr 0.0006 --time-budget-min 105 $CAP
  wait
  for ck in $D/cnn_runs/deconv_cap8*.pt; do
    $F eval-seg $D/synth_lmo --weights $ck --out ${ck%.pt}_synth.json
    $F eval-seg $LMO --weights $ck --out ${ck%.pt}_real.json
  done
  $F eval $LMO --estimator pipeline --tier full --workers 2 --option library=$D/lmo.npz --option proposals=cnn \
     --option weights=$D/cnn_runs/deconv_cap8.pt --out $D/cnn_eval/lmo_full_cnn_cap8
fi

# Stop 43 (not shipped): the shipped network fine-tuned on new cluttered scenes, and on its own training scenes again.
if [ "${CNN_STOP43:-0}" = 1 ]; then
  $F synth --models $LMO/models --out $D/clutter_train --scenes 240 --images-per-scene 5 --split train --seed 11 \
     --distractors 3-10 --distractor-models ${YCB:-../shared/data/ycb} --distractor-scale 1000
  FT="--variant deconv --backbone resnet18 --from-weights src/finepose/cnn/weights/lmo_deconv_resnet18.pt --iterations 600 --optimizer adamw --lr 0.0001 --warmup 50 --lr-step 450 --weight-decay 0.01 --last-layer-lr-mult 1 --min-side-px 384 --max-side-px 512 --threads 1 --mask-rois-per-image 8 --keep-every 300"
  $F train-seg $D/clutter_train --out $D/cnn_runs/ft_clutter.pt $FT &
  $F train-seg $D/cnn_train --out $D/cnn_runs/ft_clean.pt $FT
  wait
  for ck in $D/cnn_runs/ft_clutter*.pt $D/cnn_runs/ft_clean*.pt; do
    $F eval-seg $D/synth_lmo --weights $ck --out ${ck%.pt}_synth.json
    $F eval-seg $LMO --weights $ck --out ${ck%.pt}_real.json
  done
  $F eval $LMO --estimator pipeline --tier full --workers 2 --option library=$D/lmo.npz --option proposals=cnn \
     --option weights=$D/cnn_runs/ft_clutter.pt --out $D/cnn_eval/lmo_full_cnn_ft_clutter
  # The second step: 480 iterations on further new cluttered scenes (the budget's last 0.18 CPU-hours).
  $F synth --models $LMO/models --out $D/clutter_train2 --scenes 240 --images-per-scene 5 --split train --seed 12 \
     --distractors 3-10 --distractor-models ${YCB:-../shared/data/ycb} --distractor-scale 1000
  $F train-seg $D/clutter_train2 --out $D/cnn_runs/ft_clutter2.pt --variant deconv --backbone resnet18 \
     --from-weights $D/cnn_runs/ft_clutter.pt --iterations 480 --optimizer adamw --lr 0.00003 --warmup 0 --lr-step 100000 \
     --weight-decay 0.01 --last-layer-lr-mult 1 --min-side-px 384 --max-side-px 512 --threads 1 --mask-rois-per-image 8
  $F eval-seg $D/synth_lmo --weights $D/cnn_runs/ft_clutter2.pt --out $D/cnn_runs/ft_clutter2_synth.json
  $F eval-seg $LMO --weights $D/cnn_runs/ft_clutter2.pt --out $D/cnn_runs/ft_clutter2_real.json
  for P in cnn cnn+classical; do
    $F eval $LMO --estimator pipeline --tier full --workers 2 --option library=$D/lmo.npz --option proposals=$P \
       --option weights=$D/cnn_runs/ft_clutter2.pt --out $D/cnn_eval/lmo_full_${P/+/_}_ft_clutter2
  done
fi
