#!/usr/bin/env bash
# The README's scheme study: P(Φ(T) < 0.1 / 0.01 / 0.001) for the paper's star and
# circle (INIT1, c1 = 0.5, c2 = 0.001, T = 5000) against the time-stepping scheme and the
# step, 4000 paths per cell, against Euler–Maruyama at dt 0.005 (the default) and 0.0025
# (the reference answer). Writes study-schemes/coarse/sweep.csv (every scheme at dt
# 0.05, 0.025, 0.01) and study-schemes/fine/sweep.csv (Euler–Maruyama at 0.005, 0.0025);
# rerun with --resume after an interruption. About 12 minutes on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
common=(--preset paper-star --graph star,circle --paths 4000 --checkpoints 100)
cargo run --release -- sweep "${common[@]}" --scheme em,lm,heun,lm-heun --dt 0.05,0.025,0.01 --out study-schemes/coarse "$@"
cargo run --release -- sweep "${common[@]}" --scheme em --dt 0.005,0.0025 --out study-schemes/fine "$@"
# The README's table: one row per graph, scheme and dt, with P(Φ(T) < ε) for each ε and
# the 95% interval for ε = 0.01.
{
    echo "| graph | scheme | dt | steps/path | P(Φ<0.1) | P(Φ<0.01) [95%] | P(Φ<0.001) |"
    echo "|---|---|---|---|---|---|---|"
    awk -F, '
        FNR == 1 { for (i = 1; i <= NF; i++) col[$i] = i; next }
        {
            key = $col["graph"] " | " $col["scheme"] " | " $col["dt"] " | " sprintf("%.0f", $col["t_end"] / $col["dt"])
            if (!(key in seen)) { seen[key] = 1; order[++n] = key }
            p = sprintf("%.3f", $col["probability"])
            if ($col["eps"] == 0.01) p = p sprintf(" [%.3f, %.3f]", $col["wilson95_lo"], $col["wilson95_hi"])
            cells[key] = cells[key] " | " p
        }
        END { for (k = 1; k <= n; k++) print "| " order[k] cells[order[k]] " |" }' \
        study-schemes/coarse/sweep.csv study-schemes/fine/sweep.csv | sort -t'|' -k2,2 -k3,3 -s
} > study-schemes/table.md
cat study-schemes/table.md
