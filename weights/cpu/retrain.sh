#!/usr/bin/env bash
# Retrain the shipped CPU weights (weights 11) from nothing: make the towns, train both stages, export, calibrate.
#
#   bash weights/cpu/retrain.sh [WORK]        # WORK: a work folder, runs/retrain by default
#
# Writes the towns to WORK/towns, the training runs to WORK/rot and WORK/tr, and the weights to WORK/weights
# (never over weights/cpu). Expected time on 2 CPU cores: about an hour for the towns (generator version 2, two
# at a time, one core each), about 40 minutes of training (rotation 17.5, translation 19.8 minutes with the
# machine to itself), then about 8 minutes of calibration. Run it again after an interruption: finished towns
# are kept and each training run continues from its last checkpoint.
# G2S_SYNTH_JOBS sets how many towns are generated at a time (default 2).
set -euo pipefail

WORK="${1:-runs/retrain}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"  # weights/cpu: the two training configs live here
TOWNS="$WORK/towns"
JOBS="${G2S_SYNTH_JOBS:-2}"

if [[ "$(realpath -m "$WORK/weights")" == "$HERE" ]]; then
    echo "retrain.sh: $WORK/weights is the shipped weights folder; choose another work folder" >&2
    exit 2
fi
mkdir -p "$TOWNS"

# One town with `g2s synth`, unless a finished one is there (g2s synth writes town.json last, then moves the
# folder into place, so a folder with town.json is complete). Its output goes to TOWNS/NAME.log.
town() {
    local name=$1
    shift
    if [[ -f "$TOWNS/$name/town.json" ]]; then
        echo "kept $TOWNS/$name"
        return 0
    fi
    g2s synth --out "$TOWNS/$name" "$@" >"$TOWNS/$name.log" 2>&1
    echo "made $TOWNS/$name"
}

# Towns are generated JOBS at a time; the first that fails stops the script (and the others with it).
running=0
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT
spawn() {
    town "$@" &
    running=$((running + 1))
    if ((running >= JOBS)); then
        wait -n
        running=$((running - 1))
    fi
}
drain() {
    while ((running > 0)); do
        wait -n
        running=$((running - 1))
    done
}

# 1. Data (generator version 2).
# Rotation-stage towns: one 300-frame drive each (the stage reads only their orthophotos and GPS priors).
for s in 101 102 103 104; do
    spawn "train_$s" --seed "$s" --frames 300
done
# Translation-stage towns: four 250-frame drives each, the noisy GPS labels kept within 4.9 m of the truth
# (the lambda term's "labels within d = 5 m").
for s in 301 302 303 304 305 306 307 308 309; do
    spawn "train_$s" --seed "$s" --frames 250 --drives 4 --gps-max-error-m 4.9
done
# Validation towns (the calibration fits on all four; settings were chosen on them) and held-out test town 201.
spawn val_202 --seed 202 --frames 200
spawn val_204 --seed 204 --frames 300
spawn val_206 --seed 206 --frames 200
spawn val_207 --seed 207 --frames 200
spawn test_201 --seed 201 --frames 200
drain

# 2. Rotation stage, self-supervised on satellite-satellite pairs: 600 steps, about 17.5 minutes.
rotation_data=()
for s in 101 102 103 104; do
    rotation_data+=(--data "$TOWNS/train_$s")
done
g2s train rotation "${rotation_data[@]}" --out "$WORK/rot" --config "$HERE/train_rotation.json"

# 3. Translation stage, weakly supervised (contrastive loss and the lambda term): 150 steps, about 20 minutes.
translation_data=()
for s in 301 302 303 304 305 306 307 308 309; do
    translation_data+=(--data "$TOWNS/train_$s")
done
g2s train translation "${translation_data[@]}" --rotation "$WORK/rot" --out "$WORK/tr" \
    --config "$HERE/train_translation.json"

# 4. Export: float16, no optimizer state; the heading sections at the code's defaults (the shipped values).
python -c "from localizer.checkpoint import export_weights; export_weights('$WORK/tr', '$WORK/weights')"

# 5. Calibrate the measurement model on the four validation towns under their GPS prior: about 8 minutes.
g2s calibrate --data "$TOWNS/val_202" --data "$TOWNS/val_204" --data "$TOWNS/val_206" --data "$TOWNS/val_207" \
    --checkpoint "$WORK/weights" --every 2 --prior file --force

echo "weights written to $WORK/weights; compare them with the shipped ones (docs/results.md):"
echo "  g2s evaluate --data $TOWNS/val_204 --data $TOWNS/val_206 --data $TOWNS/val_207 --every 2 --prior uniform \\"
echo "      --checkpoint $WORK/weights --out $WORK/validation.json"
