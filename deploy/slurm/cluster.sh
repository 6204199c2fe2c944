#!/usr/bin/env bash
# A one-node Slurm cluster on this host, for the tests (tests/tests/slurm.rs) and for trying
# `fairgne experiment --slurm` / `fairgne train --slurm` without a site cluster:
#
#   deploy/slurm/cluster.sh install     apt-get install slurm-wlm munge (root), if missing
#   deploy/slurm/cluster.sh up DIR      start munged, slurmctld and slurmd with all state in DIR
#                                       (DIR/env: `source` it for SLURM_CONF), wait until idle
#   deploy/slurm/cluster.sh down DIR    cancel every job, stop the three daemons, remove DIR
#
# Everything lives in DIR: the config, the munge socket and key, the daemons' state, spool,
# logs and pid files; the ports are picked free, so nothing clashes with a site's own Slurm
# or munge. It runs jobs as root: ProctrackType=proctrack/linuxproc, TaskPlugin=task/none,
# SelectType=select/cons_tres (CR_CPU), one partition `debug` holding this node.
# Exit status: 0, 1 on failure, 3 when Slurm is not installed and apt cannot install it.
set -euo pipefail

die() { echo "slurm-cluster: $*" >&2; exit 1; }

install() {
  if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
     && command -v sbatch >/dev/null; then
    return 0
  fi
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "slurm-cluster: slurm-wlm and munge are not installed, and apt-get cannot install them here (no apt-get, or not root)" >&2
    exit 3
  fi
  echo "slurm-cluster: installing slurm-wlm and munge (apt-get)" >&2
  if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null; }; then
    echo "slurm-cluster: apt-get could not install slurm-wlm and munge" >&2
    exit 3
  fi
}

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])' 2>/dev/null \
    || echo $((20000 + RANDOM % 20000))
}

write_config() {
  local dir=$1 node cpus mem
  node=$(hostname -s)
  cpus=$(nproc)
  mem=$(awk '/MemTotal/ { print int($2 / 1024 * 0.9) }' /proc/meminfo)
  cat >"$dir/slurm.conf" <<CONF
# Written by deploy/slurm/cluster.sh: a one-node test cluster, all state under $dir.
ClusterName=fairgne-test
SlurmctldHost=$node(127.0.0.1)
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$dir/munge/munge.socket
StateSaveLocation=$dir/ctld
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=2
MpiDefault=none
SwitchType=switch/none
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
ReturnToService=2
KillWait=30
MinJobAge=60
InactiveLimit=0
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$node Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
CONF
  echo "export SLURM_CONF=$dir/slurm.conf" >"$dir/env"
}

wait_idle() {
  local dir=$1 i
  for i in $(seq 1 60); do
    if SLURM_CONF=$dir/slurm.conf sinfo -h -o %t 2>/dev/null | grep -qE '^(idle|mix|alloc)'; then
      return 0
    fi
    sleep 1
  done
  echo "slurm-cluster: the node did not come up within 60 s; logs:" >&2
  tail -n 20 "$dir/slurmctld.log" "$dir/slurmd.log" >&2 || true
  return 1
}

up() {
  local dir=$1
  install
  mkdir -p "$dir"/{munge,ctld,spool}
  dir=$(cd "$dir" && pwd)
  chmod 700 "$dir/munge"
  # A key of our own: the host's munge (if any) is left alone.
  dd if=/dev/urandom of="$dir/munge/munge.key" bs=1024 count=1 status=none
  chmod 400 "$dir/munge/munge.key"
  munged --force --key-file="$dir/munge/munge.key" --socket="$dir/munge/munge.socket" \
    --pid-file="$dir/munge/munged.pid" --log-file="$dir/munge/munged.log" \
    --seed-file="$dir/munge/munged.seed" || die "munged did not start"
  write_config "$dir"
  export SLURM_CONF=$dir/slurm.conf
  slurmctld -i || die "slurmctld did not start; see $dir/slurmctld.log"
  slurmd || die "slurmd did not start; see $dir/slurmd.log"
  wait_idle "$dir"
  echo "slurm-cluster: up in $dir (source $dir/env)" >&2
}

stop_pid() {
  local file=$1 pid i
  [ -f "$file" ] || return 0
  pid=$(cat "$file")
  [ -n "$pid" ] && kill -TERM "$pid" 2>/dev/null || return 0
  for i in $(seq 1 100); do
    kill -0 "$pid" 2>/dev/null || return 0
    sleep 0.1
  done
  kill -KILL "$pid" 2>/dev/null || true
}

down() {
  local dir=$1
  [ -d "$dir" ] || return 0
  dir=$(cd "$dir" && pwd)
  if [ -f "$dir/slurm.conf" ]; then
    export SLURM_CONF=$dir/slurm.conf
    scancel --full --quiet --user=root 2>/dev/null || true
    # The jobs' processes end before the daemon that tracks them.
    for _ in $(seq 1 50); do
      [ -z "$(squeue -h -o %i 2>/dev/null)" ] && break
      sleep 0.2
    done
  fi
  stop_pid "$dir/slurmd.pid"
  stop_pid "$dir/slurmctld.pid"
  stop_pid "$dir/munge/munged.pid"
  rm -rf "$dir"
  echo "slurm-cluster: down, $dir removed" >&2
}

case "${1:-}" in
  install) install ;;
  up) [ -n "${2:-}" ] || die "usage: $0 up DIR"; up "$2" ;;
  down) [ -n "${2:-}" ] || die "usage: $0 down DIR"; down "$2" ;;
  *) die "usage: $0 install | up DIR | down DIR" ;;
esac
