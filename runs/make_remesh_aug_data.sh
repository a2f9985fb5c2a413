#!/bin/sh
# Builds the --data folder of the remeshing-augmentation runs (runs/README.md): FAUST_r and SCAPE as distributed (symlinks), plus one
# anisotropically remeshed copy of every shape of their training splits (`pdcmatch remesh`,
# one seeded random direction per shape, the coarse side about twice the dense side's edge
# length), with train.txt listing them in the original order so that the last five of each
# are the held-out validation shapes, as for FAUST_r and SCAPE.
#   RELAX=3 sh runs/make_remesh_aug_data.sh [SHARED_DATA] [OUT] [PDCMATCH_BINARY]
# RELAX=0 (decimation only) built runs/faust_scape_remesh_aug, RELAX=3 (the default:
# relaxation and Delaunay flips, a remesher's triangle quality) runs/faust_scape_anneal_aug.
# The remeshed meshes are derived from research-only data: keep OUT outside the repository.
set -eu
DATA=$(cd "${1:-../shared/data}" && pwd)
OUT=${2:-../remesh_aug}
BIN=${3:-target/release/pdcmatch}
RELAX=${RELAX:-3}
mkdir -p "$OUT"
ln -sfn "$DATA/FAUST_r" "$OUT/FAUST_r"
ln -sfn "$DATA/SCAPE" "$OUT/SCAPE"
F=$(for i in $(seq 0 79); do printf 'tr_reg_%03d,' "$i"; done)
S=$(for i in $(seq 0 50); do printf 'mesh%03d,' "$i"; done)
"$BIN" remesh --data "$DATA" --set FAUST_r --shapes "${F%,}" --direction random --seed 1 \
    --relax "$RELAX" --out "$OUT/FAUST_r_aug"
"$BIN" remesh --data "$DATA" --set SCAPE --shapes "${S%,}" --direction random --seed 1 \
    --subdivide 0 --dense 1.2 --coarse 2.4 --relax "$RELAX" --out "$OUT/SCAPE_aug"
echo "${F%,}" | tr , '\n' > "$OUT/FAUST_r_aug/train.txt"
echo "${S%,}" | tr , '\n' > "$OUT/SCAPE_aug/train.txt"
