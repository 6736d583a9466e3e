#!/usr/bin/env bash
# Reproduces every run in docs/eval/. Needs the Nordland thumbnails at $NORDLAND
# (default /work/shared/datasets/nordland-tiny); the synthetic data is generated into $SYNTH.
set -euo pipefail
cd "$(dirname "$0")/../.."
NORDLAND=${NORDLAND:-/work/shared/datasets/nordland-tiny}
SYNTH=${SYNTH:-/tmp/placerec-synth500}
OUT=docs/eval
cargo build --release
B=target/release/placerec
# Every service row before the "Principal directions" block at the end was measured while the service's
# compact basis defaulted to random; where a run reaches the compact path (Nordland-tiny's 3,576 places, or
# a forced one), adding --service-set index.compact_basis=random reproduces those figures. With the principal
# default they move by at most 0.008 R@5 and 0.001 in R@1, PR-AUC and ECE (docs/eval/README.md, "Kept
# across builds, and the service default").

rm -rf "$SYNTH"
$B synth --out "$SYNTH" --places 500 --conditions summer,autumn,winter,dusk,fog --size 160x120 --seed 1

G=0.3,0.5,0.7,0.9,1.0
# The runs up to the quality section were made before CLAHE and the study existed; P describes their
# frames as they were then (their folders have no service row; a re-run adds one).
P="--prenormalise none --no-study"
for f in 1 3; do
  $B eval $P --dataset "$SYNTH" --train summer,autumn,winter,dusk --query fog \
    --seq-len $f --lambda 1 --gamma $G --descriptors hog --tolerance 1 --stride 1 \
    --out $OUT/synth-query-fog-f$f > /dev/null
  $B eval $P --dataset "$SYNTH" --train summer,autumn,dusk,fog --query winter \
    --seq-len $f --lambda 1 --gamma $G --descriptors hog --tolerance 1 --stride 1 \
    --out $OUT/synth-query-winter-f$f > /dev/null
done
# A split where the query looks like the condition LORS ranks least representative.
$B eval $P --dataset "$SYNTH" --train summer,autumn,winter,fog --query dusk \
  --seq-len 1 --lambda 1 --gamma $G --descriptors hog --tolerance 1 --stride 1 \
  --out $OUT/synth-query-dusk-f1 > /dev/null

for f in 1 5; do
  $B eval $P --dataset "$NORDLAND" --train summer --query winter \
    --seq-len $f --lambda 1 --gamma 0.5,1.0 --descriptors hog --tolerance 1 --stride 1 \
    --out $OUT/nordland-summer-to-winter-f$f > /dev/null
done
$B eval $P --dataset "$NORDLAND" --train winter --query summer \
  --seq-len 5 --lambda 1 --gamma 0.5,1.0 --descriptors hog --tolerance 1 --stride 1 \
  --out $OUT/nordland-winter-to-summer-f5 > /dev/null

# Lambda sweep on one split (Fig. 9b of the paper varies lambda at fixed gamma).
for l in 0.3 3; do
  $B eval $P --dataset "$SYNTH" --train summer,autumn,winter,dusk --query fog \
    --seq-len 1 --lambda $l --gamma $G --descriptors hog --tolerance 1 --stride 1 \
    --out $OUT/synth-query-fog-f1-lambda$l > /dev/null
done

# The library's default HOG working size (128x64, 3780 values) instead of eval's automatic 64-px-wide one.
for f in 1 5; do
  $B eval $P --dataset "$NORDLAND" --train summer --query winter \
    --seq-len $f --lambda 1 --gamma 0.5,1.0 --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 \
    --out $OUT/nordland-summer-to-winter-f$f-hog128x64 > /dev/null
done

# What the compact two-stage search (stage one over compact rows, exact re-ranking of a shortlist) costs in
# recall: the same runs with two-stage rows for every template method. Small shortlists (5, 10) as well as the
# service default (50) because these datasets have only 500 / 3576 places.
TS="--two-stage 512:int8,256:int8,128:int8,0:int8 --shortlist 5,10,50"
$B eval $P --dataset "$NORDLAND" --train summer --query winter \
  --seq-len 1 --lambda 1 --gamma 0.5,1.0 --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 \
  $TS --out $OUT/nordland-summer-to-winter-f1-hog128x64-two-stage > /dev/null
$B eval $P --dataset "$NORDLAND" --train summer --query winter \
  --seq-len 5 --lambda 1 --gamma 0.5,1.0 --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 \
  $TS --two-stage-single-frame --out $OUT/nordland-summer-to-winter-f5-hog128x64-two-stage > /dev/null
$B eval $P --dataset "$SYNTH" --train summer,autumn,winter,dusk --query fog \
  --seq-len 1 --lambda 1 --gamma $G --descriptors hog --tolerance 1 --stride 1 \
  $TS --out $OUT/synth-query-fog-f1-two-stage > /dev/null
$B eval $P --dataset "$SYNTH" --train summer,autumn,dusk,fog --query winter \
  --seq-len 3 --lambda 1 --gamma $G --descriptors hog --tolerance 1 --stride 1 \
  $TS --two-stage-single-frame --out $OUT/synth-query-winter-f3-two-stage > /dev/null
# Coarse-to-fine prefix stage (docs/eval/README.md, "Coarse-to-fine").
TSC="--two-stage 512:int8,512:int8:128@358,512:int8:128@1000,512:int8:256@358 --shortlist 50"
$B eval $P --dataset "$NORDLAND" --train summer --query winter \
  --seq-len 1 --lambda 1 --gamma 1.0 --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 \
  $TSC --out $OUT/nordland-summer-to-winter-f1-hog128x64-coarse > /dev/null
$B eval $P --dataset "$NORDLAND" --train summer --query winter \
  --seq-len 5 --lambda 1 --gamma 1.0 --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 \
  $TSC --two-stage-single-frame --out $OUT/nordland-summer-to-winter-f5-hog128x64-coarse > /dev/null
# Recognition quality (issue 7): every run has the 'service' row (the defaults of placerec serve, by
# the service's code) and, unless --no-study, the study of weightings, centering and scoring. HOG is
# 128x64 everywhere, the service's default, so every row compares the same descriptor.
Q="--descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 --lambda 1"
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 1 --gamma 1.0 $Q \
  --out $OUT/quality-nordland-f1 > /dev/null
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 5 --gamma 1.0 $Q \
  --out $OUT/quality-nordland-f5 > /dev/null
for query in fog dusk; do
  train=$(echo summer,autumn,winter,dusk,fog | tr ',' '\n' | grep -vx "$query" | paste -sd,)
  for f in 1 3; do
    $B eval --dataset "$SYNTH" --train "$train" --query $query --seq-len $f --gamma 0.5,0.7,0.9 $Q \
      --out $OUT/quality-synth-$query-f$f > /dev/null
  done
done
# What CLAHE does to the whole pipeline (docs/eval/README.md, "Pre-normalisation"): the six quality
# protocols without the study, once as the defaults and once with pre-normalisation off for the run's
# descriptors and the service row alike. Written to /tmp (not committed); the table is in the README.
for variant in clahe none; do
  V=""
  [ "$variant" = none ] && V="--prenormalise none --service-set descriptor.prenormalise=none"
  A="$Q --no-study $V"
  $B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 1 --gamma 1.0 $A --out /tmp/ab/nordland-f1-$variant > /dev/null
  $B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 5 --gamma 1.0 $A --out /tmp/ab/nordland-f5-$variant > /dev/null
  for query in fog dusk; do
    train=$(echo summer,autumn,winter,dusk,fog | tr ',' '\n' | grep -vx "$query" | paste -sd,)
    for f in 1 3; do
      $B eval --dataset "$SYNTH" --train "$train" --query $query --seq-len $f --gamma 0.5,0.7,0.9 $A \
        --out /tmp/ab/synth-$query-f$f-$variant > /dev/null
    done
  done
done
# Second stage, HALGE (issue 9; docs/eval/README.md, "Second stage: HALGE re-ranking"). The synthetic
# dataset must come from a placerec synth that writes landmarks.json (this version): the pixels are the
# same as before, the boxes are new.
H="--descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 --lambda 1 --no-study --seqslam-reference none --rerank halge"
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 1 --gamma 1.0 $H --out $OUT/halge-nordland-f1 > /dev/null
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 5 --gamma 1.0 $H --out $OUT/halge-nordland-f5 > /dev/null
for query in fog dusk; do
  train=$(echo summer,autumn,winter,dusk,fog | tr ',' '\n' | grep -vx "$query" | paste -sd,)
  for f in 1 3; do
    $B eval --dataset "$SYNTH" --train "$train" --query $query --seq-len $f --gamma 0.5 $H \
      --out $OUT/halge-synth-$query-f$f > /dev/null
  done
done
# Second stage, hierarchical (issue 9; "Second stage: the hierarchical semantic re-ranker"): the same
# protocols with --rerank hierarchical; the synthetic label maps come from placerec synth's labels/.
HH="--descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 --lambda 1 --no-study --seqslam-reference none --rerank hierarchical"
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 1 --gamma 1.0 $HH --out $OUT/hierarchical-nordland-f1 > /dev/null
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 5 --gamma 1.0 $HH --out $OUT/hierarchical-nordland-f5 > /dev/null
for query in fog dusk; do
  train=$(echo summer,autumn,winter,dusk,fog | tr ',' '\n' | grep -vx "$query" | paste -sd,)
  for f in 1 3; do
    $B eval --dataset "$SYNTH" --train "$train" --query $query --seq-len $f --gamma 0.5 $HH \
      --out $OUT/hierarchical-synth-$query-f$f > /dev/null
  done
done

# FOMP (issue 10): panoramas with depth, both directions of travel; train on two forward
# traversals, query the same direction (autumn), the opposite one (autumn-reverse) and an unseen
# lighting condition (dusk). Only the FOMP rows matter here: the LORS rows run on whole panoramas.
PANO=${PANO:-/tmp/pano300}
rm -rf "$PANO"
$B synth --out "$PANO" --places 300 --conditions summer,winter,autumn,dusk --panorama --depth --seed 1
for q in autumn:fomp-same autumn-reverse:fomp-opposite dusk:fomp-unseen-dusk; do
  $B eval --dataset "$PANO" --train summer,winter --query "${q%%:*}" --gamma 1.0 \
    --seqslam-reference none --no-study --fomp --out "$OUT/${q#*:}" > /dev/null
done
$B eval --dataset "$PANO" --train summer,winter --query autumn-reverse --gamma 1.0 \
  --seqslam-reference none --no-study --fomp --fomp-modalities hog,gist,lbp,depth-hog \
  --out "$OUT/fomp-opposite-4-modalities" > /dev/null
$B eval --dataset "$PANO" --train summer,winter --query autumn-reverse --gamma 1.0 \
  --seqslam-reference none --no-study --fomp --fomp-targets conditions \
  --out "$OUT/fomp-opposite-condition-targets" > /dev/null

# Exact rows in int8 (issue 12): every template method scored on its rows as int8 storage reads
# them back (each frame on its own scale), against the same run in f32.
for r in f32 int8; do
  $B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 1 --lambda 1 --gamma 0.5,1.0 \
    --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 --no-study \
    --two-stage 512:int8,512:int8:128@358 --shortlist 50 --exact-rows $r \
    --out $OUT/exact-rows/nordland-f1-$r > /dev/null
  $B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 5 --lambda 1 --gamma 1.0 \
    --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 --no-study \
    --two-stage 512:int8:128@358 --shortlist 50 --two-stage-single-frame --exact-rows $r \
    --out $OUT/exact-rows/nordland-f5-$r > /dev/null
  $B eval --dataset "$SYNTH" --train summer,autumn,winter,dusk --query fog --seq-len 1 --lambda 1 \
    --gamma $G --descriptors hog --tolerance 1 --stride 1 --no-study \
    --two-stage 512:int8 --shortlist 5,50 --exact-rows $r --out $OUT/exact-rows/synth-fog-f1-$r > /dev/null
  $B eval --dataset "$SYNTH" --train summer,autumn,dusk,fog --query winter --seq-len 3 --lambda 1 \
    --gamma $G --descriptors hog --tolerance 1 --stride 1 --no-study \
    --two-stage 512:int8 --shortlist 5,50 --two-stage-single-frame --exact-rows $r \
    --out $OUT/exact-rows/synth-winter-f3-$r > /dev/null
done
(cd $OUT/exact-rows && python3 compare.py nordland-f1 nordland-f5 synth-fog-f1 synth-winter-f3 > compare.md)

# Stored int8 rows (issue 12): the service row with index.exact_rows f32 and int8 (README, "Stored int8
# rows: the service row"); its figures are read from each results.json's service method row.
for r in f32 int8; do
  for f in 1 5; do
    $B eval --dataset "$NORDLAND" --train summer --query winter --seq-len $f --lambda 1 --gamma 1.0 \
      --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 --no-study \
      --service-set index.exact_rows=$r --out /tmp/ev/nordland-f$f-$r > /dev/null
  done
  for q in fog dusk; do
    train=$(echo summer,autumn,winter,dusk,fog | tr , '\n' | grep -vx $q | paste -sd,)
    $B eval --dataset "$SYNTH" --train $train --query $q --seq-len 1 --lambda 1 --gamma 1.0 \
      --descriptors hog --tolerance 1 --stride 1 --no-study \
      --service-set index.exact_rows=$r --out /tmp/ev/synth-$q-$r > /dev/null
  done
done

# Luma-only decode (issue 12): JPEG q90 copies of both sets, each run decoded in colour and as the
# service decodes gray-only queries (--gray-decode). Needs a Python with opencv-python-headless.
PY=${PY:-/tmp/cvref/bin/python}
$PY $OUT/gray-decode/to_jpeg.py "$NORDLAND" /tmp/nordland-jpg 90 > /dev/null
$PY $OUT/gray-decode/to_jpeg.py "$SYNTH" /tmp/synth500-jpg 90 > /dev/null
for mode in colour gray; do
  D=""; [ $mode = gray ] && D="--gray-decode"
  for f in 1 5; do
    $B eval --dataset /tmp/nordland-jpg --train summer --query winter --seq-len $f --lambda 1 --gamma 0.5,1.0 \
      --descriptors hog --tolerance 1 --stride 1 --no-study $D --out $OUT/gray-decode/nordland-f$f-$mode > /dev/null
  done
  $B eval --dataset /tmp/synth500-jpg --train summer,autumn,winter,dusk --query fog --seq-len 1 --lambda 1 \
    --gamma 0.5,0.9,1.0 --descriptors hog --tolerance 1 --stride 1 --no-study $D \
    --out $OUT/gray-decode/synth-fog-f1-$mode > /dev/null
  $B eval --dataset /tmp/synth500-jpg --train summer,autumn,winter,fog --query dusk --seq-len 1 --lambda 1 \
    --gamma 0.5,0.9,1.0 --descriptors hog --tolerance 1 --stride 1 --no-study $D \
    --out $OUT/gray-decode/synth-dusk-f1-$mode > /dev/null
done
(cd $OUT/gray-decode && python3 compare.py nordland-f1 nordland-f5 synth-fog-f1 synth-dusk-f1 > compare.md)

# Principal directions for the compact stage (issue 12): the service row with index.compact_basis=principal,
# against the exact scan and the random basis; on the synthetic set the coarse path is forced (100 of 500
# places passed on). SYNTH10K: placerec synth --out /tmp/synth10k --places 10000
#   --conditions summer,winter,dusk,fog --size 160x120 --seed 1 (each of its runs takes 10-16 minutes).
PCA="--service-set index.compact_basis=principal"
# principal is the service default since it is kept across builds; the random basis needs naming.
RANDOM="--service-set index.compact_basis=random"
LEAN="--service-set index.exact_rows=int8 --service-set index.compact_coarse_bits=4"
FORCE="--service-set index.compact_min_templates=100 --service-set index.compact_coarse_shortlist=100"
EXACT="--service-set index.compact_min_templates=1000000000"
for q in fog dusk; do
  train=$(echo summer,winter,dusk,fog | tr , '\n' | grep -vx $q | paste -sd,)
  for set in "exact:$EXACT" "random:$RANDOM" "principal:$PCA" "principal4:$PCA --service-set index.compact_coarse_bits=4" \
      "principal-lean:$PCA $LEAN" "principal256-lean:$PCA $LEAN --service-set index.compact_projection_dim=256"; do
    $B eval --dataset "$SYNTH" --train $train --query $q --seq-len 1 --descriptors hog --tolerance 1 --stride 1 \
      --no-study $FORCE ${set#*:} --out /tmp/ev/pca-synth-$q-${set%%:*} > /dev/null
  done
done
for f in 1 5; do
  for set in "exact:$EXACT" "random:$RANDOM" "principal-lean:$PCA $LEAN" \
      "principal256-lean:$PCA $LEAN --service-set index.compact_projection_dim=256"; do
    $B eval --dataset "$NORDLAND" --train summer --query winter --seq-len $f --lambda 1 --gamma 1.0 \
      --descriptors hog --hog-size 128x64 --tolerance 1 --stride 1 --no-study ${set#*:} \
      --out /tmp/ev/pca-nordland-f$f-${set%%:*} > /dev/null
  done
done
# Nordland-tiny, f = 1, 50 places passed on: add --service-set index.compact_coarse_shortlist=50.
SYNTH10K=${SYNTH10K:-/tmp/synth10k}
for set in "exact:$EXACT" "random:$RANDOM" "principal:$PCA"; do
  $B eval --dataset "$SYNTH10K" --train summer,winter,dusk --query fog --seq-len 1 --gamma 1.0 --descriptors hog \
    --tolerance 1 --stride 1 --no-study ${set#*:} --out /tmp/ev/pca-synth10k-fog-${set%%:*} > /dev/null
done
# The service default, principal against random (docs/eval/README.md, "Kept across builds, and the service default").
for f in 1 5; do
  for set in "principal:" "random:$RANDOM"; do
    $B eval --dataset "$NORDLAND" --train summer --query winter --seq-len $f --lambda 1 --gamma 1.0 --descriptors hog \
      --hog-size 128x64 --tolerance 1 --stride 1 --no-study ${set#*:} --out /tmp/ev/default-nordland-f$f-${set%%:*} > /dev/null
  done
done

# DCT-scaled gray decode (issue 12): enlarged JPEG copies (camera-sized frames), each decoded to 128x64 as the
# service decodes a query, by the binary of commit a9141bd (zune-jpeg; build it into $B_ZUNE) and by this one.
if [ -n "${B_ZUNE:-}" ]; then
  $PY $OUT/gray-decode/to_jpeg.py "$NORDLAND" /tmp/nordland-jpg-x10 90 10 > /dev/null
  $PY $OUT/gray-decode/to_jpeg.py "$SYNTH" /tmp/synth500-jpg-x4 90 4 > /dev/null
  for pair in "zune:$B_ZUNE" "libjpeg:$B"; do
    name=${pair%%:*}; bin=${pair#*:}
    $bin eval --dataset /tmp/synth500-jpg-x4 --train summer,autumn,winter,dusk --query fog --seq-len 1 --lambda 1 \
      --gamma 0.5,0.9,1.0 --descriptors hog --tolerance 1 --stride 1 --no-study --gray-decode --size 128x64 \
      --out $OUT/dct-decode/synth-fog-$name > /dev/null
    $bin eval --dataset /tmp/synth500-jpg-x4 --train summer,autumn,winter,fog --query dusk --seq-len 1 --lambda 1 \
      --gamma 0.5,0.9,1.0 --descriptors hog --tolerance 1 --stride 1 --no-study --gray-decode --size 128x64 \
      --out $OUT/dct-decode/synth-dusk-$name > /dev/null
    $bin eval --dataset /tmp/nordland-jpg-x10 --train summer --query winter --seq-len 1 --lambda 1 --gamma 0.5,1.0 \
      --descriptors hog --tolerance 1 --stride 1 --no-study --gray-decode --size 128x64 \
      --out $OUT/dct-decode/nordland-f1-$name > /dev/null
  done
  (cd $OUT/dct-decode && python3 ../gray-decode/compare.py --pair zune libjpeg synth-fog synth-dusk nordland-f1 > compare.md)
fi
# Open set (docs/eval/README.md, "Queries from places the map does not hold"): every service row
# carries it; these runs skip the study. Table: python3 docs/eval/open_set_table.py docs/eval/open-set-*/results.json
# Their results.md also give the transfer check ("The map's own transfer check"); the labelled-queries
# simulation there reads the quality-synth-* runs: docs/eval/labelled_queries_sim.py (needs numpy).
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 1 --gamma 1.0 $Q --no-study \
  --out $OUT/open-set-nordland-f1 > /dev/null
$B eval --dataset "$NORDLAND" --train summer --query winter --seq-len 5 --gamma 1.0 $Q --no-study \
  --out $OUT/open-set-nordland-f5 > /dev/null
for query in fog dusk; do
  train=$(echo summer,autumn,winter,dusk,fog | tr ',' '\n' | grep -vx "$query" | paste -sd,)
  for f in 1 3; do
    $B eval --dataset "$SYNTH" --train "$train" --query $query --seq-len $f --gamma 0.9 $Q --no-study \
      --out $OUT/open-set-synth-$query-f$f > /dev/null
  done
done
