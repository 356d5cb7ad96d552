#!/usr/bin/env bash
# The real-GPU check, prepared for a machine with a GPU but no Rust toolchain (such as
# one lent for a few minutes): the GPU-against-CPU agreement tests on the hardware, a
# distribution check against the f64 reference, the throughput bench on workload P and
# on a workload sized for a large GPU, and the main job on the GPU and on the CPU.
#
#   benches/device_check.sh prepare     # where cargo is: build, strip and pack into .device/
#   benches/device_check.sh run [OUT]   # on the GPU machine, in a copy of this repository
#                                       # with .device/ beside it; logs go to OUT
#                                       # (default: $OUT, else out/device-check)
#
# `prepare` builds the `ensemble` binary, the GPU test binaries (tests/gpu_agreement.rs,
# tests/gpu_philox.rs) and the throughput bench in release mode, strips and gzips them
# into .device/bin (git-ignored, about 14 MB), and downloads Debian's Vulkan loader
# (libvulkan1) into .device/gl for a machine that has a GPU driver but no loader.
# `run` unpacks them, installs the loader only where `ldconfig` finds none (as root),
# points the loader at NVIDIA's driver where that is installed and nothing else was
# chosen, and runs every step under a time limit, going on after a failed step; it
# writes at most 8 files (a step's log each and summary.txt, which lists every step's
# exit status) and exits 1 if any step failed. The steps' limits add up to 570 s (a
# device command may run 600 s). FORMATION_ADAPTER (a part of the adapter's name) picks
# the adapter for every step (`--adapter` of `ensemble`); FE_QUICK=1 shrinks every workload (and
# triples the limits) for a dry run on a software adapter (lavapipe).
set -euo pipefail
cd "$(dirname "$0")/.."
dir=.device

prepare() {
    command -v python3 > /dev/null || { echo "$0: prepare needs python3 (to read cargo's JSON)" >&2; exit 2; }
    rm -rf "$dir/bin" && mkdir -p "$dir/bin" "$dir/gl"
    # Each artifact's executable from cargo's JSON messages, by target name.
    local json
    json=$(mktemp)
    cargo build --release --bin ensemble --message-format=json > "$json"
    cargo test --release --no-run --test gpu_agreement --test gpu_philox --message-format=json >> "$json"
    cargo bench --no-run --bench throughput --message-format=json >> "$json"
    python3 - "$json" "$dir/bin" << 'EOF'
import json, shutil, subprocess, sys
want = {"ensemble", "gpu_agreement", "gpu_philox", "throughput"}
found = {}
for line in open(sys.argv[1]):
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] in want:
        found[m["target"]["name"]] = m["executable"]
missing = want - found.keys()
if missing:
    sys.exit(f"cargo built no executable for {sorted(missing)}")
for name, exe in sorted(found.items()):
    dest = f"{sys.argv[2]}/{name}"
    shutil.copy(exe, dest)
    subprocess.run(["strip", dest], check=True)
    subprocess.run(["gzip", "-9", "-f", dest], check=True)
EOF
    rm -f "$json"
    # The loader, as the device notes fetch it: amd64 whatever this machine is.
    local lists=/tmp/device-check-apt
    mkdir -p "$lists/partial"
    local o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=$lists)
    apt-get "${o[@]}" update -qq
    rm -f "$dir"/gl/*.deb
    (cd "$dir/gl" && apt-get "${o[@]}" download -qq libvulkan1)
    # The build: its commit, marked where the working tree had changes.
    { git log -1 --format='%h %cs %s' | tr '\n' ' '; git diff --quiet HEAD && echo || echo '(with uncommitted changes)'; } > "$dir/BUILD"
    du -sh "$dir"
    echo "carry $dir and run: benches/device_check.sh run \$OUT"
}

run_all() {
    local out=${1:-${OUT:-out/device-check}}
    mkdir -p "$out"
    out=$(cd "$out" && pwd)
    [ -d "$dir/bin" ] || { echo "$0: no $dir/bin: run '$0 prepare' where cargo is, and carry $dir" >&2; exit 2; }
    # grep reads all of ldconfig's output (-q could stop it early, and pipefail would
    # then count ldconfig's SIGPIPE as no loader).
    if ! ldconfig -p | grep 'libvulkan\.so\.1' > /dev/null; then
        [ "$(id -u)" = 0 ] || { echo "$0: no Vulkan loader, and installing $dir/gl needs root" >&2; exit 2; }
        for f in "$dir"/gl/*.deb; do dpkg -x "$f" /; done
        ldconfig
    fi
    local icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    if [ -z "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}" ] && [ -f "$icd" ]; then
        export VK_DRIVER_FILES=$icd
    fi
    local bin
    bin=$(mktemp -d)
    for f in "$dir"/bin/*.gz; do
        gunzip -c "$f" > "$bin/$(basename "$f" .gz)"
        chmod +x "$bin/$(basename "$f" .gz)"
    done
    local e=$bin/ensemble
    local quick=${FE_QUICK:-0} ad=()
    [ -n "${FORMATION_ADAPTER:-}" ] && ad=(--adapter "$FORMATION_ADAPTER")
    # Workloads: the issue's workload P, one sized for a large GPU, and the main job.
    local big=(--paths 1000000 --steps 200 --reps 2) main=(--paths 10000 --graph circle)
    # Each step's time limit is sized for the lent machine (16 cores, a datacenter GPU),
    # all of them together under the device tool's 10 minutes a command.
    local ver=(--paths 4000 --dt 0.05) p=(--reps 3) slow=1
    if [ "$quick" = 1 ]; then
        slow=3
        p=(--steps 200 --reps 1)
        big=(--paths 20000 --steps 50 --reps 1)
        main=(--paths 2000 --graph circle --t-end 25)
        ver=(--paths 400 --dt 0.05 --t-end 250)
    fi
    local summary=$out/summary.txt failed=0
    {
        echo "device check of $(cat "$dir/BUILD" 2> /dev/null || echo 'an unknown build'), $(date -u +%FT%TZ)"
        echo "machine: $(grep -m1 '^model name' /proc/cpuinfo | cut -d: -f2-) ($(nproc) CPUs)"
        command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | sed 's/^/gpu: /'
        [ "$quick" = 1 ] && echo "FE_QUICK=1: every workload shrunk (a dry run)"
    } > "$summary" || true
    # step NAME LIMIT_S CMD...: runs CMD into NAME.log under a time limit, notes its status.
    step() {
        local name=$1 limit=$2
        shift 2
        local t0 rc=0
        t0=$(date +%s.%N)
        timeout $((limit * slow)) "$@" > "$out/$name.log" 2>&1 || rc=$?
        local wall
        wall=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { print b - a }')
        [ "$rc" = 0 ] || failed=1
        [ "$rc" = 124 ] && echo "(stopped at its limit of $((limit * slow)) s)" >> "$out/$name.log"
        printf '%-12s exit %3d  %8.1f s  %s\n' "$name" "$rc" "$wall" "$*" | sed "s#$bin/##g" >> "$summary"
    }
    step adapters 30 "$e" adapters
    # The agreement tests need an adapter here, never a silent skip.
    step agreement 150 env FORMATION_REQUIRE_GPU=1 bash -c "'$bin/gpu_philox'; r=\$?; '$bin/gpu_agreement' || r=1; exit \$r"
    step verify 60 "$e" verify --backend gpu "${ad[@]}" --mode distribution "${ver[@]}"
    step bench-p 60 "$bin/throughput" "${p[@]}"
    step bench-big 90 "$bin/throughput" "${big[@]}"
    # The main job on the GPU, then on all the CPU's cores. Across backends the paths see
    # the same noise but not the same arithmetic, so they agree in distribution (the
    # verify step checks that): their wall times and probabilities go into the summary.
    step main-gpu 90 "$e" "${main[@]}" --backend gpu "${ad[@]}"
    step main-cpu 90 "$e" "${main[@]}" --backend cpu
    for b in gpu cpu; do
        echo "main job, $b:"
        grep -E '^paths:' "$out/main-$b.log" | sed 's/^/  /'
        grep -E '^  ε =' "$out/main-$b.log" | cut -d';' -f1
    done >> "$summary" || true
    rm -rf "$bin"
    cat "$summary"
    return "$failed"
}

case "${1:-}" in
    prepare) prepare ;;
    run) run_all "${2:-}" ;;
    *)
        echo "usage: $0 prepare | $0 run [OUT]" >&2
        exit 2
        ;;
esac
