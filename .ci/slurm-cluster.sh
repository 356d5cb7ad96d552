#!/usr/bin/env bash
# A one-node Slurm cluster on localhost (munge + slurmctld + slurmd), a real 4-task job
# array with its dependent merge job for a small ensemble, and a check that the merged
# summary equals a single-process run of the same scenario. Stops the daemons at the end.
# Needs root and Debian's slurm-wlm and munge; called by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="$PWD/target/release/ensemble"
# A directory name with a space, "#" and "%", which the #SBATCH lines must quote and escape.
WORK="$(mktemp -d "/tmp/fe slurm #%.XXXXXX")"
HOST="$(hostname -s)"

cleanup() {
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
  pkill -x munged 2>/dev/null || true
}
trap cleanup EXIT

# munge: a key and the daemon.
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
[ -s /etc/munge/munge.key ] || dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
chmod 0400 /etc/munge/munge.key
chown -R root:root /etc/munge /var/lib/munge /var/log/munge /run/munge
chmod 0700 /etc/munge /var/lib/munge /var/log/munge
chmod 0755 /run/munge
pkill -x munged 2>/dev/null || true
munged --force

# slurm: a minimal configuration for one node, no cgroups.
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
CPUS="$(nproc)"
cat > /etc/slurm/slurm.conf <<CONF
ClusterName=fe-ci
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
MpiDefault=none
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$CPUS State=UNKNOWN
PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
rm -f /etc/slurm/cgroup.conf  # the defaults (no cgroup use by the plugins above) work
pkill -x slurmctld 2>/dev/null || true
pkill -x slurmd 2>/dev/null || true
slurmctld -i
slurmd
for _ in $(seq 60); do
  if sinfo -h -o '%T' 2>/dev/null | grep -qE 'idle|mix|alloc'; then break; fi
  sleep 1
done
sinfo

# The ensemble as 4 array tasks plus the merge, and the same ensemble in one process. Its
# graph is a file named relative to the directory the scripts are written from, and the
# scripts are submitted by hand from another directory: the tasks read the same file
# (#SBATCH --chdir). The sweep below is submitted by --submit.
cd "$WORK"
printf '0 1\n1 2\n2 3\n3 4\n4 0\n' > edges.txt
SCEN=(--paths 400 --graph file:edges.txt --init gaussian:0.8 --dt 0.05 --t-end 100 --seed 7)
"$BIN" slurm "${SCEN[@]}" --shards 4 --partition ci --time 00:10:00 --backend cpu --save-paths --out run
(cd / && id="$(sbatch --parsable "$WORK/run/shards.sbatch")" && sbatch --dependency=afterok:"${id%%;*}" "$WORK/run/merge.sbatch")
"$BIN" "${SCEN[@]}" --backend cpu --quiet --save-paths --out "$WORK/single" > /dev/null
for _ in $(seq 180); do
  [ -f "$WORK/run/merged/summary.json" ] && [ -z "$(squeue -h 2>/dev/null)" ] && break
  sleep 1
done
squeue || true
[ -f "$WORK/run/merged/summary.json" ] || { echo "slurm: no merged summary"; tail -n 30 /var/log/slurm/*.log "$WORK"/run/*.log 2>/dev/null; exit 1; }
# The logs landed where the #SBATCH --output lines said, in the odd directory name.
for log in shard-0.log shard-3.log merge.log; do
  [ -f "$WORK/run/$log" ] || { echo "slurm: no $log in $WORK/run"; ls -la "$WORK/run"; exit 1; }
done

python3 - "$WORK/single/summary.json" "$WORK/run/merged/summary.json" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
for j in (a, b):
    j["run"]["wall_s"] = j["run"]["path_steps_per_s"] = 0
    j["backend"]["description"] = ""
if a != b:
    sys.exit("slurm: the merged summary differs from the single-process run")
print("slurm: 4 array tasks + merge == one process (%d paths)" % a["run"]["paths_completed"])
PY
cmp "$WORK/single/timeseries.csv" "$WORK/run/merged/timeseries.csv"
cmp "$WORK/single/stats.json" "$WORK/run/merged/stats.json"
cmp "$WORK/single/paths.csv" "$WORK/run/merged/paths.csv"

# A sweep (4 cells) as 2 array tasks plus the merge, against the same sweep in one process.
SWEEP=(--graph star,circle --c2 0.02,0.05 --horizon-c2 3 --dt 0.05 --paths 64 --init gaussian:0.6)
"$BIN" slurm --shards 2 --partition ci --time 0-00:10 --backend cpu --save-paths --out "$WORK/sweep" --submit sweep "${SWEEP[@]}"
"$BIN" sweep "${SWEEP[@]}" --backend cpu --save-paths --quiet --out "$WORK/sweep-single" > /dev/null
for _ in $(seq 180); do
  [ -f "$WORK/sweep/merged/sweep.csv" ] && [ -z "$(squeue -h 2>/dev/null)" ] && break
  sleep 1
done
[ -f "$WORK/sweep/merged/sweep.csv" ] || { echo "slurm: no merged sweep"; tail -n 30 /var/log/slurm/*.log "$WORK"/sweep/*.log 2>/dev/null; exit 1; }
# Equal but for the last column, the wall time of each cell.
cmp <(sed 's/,[^,]*$//' "$WORK/sweep-single/sweep.csv") <(sed 's/,[^,]*$//' "$WORK/sweep/merged/sweep.csv")
# Each cell's paths (--save-paths), written by its task and copied by the merge.
for k in 0 1 2 3; do cmp "$WORK/sweep-single/paths-cell-$k.csv" "$WORK/sweep/merged/paths-cell-$k.csv"; done
echo "slurm: 2 sweep array tasks + merge == one process ($(($(wc -l < "$WORK/sweep/merged/sweep.csv") - 1)) rows)"
echo "slurm cluster check: ok"
