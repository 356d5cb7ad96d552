#!/usr/bin/env bash
# Two builds of `ensemble` run side by side, one thread each, pinned to the first two
# CPUs, so that both see the same machine at the same time (a shared machine's speed
# moves by more than many of the gains measured here, so runs one after the other are
# not comparable). Then the cores are swapped and the pair run again.
#
#   benches/side_by_side.sh REV [ENSEMBLE ARGS...]
#
# REV is a git revision (the baseline) built in a worktree of its own; the other build
# is the working tree's. Without ENSEMBLE ARGS it runs the README's main job
# (`--paths 10000 --graph circle`, a million steps per path) on the CPU backend. Prints
# each run's wall time and whether the two builds printed the same summary. Needs Linux
# (`taskset`) and at least two CPUs; the worktree and its target directory are kept
# under ${SIDE_BY_SIDE_DIR:-/tmp/side-by-side} for the next call (`git worktree remove
# DIR` removes a worktree, `git worktree prune` forgets one whose folder is gone).
set -euo pipefail

if [ $# -lt 1 ]; then
    echo "usage: $0 REV [ENSEMBLE ARGS...]" >&2
    exit 2
fi
rev=$1
shift
args=("$@")
if [ ${#args[@]} -eq 0 ]; then
    args=(--paths 10000 --graph circle --backend cpu)
fi
command -v taskset > /dev/null || { echo "$0: needs taskset (util-linux)" >&2; exit 2; }
[ "$(nproc)" -ge 2 ] || { echo "$0: needs two CPUs" >&2; exit 2; }

root=$(git rev-parse --show-toplevel)
work=${SIDE_BY_SIDE_DIR:-/tmp/side-by-side}
base_sha=$(git -C "$root" rev-parse --verify "$rev^{commit}")
tree=$work/$base_sha
mkdir -p "$work"
if [ ! -d "$tree" ]; then
    git -C "$root" worktree add --detach "$tree" "$base_sha" > /dev/null
fi
echo "building $rev ($base_sha) and the working tree" >&2
(cd "$tree" && CARGO_TARGET_DIR=$work/target-$base_sha cargo build --release --quiet)
(cd "$root" && cargo build --release --quiet)
base_bin=$work/target-$base_sha/release/ensemble
cur_bin=$root/target/release/ensemble

# One run: the binary, the CPU, the label; its stdout (the summary) and stderr to files,
# its wall time to stdout. A failed run prints its stderr and fails.
one() {
    local bin=$1 cpu=$2 label=$3
    local start end
    start=$(date +%s%N)
    if ! RAYON_NUM_THREADS=1 taskset -c "$cpu" "$bin" "${args[@]}" > "$work/$label.out" 2> "$work/$label.err"; then
        echo "$label failed:" >&2
        cat "$work/$label.err" >&2
        return 1
    fi
    end=$(date +%s%N)
    awk -v l="$label" -v ns=$((end - start)) 'BEGIN { printf "%-14s %8.2f s\n", l, ns / 1e9 }'
}

echo "running: ensemble ${args[*]} (RAYON_NUM_THREADS=1 each)" >&2
for pair in "0 1" "1 0"; do
    read -r a b <<< "$pair"
    one "$cur_bin" "$a" "current-cpu$a" &
    cur_pid=$!
    one "$base_bin" "$b" "base-cpu$b" &
    base_pid=$!
    status=0
    wait "$cur_pid" || status=1
    wait "$base_pid" || status=1
    [ "$status" -eq 0 ] || exit 1
done | sort
echo "(base = $rev, $base_sha)"
# The lines that hold results (the scenario, backend and wall-time lines differ in form by build).
same() { grep -v -E "^(scenario:|paths:|backend:|running|note:)" "$1"; }
if diff <(same "$work/current-cpu0.out") <(same "$work/base-cpu1.out") > /dev/null; then
    echo "summaries: the same (scenario, backend and wall-time lines aside)"
else
    echo "summaries: differ (see $work/*.out)"
fi
