#!/usr/bin/env bash
# A single-node Slurm cluster in a temporary directory, for crates/oxemix/tests/slurm.rs:
#   tests/slurm/cluster.sh start DIR   # munged with its own key and socket, slurmctld, slurmd;
#                                      # returns once the node is idle; DIR/slurm.conf is the
#                                      # configuration (export SLURM_CONF=DIR/slurm.conf)
#   tests/slurm/cluster.sh stop DIR    # cancels every job, stops the daemons
# Needs root (the daemons run as root: SlurmUser=root) and Debian's slurm-wlm and munge
# (scripts/setup-system installs them). Nothing outside DIR is written; the ports are free ones.
set -euo pipefail
cmd=$1
T=$2
case "$cmd" in
start)
  mkdir -p "$T/munge" "$T/spool" "$T/state" "$T/log" "$T/run"
  chmod 700 "$T/munge"
  dd if=/dev/urandom of="$T/munge/munge.key" bs=1024 count=1 status=none
  chmod 400 "$T/munge/munge.key"
  munged --key-file="$T/munge/munge.key" --socket="$T/munge/munge.socket" \
    --pid-file="$T/munge/munged.pid" --log-file="$T/munge/munged.log" \
    --seed-file="$T/munge/seed" --force
  free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
  # The node as slurmd sees it (NodeName is `hostname -s`, its CPUs and memory).
  node=$(slurmd -C | head -1)
  cat > "$T/slurm.conf" <<CONF
ClusterName=oxemix-test
SlurmctldHost=$(hostname -s)
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
AuthType=auth/munge
AuthInfo=socket=$T/munge/munge.socket
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$T/state
SlurmdSpoolDir=$T/spool
SlurmctldPidFile=$T/run/slurmctld.pid
SlurmdPidFile=$T/run/slurmd.pid
SlurmctldLogFile=$T/log/slurmctld.log
SlurmdLogFile=$T/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MinJobAge=600
$node State=UNKNOWN
PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
  export SLURM_CONF="$T/slurm.conf"
  slurmctld -f "$T/slurm.conf"
  slurmd -f "$T/slurm.conf"
  for _ in $(seq 1 60); do
    if sinfo -h -o %t 2>/dev/null | grep -qx idle; then exit 0; fi
    sleep 0.5
  done
  echo "cluster.sh: the node did not come up idle; logs in $T/log" >&2
  tail -n 20 "$T/log/"*.log >&2 || true
  exit 1
  ;;
stop)
  export SLURM_CONF="$T/slurm.conf"
  scancel --full --quiet "--user=$(id -un)" 2>/dev/null || true
  for pid in "$T/run/slurmd.pid" "$T/run/slurmctld.pid" "$T/munge/munged.pid"; do
    [ -f "$pid" ] && kill "$(cat "$pid")" 2>/dev/null || true
  done
  ;;
*)
  echo "usage: cluster.sh start|stop DIR" >&2
  exit 2
  ;;
esac
