#!/usr/bin/env bash
# Start N processes of one command on this machine as one JAX multi-controller run.
#
#   launch/local.sh N CMD [ARGS...]
#   launch/local.sh 2 python -m experiments.adapt --config experiments/configs/adapt.py:tiny \
#     --workdir /tmp/mp_run
#   launch/local.sh 1 python -m experiments.adapt ...     # N = 1: plain exec, all local devices
#
# Every process gets D4M_COORDINATOR_ADDRESS / D4M_NUM_PROCESSES / D4M_PROCESS_ID, which
# d4m_jax.distributed.initialize() (called by experiments/runtime.setup) turns into
# jax.distributed.initialize; process 0 hosts the coordinator on 127.0.0.1.
# Variables (all optional):
#   D4M_PORT           coordinator port (default 12321 + a hash of this shell's pid)
#   D4M_CPU_DEVICES    fake CPU devices per process (default 4); sets
#                      --xla_force_host_platform_device_count in XLA_FLAGS. Use 0 on a GPU box
#                      and CUDA_VISIBLE_DEVICES per process yourself.
#   D4M_LOG_DIR        if set, process i also writes its output to $D4M_LOG_DIR/process_i.log
# Output lines are prefixed "[i] ". The exit status is the first non-zero one among the
# processes; if one fails (or on Ctrl-C) the others are stopped.
set -euo pipefail
if [[ $# -lt 2 || ! "$1" =~ ^[0-9]+$ || "$1" -lt 1 ]]; then
  echo "usage: launch/local.sh N CMD [ARGS...]  (N >= 1 processes)" >&2
  exit 2
fi
n="$1"; shift
if [[ "$n" -eq 1 ]]; then
  exec "$@"
fi
port="${D4M_PORT:-$((12321 + $$ % 20000))}"
cpu_devices="${D4M_CPU_DEVICES:-4}"
flags="${XLA_FLAGS:-}"
if [[ "$cpu_devices" -gt 0 ]]; then
  # Drop an inherited device count (e.g. the test suite's 8) so each process gets its own.
  flags="$(echo "$flags" | sed -E 's/--xla_force_host_platform_device_count=[0-9]+//g')"
  flags="$flags --xla_force_host_platform_device_count=$cpu_devices"
fi
[[ -n "${D4M_LOG_DIR:-}" ]] && mkdir -p "$D4M_LOG_DIR"

# Job control: each background process gets its own process group, so stopping one stops the
# python under its output pipe as well.
set -m
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM -- "-$p" 2>/dev/null || true; done
}
trap 'cleanup; exit 130' INT TERM

for ((i = 0; i < n; i++)); do
  (
    export D4M_COORDINATOR_ADDRESS="127.0.0.1:$port" D4M_NUM_PROCESSES="$n" D4M_PROCESS_ID="$i"
    export XLA_FLAGS="$flags"
    if [[ -n "${D4M_LOG_DIR:-}" ]]; then
      "$@" 2>&1 | tee "$D4M_LOG_DIR/process_$i.log" | sed -u "s/^/[$i] /"
    else
      "$@" 2>&1 | sed -u "s/^/[$i] /"
    fi  # pipefail: the subshell exits with the command's status, not sed's
  ) &
  pids+=("$!")
done
set +m  # groups stay; no job-status chatter from here on

status=0
remaining=("${pids[@]}")
while [[ ${#remaining[@]} -gt 0 ]]; do
  # wait -n returns as soon as any child exits: a crashed process stops the rest at once
  # instead of leaving them blocked in a collective until the coordinator times out.
  set +e; wait -n "${remaining[@]}"; rc=$?; set -e
  alive=()
  for p in "${remaining[@]}"; do kill -0 "$p" 2>/dev/null && alive+=("$p"); done
  remaining=("${alive[@]+"${alive[@]}"}")
  if [[ $rc -ne 0 && $status -eq 0 ]]; then
    status=$rc
    echo "launch/local.sh: a process exited with status $rc; stopping the others" >&2
    cleanup
  fi
done
exit "$status"
