#!/usr/bin/env bash
# Stop the one-node SLURM cluster that scripts/slurm/up.sh started: only the daemons
# whose pids it recorded in STATE_DIR/pids (SIGTERM, then SIGKILL after 10 s), then remove
# /etc/slurm/slurm.conf if up.sh wrote it, and the state folder. Safe to run twice.
set -uo pipefail
state="${1:-${SPINEFLOW_SLURM_STATE:-/tmp/spineflow-slurm}}"
marker="# written by spineflow scripts/slurm/up.sh"
if [ -f "$state/pids" ]; then
  # reverse start order: slurmd, slurmctld, munged
  tac "$state/pids" | while read -r name pid; do
    [ -n "$pid" ] || continue
    if kill -0 "$pid" 2>/dev/null && grep -q "$name" "/proc/$pid/comm" 2>/dev/null; then
      kill -TERM "$pid" 2>/dev/null
      for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
      kill -0 "$pid" 2>/dev/null && kill -KILL "$pid" 2>/dev/null
      echo "stopped $name ($pid)"
    fi
  done
fi
if [ -f /etc/slurm/slurm.conf ] && grep -qF "$marker (state: $state)" /etc/slurm/slurm.conf; then
  rm -f /etc/slurm/slurm.conf
fi
case "$state" in
  /tmp/*|/var/tmp/*) rm -rf "$state" ;;
  *) rm -f "$state/pids" ;;
esac
