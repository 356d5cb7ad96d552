#!/usr/bin/env bash
# The scheme study of docs/numerics.md: P(Φ(T) < 0.1 / 0.01 / 0.001) for the paper's star and
# circle (INIT1, c1 = 0.5, c2 = 0.001, T = 5000) against the time-stepping scheme and the
# step, 4000 paths per cell:
#   study-schemes/coarse   every scheme at dt 0.05, 0.025, 0.01;
#   study-schemes/fine     Euler–Maruyama and noise averaging at dt 0.005, 0.0025;
#   study-schemes/finest   both at dt 0.00125 on the star;
#   study-schemes/tree8, study-schemes/star-c2   the same two schemes on a random tree of
#                          8 agents (random targets, a(0) uniform in a box of half-width
#                          2, 2000 paths) and on the star cooled three times faster
#                          (c2 = 0.003, T = 5/c2), at dt 0.05, 0.025, 0.005, 0.0025;
#   study-schemes/ts-*     the star's run directories (timeseries.csv: the fraction of
#                          paths below each ε at every checkpoint) for em at 0.0025,
#                          em at 0.05 and lm at 0.05;
# then study-schemes/table.md and study-schemes/timeseries.md, the tables of docs/numerics.md. Rerun
# with --resume after an interruption (the sweeps continue; the three runs rerun).
# About 30 minutes on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release
ens=target/release/ensemble
common=(--preset paper-star --paths 4000 --checkpoints 100)
$ens sweep "${common[@]}" --graph star,circle --scheme em,lm,heun,lm-heun --dt 0.05,0.025,0.01 --out study-schemes/coarse "$@"
$ens sweep "${common[@]}" --graph star,circle --scheme em,lm --dt 0.005,0.0025 --out study-schemes/fine "$@"
$ens sweep "${common[@]}" --graph star --scheme em,lm --dt 0.00125 --out study-schemes/finest "$@"
$ens sweep --preset paper-star --graph tree --agents 8 --targets random --init box:2 --paths 2000 --checkpoints 100 \
    --scheme em,lm --dt 0.05,0.025,0.005,0.0025 --out study-schemes/tree8 "$@"
$ens sweep "${common[@]}" --graph star --c2 0.003 --horizon-c2 5 --scheme em,lm --dt 0.05,0.025,0.005,0.0025 \
    --out study-schemes/star-c2 "$@"
for run in em:0.0025 em:0.05 lm:0.05; do
    $ens run "${common[@]}" --scheme "${run%:*}" --dt "${run#*:}" --quiet --out "study-schemes/ts-${run%:*}-${run#*:}" > /dev/null
done

# One row per graph, c2, scheme and dt: P(Φ(T) < ε) for each ε, the 95% interval for 0.01.
{
    echo "| graph | c2 | scheme | dt | steps/path | P(Φ<0.1) | P(Φ<0.01) [95%] | P(Φ<0.001) |"
    echo "|---|---|---|---|---|---|---|---|"
    awk -F, '
        FNR == 1 { for (i = 1; i <= NF; i++) col[$i] = i; next }
        {
            key = $col["graph"] " | " $col["c2"] " | " $col["scheme"] " | " $col["dt"] " | " sprintf("%.0f", $col["t_end"] / $col["dt"])
            if (!(key in seen)) { seen[key] = 1; order[++n] = key }
            p = sprintf("%.3f", $col["probability"])
            if ($col["eps"] == 0.01) p = p sprintf(" [%.3f, %.3f]", $col["wilson95_lo"], $col["wilson95_hi"])
            cells[key] = cells[key] " | " p
        }
        END { for (k = 1; k <= n; k++) print "| " order[k] cells[order[k]] " |" }' \
        study-schemes/{coarse,fine,finest,tree8,star-c2}/sweep.csv | sort -t'|' -k2,2 -k3,3 -k4,4 -s
} > study-schemes/table.md

# The star over time: fraction of paths with Φ < 0.1 and median Φ at chosen checkpoints.
{
    echo "| t | em 0.0025: P(Φ<0.1), median Φ | em 0.05 | lm 0.05 |"
    echo "|---|---|---|---|"
    awk -F, '
        FNR == 1 { file++; for (i = 1; i <= NF; i++) col[$i] = i; next }
        $1 == 500 || $1 == 1000 || $1 == 1500 || $1 == 2000 || $1 == 3000 || $1 == 5000 {
            v[$1, file] = sprintf("%.3f, %.4f", $col["frac_below_0.1"], $col["q50"]); t[$1] = 1
        }
        END { for (x = 500; x <= 5000; x += 500) if (x in t) print "| " x " | " v[x, 1] " | " v[x, 2] " | " v[x, 3] " |" }' \
        study-schemes/ts-em-0.0025/timeseries.csv study-schemes/ts-em-0.05/timeseries.csv study-schemes/ts-lm-0.05/timeseries.csv
} > study-schemes/timeseries.md
cat study-schemes/table.md study-schemes/timeseries.md
