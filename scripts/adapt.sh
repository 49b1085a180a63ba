#!/usr/bin/env bash
# make adapt: learn the arm with the fewest rig hours (README, "Fewest rig hours").
#
# A space-filling plan of N0 configurations, then rounds of
#   scp plan --from MODEL --dataset ... --n N  ->  scp sweep  ->  scp identify d0 d1 ...
# until the model's cross-validated median 3-D error is at most CV_MM, the rig time spent
# would pass BUDGET_H hours with the next round (its plan's estimate), or ROUNDS rounds ran.
# Only the command line: every figure comes from a command's --json. Re-running resumes: a
# round whose dataset exists is not swept again, and an interrupted sweep resumes its journal.
#
# Environment (the Makefile passes its variables): SCP, PY, OUT, RIG, KIND, SEED, N0, N,
# ROUNDS, CV_MM, BUDGET_H, REPEATS.
set -euo pipefail   # a failed command stops the loop, inside a pipe too

SCP=${SCP:-.venv/bin/scp}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-out/adapt}
RIG=${RIG:-configs/rigs/sim.yaml}
KIND=${KIND:-auto}
SEED=${SEED:-1}
N0=${N0:-100}
N=${N:-50}
ROUNDS=${ROUNDS:-4}
CV_MM=${CV_MM:-2}
BUDGET_H=${BUDGET_H:-3}
REPEATS=${REPEATS:-3}

# the value of a Python expression over the JSON on stdin (d), e.g. d["rig_time_s"]
field() { "$PY" -c "import json, sys; d = json.load(sys.stdin); print($1)"; }
# awk arithmetic and comparisons on the figures; hours of seconds, to two decimals
calc() { awk "BEGIN { print ($1) }"; }
hours() { awk "BEGIN { printf \"%.2f\", ($1) / 3600 }"; }

mkdir -p "$OUT"
cal="$OUT/calibration.yaml"
[ -f "$cal" ] || "$SCP" calibrate --rig "$RIG" --seed "$SEED" -o "$cal"
[ -f "$OUT/plan0.yaml" ] || "$SCP" plan --rig "$RIG" --space-filling "$N0" \
    --repeats "$REPEATS" --seed "$SEED" -o "$OUT/plan0.yaml"

budget_s=$(calc "$BUDGET_H * 3600")
spent=0
data=""
known=""
round=0
while :; do
    d="$OUT/d$round.parquet"
    if [ -f "$d" ]; then   # swept before: its rig time is in the dataset
        s=$("$SCP" describe "$d" --json | field 'd["contents"]["sweep"]["rig_time_s"]')
    else
        resume=""
        [ -d "$d.journal" ] && resume=--resume
        s=$("$SCP" sweep --rig "$RIG" --calibration "$cal" --plan "$OUT/plan$round.yaml" \
            --seed "$((SEED + round))" -o "$d" $resume --json | field 'd["rig_time_s"]')
    fi
    spent=$(calc "$spent + $s")
    data="$data $d"
    known="$known --dataset $d"
    model="$OUT/model$round.yaml"
    # shellcheck disable=SC2086  # $data is the list of datasets
    "$SCP" identify $data --kind "$KIND" -o "$model" --force --json > "$OUT/model$round.json"
    cv=$(field 'round(d["position_error"]["cross_validated"]["median"], 2)' < "$OUT/model$round.json")
    configs=$(field 'd["data"]["n_configurations"]' < "$OUT/model$round.json")
    echo "adapt round $round: $configs configurations, rig time $(hours "$spent") h," \
         "CV median $cv mm ($model)"
    cp "$model" "$OUT/model.yaml"
    if [ "$(calc "$cv <= $CV_MM")" = 1 ]; then
        echo "adapt: CV median $cv mm <= $CV_MM mm after $round rounds: done"; break
    fi
    if [ "$round" -ge "$ROUNDS" ]; then
        echo "adapt: $ROUNDS rounds ran (CV median $cv mm, target $CV_MM mm): stopped"; break
    fi
    if [ -f "$OUT/d$((round + 1)).parquet" ]; then   # the next round was swept before
        round=$((round + 1)); continue
    fi
    next="$OUT/plan$((round + 1)).yaml"
    # shellcheck disable=SC2086  # $known is a list of --dataset options
    est=$("$SCP" plan --rig "$RIG" --from "$model" $known --n "$N" --repeats "$REPEATS" \
        --seed "$((SEED + round + 1))" -o "$next" --force --json \
        | field 'd["estimated_rig_time_s"]')
    if [ "$(calc "$spent + $est > $budget_s")" = 1 ]; then
        rm -f "$next"
        echo "adapt: the next round (about $(hours "$est") h) would pass the budget of" \
             "$BUDGET_H h (spent $(hours "$spent") h): stopped"; break
    fi
    round=$((round + 1))
done
echo "adapt: model $OUT/model.yaml"
