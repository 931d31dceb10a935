#!/usr/bin/env bash
# The whole evaluation protocol on `fite synth` data, end to end:
#   data (3 outfits x 48 frames: train on even frames, test on odd ones; skirts and dresses moved
#   by SKIRT_MODEL) -> 64³ skinning field -> one stage-one template per outfit -> stage two on all
#   outfits together and the `pop` baseline (POP-like: points on the minimal body, as many as the
#   FITE templates, residual 0.02 m/unit, no corrector, FITE's training budget; in parallel, one
#   thread each) -> `fite eval` table (fite, lbs, pop, with each method's training budget) -> the
#   shared dance animated, checked against the LBS-posed template -> a held-out skirt scan fitted
#   as a new outfit and scored against the trained model on that scan.
# Usage: tools/eval_protocol.sh OUT_DIR [FRAMES]      (about 1-1.5 hours on 2 cores)
# Environment (defaults: the product's settings):
#   SKIRT_MODEL=diffused|blended   how `fite synth` moves skirts and dresses (diffused: the body's
#                                  diffused field, FITE's own model; blended: hip-hung, outside it)
#   PRESET=cpu|paper|tiny          stage-one and stage-two preset (tiny: smoke runs only)
#   TEMPLATE_STEPS, AVATAR_STEPS   optimizer steps (default: the preset's; pop gets AVATAR_STEPS too)
#   EVAL_PRESET=paper|fast|points  `fite eval` preset;  MAX_FRAMES=N  evaluate the first N test scans
#   FIT_STEPS=N                    novel-scan fitting steps (default: fit-scan's)
#   SYNTH_PRESET=default|test      `fite synth` preset;  SKINNING_RES=64  the field's resolution
# A smoke run (a few minutes): PRESET=tiny TEMPLATE_STEPS=20 AVATAR_STEPS=10 FIT_STEPS=5 SYNTH_PRESET=test \
#   EVAL_PRESET=points MAX_FRAMES=1 SKINNING_RES=32 tools/eval_protocol.sh /tmp/smoke 6
#   CURVE_EVERY=100 CURVE_FRAMES=4 the convergence curves of fite and pop (OUT_DIR/curves.png)
# Rerunning with the same OUT_DIR skips the steps whose outputs exist (use a new OUT_DIR per setting).
# Wall times of every step are appended to OUT_DIR/times.txt; results land in
# OUT_DIR/<outfit>.template_quality.json (stage one against the ground truth), OUT_DIR/eval.md|json (fite, lbs,
# pop, body), OUT_DIR/curve_{fite,pop}.json and curves.png (convergence),
# OUT_DIR/dance_check.json, OUT_DIR/fit_scan.md|json and OUT_DIR/settings.txt (what ran).
set -euo pipefail
OUT=${1:?usage: tools/eval_protocol.sh OUT_DIR [FRAMES]}
FRAMES=${2:-48}
FITE=${FITE:-.venv/bin/fite}
PY=${PY:-.venv/bin/python}
SKIRT_MODEL=${SKIRT_MODEL:-diffused}
PRESET=${PRESET:-cpu}
EVAL_PRESET=${EVAL_PRESET:-paper}
SYNTH_PRESET=${SYNTH_PRESET:-default}
SKINNING_RES=${SKINNING_RES:-64}
TEMPLATE_STEPS_ARGS=()
[ -n "${TEMPLATE_STEPS:-}" ] && TEMPLATE_STEPS_ARGS=(--steps "$TEMPLATE_STEPS")
AVATAR_STEPS_ARGS=()
[ -n "${AVATAR_STEPS:-}" ] && AVATAR_STEPS_ARGS=(--steps "$AVATAR_STEPS")
FIT_STEPS_ARGS=()
[ -n "${FIT_STEPS:-}" ] && FIT_STEPS_ARGS=(--steps "$FIT_STEPS")
EVAL_ARGS=(--preset "$EVAL_PRESET")
[ -n "${MAX_FRAMES:-}" ] && EVAL_ARGS+=(--max-frames "$MAX_FRAMES")
mkdir -p "$OUT"
TIMES="$OUT/times.txt"
printf 'frames=%s skirt_model=%s preset=%s template_steps=%s avatar_steps=%s eval_preset=%s max_frames=%s synth_preset=%s skinning_res=%s\n' \
    "$FRAMES" "$SKIRT_MODEL" "$PRESET" "${TEMPLATE_STEPS:-preset}" "${AVATAR_STEPS:-preset}" "$EVAL_PRESET" \
    "${MAX_FRAMES:-all}" "$SYNTH_PRESET" "$SKINNING_RES" | tee -a "$OUT/settings.txt"

step() { # name, output (skipped when it exists: rerunning resumes), command...
    local name=$1 output=$2
    shift 2
    if [ -e "$output" ]; then
        echo "$name: $output exists, skipped"
        return
    fi
    local t0
    t0=$(date +%s)
    "$@"
    echo "$name $(($(date +%s) - t0)) s" | tee -a "$TIMES"
}

template_quality() { # template, outfit folder, output json (written whole or not at all)
    "$FITE" template-quality "$1" "$2" --json >"$3.tmp" && mv "$3.tmp" "$3"
}

step synth "$OUT/data/dress/manifest.json" "$FITE" synth "$OUT/data" --outfits tight,skirt,dress --frames "$FRAMES" --seed 0 \
    --skirt-model "$SKIRT_MODEL" --preset "$SYNTH_PRESET" --no-progress
FIELD="$OUT/field$SKINNING_RES.npz"
step skinning "$FIELD" "$FITE" skinning default "$FIELD" --res "$SKINNING_RES" --float16 --no-progress
for o in tight skirt dress; do
    step "template.$o" "$OUT/$o.template.npz" "$FITE" template "$OUT/data/$o" --body default --skinning "$FIELD" \
        --preset "$PRESET" "${TEMPLATE_STEPS_ARGS[@]}" --out "$OUT/$o.template.npz" --no-progress
    # stage one against the ground truth (IoU vs gt_canonical.ply and at the template pose, components, mid-shin loops)
    step "template_quality.$o" "$OUT/$o.template_quality.json" \
        template_quality "$OUT/$o.template.npz" "$OUT/data/$o" "$OUT/$o.template_quality.json"
done

# stage two and the pop baseline side by side (the cpu preset trains on one thread), with the same
# preset and steps; --templates makes pop use as many points per outfit as each FITE template
TEMPLATES=("$OUT/tight.template.npz" "$OUT/skirt.template.npz" "$OUT/dress.template.npz")
# each with its convergence curve (held-out Chamfer of CURVE_FRAMES test scans per outfit every CURVE_EVERY steps)
CURVE_ARGS=(--curve-every "${CURVE_EVERY:-100}" --curve-frames "${CURVE_FRAMES:-4}")
(step avatar.train "$OUT/avatar.pt" "$FITE" avatar train "$OUT/data/tight" "$OUT/data/skirt" "$OUT/data/dress" \
    --templates "${TEMPLATES[@]}" --preset "$PRESET" "${AVATAR_STEPS_ARGS[@]}" --out "$OUT/avatar.pt" \
    --curve "$OUT/curve_fite.json" "${CURVE_ARGS[@]}" --no-progress) &
fite_pid=$!
(step avatar.train_pop_baseline "$OUT/pop.pt" "$FITE" avatar train "$OUT/data/tight" "$OUT/data/skirt" "$OUT/data/dress" \
    --templates "${TEMPLATES[@]}" --baseline pop --preset "$PRESET" "${AVATAR_STEPS_ARGS[@]}" --out "$OUT/pop.pt" \
    --curve "$OUT/curve_pop.json" "${CURVE_ARGS[@]}" --no-progress) &
pop_pid=$!
wait "$fite_pid"
wait "$pop_pid"
step curves "$OUT/curves.png" "$FITE" plot-curves "$OUT/curve_fite.json" "$OUT/curve_pop.json" --out "$OUT/curves.png" \
    --title "stage two, $SKIRT_MODEL data: held-out Chamfer while training"

# fite with its floor lbs (its templates posed by LBS), pop with its floor body (the minimal body posed by LBS)
step eval "$OUT/eval.json" "$FITE" eval "$OUT/avatar.pt" "$OUT/data/tight" "$OUT/data/skirt" "$OUT/data/dress" \
    --pop-baseline "$OUT/pop.pt" --methods fite,lbs,pop,body "${EVAL_ARGS[@]}" --out "$OUT/eval" --no-progress

# the shared dance: finite, and within 10 cm of the LBS-posed template
for o in tight skirt dress; do
    step "animate.$o" "$OUT/dance/$o/frame_0126.ply" "$FITE" animate "$OUT/avatar.pt" --outfit "$o" --poses dance --out "$OUT/dance/$o" --no-progress
    step "animate_lbs.$o" "$OUT/dance_lbs/$o/frame_0126.ply" "$FITE" animate "$OUT/avatar.pt" --outfit "$o" \
        --poses dance --out "$OUT/dance_lbs/$o" --method lbs --no-progress
done
"$PY" - "$OUT" <<'EOF'
import json, sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from fite_core.data.mesh_io import load_points_ply

out = Path(sys.argv[1])
report = {}
for outfit in ("tight", "skirt", "dress"):
    frames = sorted((out / "dance" / outfit).glob("frame_*.ply"))
    worst, finite = 0.0, True
    for path in frames:
        cloud = load_points_ply(path)
        pts, nrm = cloud.points, cloud.normals
        ref = load_points_ply(out / "dance_lbs" / outfit / path.name).points
        finite &= bool(np.isfinite(pts).all() and np.isfinite(nrm).all())
        worst = max(worst, float(cKDTree(ref).query(pts)[0].max()))
    report[outfit] = {"frames": len(frames), "finite": finite, "max_distance_to_lbs_template_m": worst}
(out / "dance_check.json").write_text(json.dumps(report, indent=2))
print(json.dumps(report, indent=2))
EOF

# novel scan fitting: a held-out skirt scan becomes a new outfit on the skirt's template
SCAN=$(ls "$OUT/data/skirt/test/"*.npz | head -1)
mkdir -p "$OUT/fit/skirt/test" "$OUT/fit/skirt_fit/test"
cp "$SCAN" "$OUT/fit/skirt/test/"
cp "$SCAN" "$OUT/fit/skirt_fit/test/"
step fit_scan "$OUT/avatar_fit.pt" "$FITE" fit-scan "$OUT/avatar.pt" "$SCAN" --outfit skirt --name skirt_fit \
    "${FIT_STEPS_ARGS[@]}" --out "$OUT/avatar_fit.pt" --no-progress
step eval.fit_scan "$OUT/fit_scan.json" "$FITE" eval "$OUT/avatar_fit.pt" "$OUT/fit/skirt" "$OUT/fit/skirt_fit" --methods fite \
    --preset "$EVAL_PRESET" --out "$OUT/fit_scan" --no-progress
cat "$OUT/eval.md" "$OUT/fit_scan.md"
