#!/usr/bin/env bash
# Bring up a one-node SLURM cluster on localhost (Debian bookworm, run as root).
#
#   bash scripts/slurm/up.sh [STATE_DIR]      # default /tmp/spineflow-slurm
#   ... sbatch / snakemake --executor slurm ...
#   bash scripts/slurm/down.sh [STATE_DIR]
#
# Installs slurmctld, slurmd, slurm-client and munge with apt if missing (services are
# not started by apt), writes /etc/slurm/slurm.conf (the plugin's job steps clear every
# SLURM_* variable, so the config must be at the default path; an existing file not
# written by this script is never overwritten), then starts munged, slurmctld and slurmd
# without systemd and records their pids in STATE_DIR/pids for down.sh. Job status goes
# through squeue (no slurmdbd/MariaDB): MinJobAge=1800 s keeps finished jobs visible,
# which snakemake-executor-plugin-slurm needs (MinJobAge >= 3 x
# --slurm-init-seconds-before-status-checks, or it falls back to sacct and hangs), and
# for the whole of a demo cohort run (at 300 s a slow machine's first jobs were gone
# from squeue before the test read their states).
set -euo pipefail
state="${1:-${SPINEFLOW_SLURM_STATE:-/tmp/spineflow-slurm}}"
marker="# written by spineflow scripts/slurm/up.sh"
[ "$(id -u)" -eq 0 ] || { echo "up.sh: run as root" >&2; exit 1; }

if [ -s "$state/pids" ]; then
  echo "up.sh: $state/pids exists: a cluster from this state folder may still run; run down.sh first" >&2
  exit 1
fi
for port in 6817 6818; do   # slurmctld / slurmd default ports
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
    echo "up.sh: port $port is in use: another SLURM daemon runs here; not starting a second one" >&2
    exit 1
  fi
done
mkdir -p "$state"/{spool/ctld,spool/d,log}
: > "$state/pids"

# --- packages ---------------------------------------------------------------------
packages=(slurmctld slurmd slurm-client munge)
missing=()
for package in "${packages[@]}"; do
  dpkg -s "$package" >/dev/null 2>&1 || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  made_policy=""
  if [ ! -e /usr/sbin/policy-rc.d ]; then   # keep apt from starting the daemons itself
    printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d
    chmod 755 /usr/sbin/policy-rc.d
    made_policy=1
  fi
  export DEBIAN_FRONTEND=noninteractive
  apt_start=$SECONDS
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >"$state/log/apt.log" 2>&1 || {
    apt-get update -qq >>"$state/log/apt.log" 2>&1
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >>"$state/log/apt.log" 2>&1
  }
  [ -z "$made_policy" ] || rm -f /usr/sbin/policy-rc.d
  echo "$(date -u +%T) installed ${missing[*]} in $(( SECONDS - apt_start )) s"
fi

# --- configuration ------------------------------------------------------------------
node="$(hostname -s)"
cpus="$(nproc)"
total_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 ))
real_mb=$(( total_mb * 3 / 4 ))
mkdir -p /etc/slurm
if [ -e /etc/slurm/slurm.conf ] && ! grep -qF "$marker" /etc/slurm/slurm.conf; then
  echo "up.sh: /etc/slurm/slurm.conf exists and was not written by this script; not touching it" >&2
  exit 1
fi
cat > /etc/slurm/slurm.conf <<CONF
$marker (state: $state)
ClusterName=spineflow
SlurmctldHost=$node(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$state/spool/ctld
SlurmdSpoolDir=$state/spool/d
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/log/slurmctld.log
SlurmdLogFile=$state/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MinJobAge=1800
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=1
MpiDefault=none
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus Sockets=1 CoresPerSocket=$cpus ThreadsPerCore=1 RealMemory=$real_mb State=UNKNOWN
PartitionName=main Nodes=$node Default=YES MaxTime=INFINITE State=UP
CONF
echo "$state/wrote-conf" > "$state/wrote-conf"

# --- daemons ------------------------------------------------------------------------
wait_for() {  # wait_for SECONDS COMMAND...: poll until COMMAND succeeds
  local limit=$1; shift
  for _ in $(seq $(( limit * 5 ))); do "$@" >/dev/null 2>&1 && return 0; sleep 0.2; done
  return 1
}
[ -s /etc/munge/munge.key ] || { mungekey --create >/dev/null 2>&1 || \
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none; }
chown munge:munge /etc/munge/munge.key; chmod 400 /etc/munge/munge.key
mkdir -p /run/munge /var/lib/munge /var/log/munge
chown munge:munge /run/munge /var/lib/munge /var/log/munge
if munge -n </dev/null >/dev/null 2>&1; then
  echo "$(date -u +%T) munged already running: using it (down.sh leaves it alone)"
else
  rm -f /run/munge/munged.pid   # munged insists on its own folders: default paths
  runuser -u munge -- /usr/sbin/munged 2>"$state/log/munged.err" || {
    cat "$state/log/munged.err" >&2; exit 1; }
  wait_for 10 test -s /run/munge/munged.pid || { echo "up.sh: munged did not start" >&2; exit 1; }
  echo "munged $(cat /run/munge/munged.pid)" >> "$state/pids"
  wait_for 10 munge -n </dev/null || { echo "up.sh: munge does not answer" >&2; exit 1; }
fi
/usr/sbin/slurmctld -i
wait_for 10 test -s "$state/slurmctld.pid" || { echo "up.sh: slurmctld did not start" >&2; exit 1; }
echo "slurmctld $(cat "$state/slurmctld.pid")" >> "$state/pids"
/usr/sbin/slurmd -N "$node"
wait_for 10 test -s "$state/slurmd.pid" || { echo "up.sh: slurmd did not start" >&2; exit 1; }
echo "slurmd $(cat "$state/slurmd.pid")" >> "$state/pids"
node_idle() { sinfo -h -N -o %t | grep -qx 'idle'; }
wait_for 30 node_idle || { echo "up.sh: node not idle:"; sinfo -N >&2; exit 1; }
echo "$(date -u +%T) one-node SLURM cluster up: node $node, $cpus CPUs, ${real_mb} MB (state $state)"
