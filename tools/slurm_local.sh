#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, to try `tools/sweep.py --launcher submitit` without a
# real cluster (a laptop, a workstation, CI). Debian/Ubuntu, as root:
#
#     sudo apt-get update && sudo apt-get install -y slurm-wlm munge
#     sudo tools/slurm_local.sh start     # munged, slurmctld, slurmd; waits until the node is idle
#     sinfo && srun hostname               # the partition `local` with this machine as its node
#     sudo tools/slurm_local.sh stop      # stops the daemons this script started, by their pids
#     sudo tools/slurm_local.sh status
#
# `start` writes /etc/slurm/slurm.conf for this host (its name, CPUs and memory from `slurmd -C`)
# unless a slurm.conf that this script did not write is already there: then it stops, so a real
# configuration is never overwritten. An existing munge key and a munged that already answers are
# used as they are. Running `start` on a running cluster does nothing. Daemon logs are in
# $SLURM_LOCAL_DIR (default /var/tmp/slurm_local, kept across reboots); the pid file is in
# $SLURM_LOCAL_RUN (default /run/slurm_local, emptied at boot), and a daemon counts as ours only where
# its pid, its command name, its start time and the boot all match the file, so a reused pid (after a
# reboot, or in a restarted container) is never stopped or taken for ours. There is no accounting database, so `sacct`
# does not work here (sweep.py does not need it; a job killed with scancel is then not noticed by a
# waiting sweep: interrupt it and rerun).
set -euo pipefail

DIR=${SLURM_LOCAL_DIR:-/var/tmp/slurm_local}
RUN=${SLURM_LOCAL_RUN:-/run/slurm_local}
CONF=/etc/slurm/slurm.conf
MARK="# written by tools/slurm_local.sh"
PIDS=$RUN/pids

die() { echo "slurm_local.sh: $*" >&2; exit 1; }

boot_id() { cat /proc/sys/kernel/random/boot_id; }

# a process's start time, in clock ticks after boot (field 22 of /proc/PID/stat; the name before it,
# in parentheses, may hold spaces)
started() { local stat; stat=$(cat "/proc/$1/stat" 2>/dev/null) || return 1; set -- ${stat##*) }; echo "${20}"; }

# a pid file line "NAME PID START BOOT": still that daemon when the name, the start time and the boot match
ours() {
  [[ $# -eq 4 && $4 == "$(boot_id)" && $(cat "/proc/$2/comm" 2>/dev/null) == "$1" && $(started "$2") == "$3" ]]
}

# records a daemon started in the background (its pid $2) in the pid file
record() { echo "$1 $2 $(started "$2") $(boot_id)" >>"$PIDS"; }

listing() { awk '{printf "%s%s %s", (NR > 1 ? ", " : ""), $1, $2}' "$PIDS"; }

alive() { [[ -s $PIDS ]] && while read -r line; do ours $line || return 1; done <"$PIDS"; }

node_idle() { sinfo -h -N -o %t 2>/dev/null | grep -qx idle; }

write_conf() {
  local node
  node=$(slurmd -C | head -1)  # NodeName=HOST CPUs=... RealMemory=..., what slurmd will find itself
  [[ $node == NodeName=* ]] || die "slurmd -C did not describe this node: $node"
  mkdir -p /etc/slurm
  cat >"$CONF" <<EOF
$MARK; rerun it to regenerate, delete it to write your own
ClusterName=local
SlurmctldHost=$(hostname -s)
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
# requeued and cancelled jobs are killed 5 s after SIGTERM (Slurm's default, 30 s, slows the tests down)
KillWait=5
# a requeued job waits cred_expire s before it can start again, and then for the next scheduling pass
# (Slurm's defaults, 120 s and up to 60 s, as above)
AuthInfo=cred_expire=10
SchedulerParameters=sched_interval=2,bf_interval=2
${node% UpTime=*}
PartitionName=local Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
}

start() {
  [[ $EUID -eq 0 ]] || die "run as root (sudo): it starts system daemons"
  for cmd in munged slurmctld slurmd sinfo; do
    command -v "$cmd" >/dev/null || die "$cmd not found: apt-get install -y slurm-wlm munge"
  done
  if alive && sinfo -h >/dev/null 2>&1; then echo "slurm_local: already running ($(listing))"; return; fi
  [[ -f $PIDS ]] && stop  # a half-started or half-dead cluster of ours: start it afresh
  if pgrep -x slurmctld >/dev/null || pgrep -x slurmd >/dev/null; then
    die "a slurmctld or slurmd that this script did not start is running (systemd's? sudo systemctl stop slurmctld slurmd)"
  fi
  if [[ -f $CONF ]] && ! grep -qF "$MARK" "$CONF"; then
    die "$CONF was not written by this script; not touching it (a cluster is configured here already)"
  fi
  mkdir -p "$DIR" "$RUN" /var/spool/slurmctld /var/spool/slurmd
  write_conf
  : >"$PIDS"
  if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    mkdir -p /run/munge /var/log/munge /var/lib/munge
    if [[ ! -s /etc/munge/munge.key ]]; then
      dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    fi
    chown munge:munge /etc/munge /etc/munge/munge.key /run/munge /var/log/munge /var/lib/munge
    chmod 400 /etc/munge/munge.key
    # -F: in the foreground, so that $! is munged's own pid
    setsid setpriv --reuid=munge --regid=munge --init-groups munged -F >>"$DIR/munged.log" 2>&1 </dev/null &
    record munged $!
    for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
    munge -n | unmunge >/dev/null || die "munged does not answer, see $DIR/munged.log"
  fi
  # -D: in the foreground (pids as above); -i: ignore the state of a previous run of this cluster
  setsid slurmctld -D -i >>"$DIR/slurmctld.out" 2>&1 </dev/null &
  record slurmctld $!
  setsid slurmd -D >>"$DIR/slurmd.out" 2>&1 </dev/null &
  record slurmd $!
  for _ in $(seq 120); do node_idle && break; alive || break; sleep 0.5; done
  if ! node_idle; then
    tail -n 3 "$DIR"/slurmctld.log "$DIR"/slurmd.log >&2 || true
    stop
    die "the node did not come up idle within 60 s (logs in $DIR)"
  fi
  echo "slurm_local: running ($(listing)); partition local: $(sinfo -h -o '%D node, %c CPUs, %m MB')"
}

stop() {
  [[ -f $PIDS ]] || { echo "slurm_local: not started by this script, nothing to stop"; return; }
  # slurmd first, munged last: the daemons still running need munge to say goodbye
  tac "$PIDS" | while read -r line; do
    set -- $line
    if ours "$@"; then
      kill "$2"
      for _ in $(seq 50); do ours "$@" || break; sleep 0.1; done
      ours "$@" && kill -9 "$2"
      echo "slurm_local: stopped $1 ($2)"
    else
      echo "slurm_local: $1 ($2) is no longer the daemon this script started; left alone"
    fi
  done
  rm -f "$PIDS"
}

status() {
  if alive; then echo "slurm_local: running ($(listing))"; sinfo; else echo "slurm_local: not running"; return 1; fi
}

case ${1:-} in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) die "usage: $0 start|stop|status" ;;
esac
