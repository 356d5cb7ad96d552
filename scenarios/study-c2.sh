#!/usr/bin/env bash
# The worked study of docs/numerics.md: P(Φ(T) < 0.01) against the cooling rate c2, from 1e-4 to
# 1e-1, for the paper's star and circle (INIT1, c1 = 0.5), each cell run until the noise
# has fallen to c1·e^-5 (T = 5/c2), at dt = 0.005 with every cell rerun at dt/2 (the
# step-size check's columns of sweep.csv). Writes study-c2/sweep.csv and
# study-c2/sweep_plot.*. The star's three slowest coolings, where the check at dt = 0.005
# moved the answer, run again at dt = 0.0025 with their own check into
# study-c2/finer/sweep.csv. Rerun with --resume after an interruption. About 10 to 20 minutes
# on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo run --release -- sweep --preset paper-star --graph star,circle --c2 1e-4..1e-1:log:13 \
    --horizon-c2 5 --dt 0.005 --dt-check --paths 500 --out study-c2 --format png --width 800 --height 500 "$@"
cargo run --release -- sweep --preset paper-star --graph star --c2 1e-4,1.77827941004e-4,3.16227766017e-4 \
    --horizon-c2 5 --dt 0.0025 --dt-check --paths 500 --out study-c2/finer --format png --width 800 --height 500 "$@"
