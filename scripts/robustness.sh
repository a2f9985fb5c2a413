#!/usr/bin/env bash
# The robustness suite: every `pdcmatch perturb` kind of FAUST_r's test split, evaluated with
# `pdcmatch eval` for the learned (default) and the axiomatic method, as one Markdown table.
#
# Usage: scripts/robustness.sh [DATA] [--limit N] [--kinds K1,K2,..] [--methods M1,M2]
#                              [--seed S] [--scratch DIR]
#   DATA      folder holding FAUST_r (default ../shared/data)
#   --limit   pairs per kind and method (default 20; FAUST_r's test split has 400, ~1 s each)
#   --kinds   perturbations (default: all of them, clean first)
#   --methods default learned,axiomatic
#   --seed    perturbation seed (default 0)
#   --scratch where the perturbed sets, reports and distance caches go (default
#             $PDCMATCH_ROBUSTNESS_DIR or /tmp/pdcmatch-robustness); never inside the repository,
#             the data is research-only
# The binary is $PDCMATCH_BIN or target/release/pdcmatch (`cargo build --release --bin pdcmatch`).
#
# Design: every shape of a perturbed set is perturbed, so each pair has the perturbation on
# both sides (source and target), each shape with its own seeded draw (different holes, cuts,
# rotations). Errors are measured as always, on the target, over the landmarks present on
# both shapes: landmarks cut away by holes or partial (a 0 in the .vts) are skipped, so those
# rows measure the surviving points only. Clutter (eyeballs, hat) has no landmarks; the
# pipeline matches it as carried components. With --limit N the pairs are the first N of eval's
# order: target = the first test shape (tr_reg_080) against the first N shapes as sources, the
# self pair included. The error column is eval's mean over the non-self pairs (a perturbed
# shape matched to itself is trivial), the AUC eval's over all of them; the ratio is the
# kind's error over the clean row's, per method. Slow rows: subdivide (80k-vertex shapes,
# ~1.6 GB of distance rows per target). The unweld row is measured on the welded surface: eval
# welds a triangle-soup target's bitwise-equal vertices for its distances, as prepare does.
set -euo pipefail

data=../shared/data
limit=20
kinds=clean,eyeballs,hat,holes,partial,noise,decimate,subdivide,rigid,scale-small,scale-large,flip,unweld,topo-noise
methods=learned,axiomatic
seed=0
scratch=${PDCMATCH_ROBUSTNESS_DIR:-/tmp/pdcmatch-robustness}
bin=${PDCMATCH_BIN:-target/release/pdcmatch}

while [[ $# -gt 0 ]]; do
    case $1 in
        --limit) limit=$2; shift 2 ;;
        --kinds) kinds=$2; shift 2 ;;
        --methods) methods=$2; shift 2 ;;
        --seed) seed=$2; shift 2 ;;
        --scratch) scratch=$2; shift 2 ;;
        -h|--help) sed -n "2,/^set -euo/p" "$0" | sed "$ d"; exit 0 ;;
        -*) echo "error: unknown option $1 (see --help)" >&2; exit 2 ;;
        *) data=$1; shift ;;
    esac
done

if [[ ! -x $bin ]]; then
    echo "error: $bin not found; build it with 'cargo build --release --bin pdcmatch' or set PDCMATCH_BIN" >&2
    exit 2
fi
if [[ ! -d $data/FAUST_r ]]; then
    echo "error: $data/FAUST_r not found; pass the folder holding the sets (e.g. ../shared/data)" >&2
    exit 2
fi
mkdir -p "$scratch/reports" "$scratch/logs"

# clean is the ratios' baseline: always built and evaluated.
[[ ,$kinds, == *,clean,* ]] || kinds=clean,$kinds
echo "perturbing FAUST_r's test split ($kinds) into $scratch/sets" >&2
"$bin" perturb --data "$data" --set FAUST_r --split test --seed "$seed" \
    --kind "$kinds" --out "$scratch/sets" >"$scratch/logs/perturb.log"

IFS=, read -r -a kind_list <<<"$kinds"
IFS=, read -r -a method_list <<<"$methods"

# A report's value: the non-self mean error x100 ("inf" where a landmark's error is infinite,
# which the JSON writes as null; "-" with no non-self pair) or the AUC; "failed" when eval did
# not write a report.
field() {
    local report=$1 key=$2
    if [[ ! -f $report ]]; then
        echo failed
        return
    fi
    jq -r --arg k "$key" '.[$k] as $v
        | if $v != null then ($v * 1000 | round / 1000 | tostring)
          elif ([.pairs[] | select(.source != .target)] | length) == 0 then "-"
          else "inf" end' "$report"
}

for kind in "${kind_list[@]}"; do
    for m in "${method_list[@]}"; do
        report=$scratch/reports/$kind-$m.json
        rm -f "$report"
        echo "eval $kind, $m, $limit pairs" >&2
        if ! "$bin" eval --data "$scratch/sets" --set "FAUST_r_$kind" --method "$m" \
            --limit "$limit" --cache-dir "$scratch/geodesics" --report "$report" \
            >"$scratch/logs/$kind-$m.log" 2>&1; then
            echo "  failed: $(tail -n 1 "$scratch/logs/$kind-$m.log")" >&2
        fi
    done
done

ratio() {
    local a=$1 b=$2
    if [[ $a =~ ^[0-9.]+$ && $b =~ ^[0-9.]+$ ]] && [[ $b != 0 ]]; then
        awk -v a="$a" -v b="$b" 'BEGIN { printf "%.2f", a / b }'
    else
        echo -
    fi
}

header="| kind |"
rule="|---|"
for m in "${method_list[@]}"; do
    header+=" $m error x100 | $m AUC | $m / clean |"
    rule+="---|---|---|"
done
echo
echo "FAUST_r test split, first $limit pairs per row, seed $seed; both shapes of each pair perturbed;"
echo "error: mean geodesic error x100 over the non-self pairs; AUC over all pairs (self pair included)"
echo
echo "$header"
echo "$rule"
for kind in "${kind_list[@]}"; do
    row="| $kind |"
    for m in "${method_list[@]}"; do
        e=$(field "$scratch/reports/$kind-$m.json" mean_geodesic_error_non_self)
        auc=$(field "$scratch/reports/$kind-$m.json" auc)
        base=$(field "$scratch/reports/clean-$m.json" mean_geodesic_error_non_self)
        row+=" $e | $auc | $(ratio "$e" "$base") |"
    done
    echo "$row"
done
