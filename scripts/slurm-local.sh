#!/usr/bin/env bash
# A single-node Slurm cluster on this machine, for the tests of the cluster scripts
# (scripts/test-slurm.sh): munged, slurmctld and slurmd from the distribution's packages,
# on loopback, with no cgroups (proctrack/linuxproc, task/none) so that it runs in a
# container. Needs root (CI runs as root).
#
#   eval "$(scripts/slurm-local.sh up DIR)"   # installs what is missing, starts, exports SLURM_CONF
#   sbatch ...; squeue ...
#   scripts/slurm-local.sh down DIR
#
# Everything it writes (config, state, logs) is under DIR; the daemons' pids too, so `down`
# stops only what `up` started.
set -euo pipefail
cmd="${1:?usage: slurm-local.sh up|down DIR}"
dir="$(mkdir -p "${2:?usage: slurm-local.sh up|down DIR}" && cd "$2" && pwd)"

stop() {
    for d in slurmd slurmctld munged; do
        if [[ -s "$dir/$d.pid" ]]; then
            local pid
            pid="$(cat "$dir/$d.pid")"
            kill "$pid" 2>/dev/null || true
            # Gone before its files are removed (ten seconds at most).
            for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
            rm -f "$dir/$d.pid"
        fi
    done
}

case "$cmd" in
down)
    stop
    exit 0
    ;;
up) ;;
*)
    echo "slurm-local.sh: unknown command $cmd (up|down)" >&2
    exit 2
    ;;
esac

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null || ! command -v mpirun >/dev/null; then
    {
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq munge slurm-wlm openmpi-bin libopenmpi-dev
    } >"$dir/apt.log" 2>&1 || { cat "$dir/apt.log" >&2; exit 1; }
fi

mkdir -p "$dir/state" "$dir/spool" "$dir/munge"
# munge's key comes with the package; a socket of our own keeps a system munged apart.
key=/etc/munge/munge.key
[[ -s "$key" ]] || { mkdir -p /etc/munge; dd if=/dev/urandom of="$key" bs=1 count=128 status=none; }
chmod 600 "$key"
socket="$dir/munge/munge.socket"
munged --force --key-file="$key" --socket="$socket" --pid-file="$dir/munged.pid" \
    --log-file="$dir/munged.log" --seed-file="$dir/munge/seed"

# The node as slurmd sees it (CPUs, sockets, memory), named by this host.
node="$(slurmd -C | head -1 | sed "s/^NodeName=[^ ]*/NodeName=$(hostname -s) NodeAddr=127.0.0.1/; s/ UpTime.*//")"
cat >"$dir/slurm.conf" <<EOF
ClusterName=mbflocal
SlurmctldHost=$(hostname -s)(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$socket
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
$node State=UNKNOWN
PartitionName=local Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$dir/slurm.conf"
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
# Wait (at most a minute) for the node to take jobs.
for _ in $(seq 60); do
    if sinfo -h -o %t 2>/dev/null | grep -qE '^(idle|mix|alloc)'; then
        echo "export SLURM_CONF=$SLURM_CONF"
        exit 0
    fi
    sleep 1
done
echo "slurm-local.sh: the node did not come up; logs in $dir" >&2
sinfo >&2 || true
tail -n 20 "$dir/slurmctld.log" "$dir/slurmd.log" >&2 || true
stop
exit 1
