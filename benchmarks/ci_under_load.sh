#!/usr/bin/env bash
# The CI on a busy machine (issue 18.10): run .ci/run on a clean clone of HEAD with N busy processes
# beside it, R times, and print each run's exit code and time (the figures in docs/performance.md).
#
#   benchmarks/ci_under_load.sh N [R] [--host-lane]
#
# N busy processes are plain CPU spinners at normal priority (what a neighbour's build does to a
# 2-core host). --host-lane runs only the host lane (the README's test command in a private network
# namespace), not the VM lane: under emulation load only stretches the VM lane's time.
# Logs: /tmp/ci_under_load.N<N>.<i>.log; clones are removed afterwards.
set -uo pipefail
n=${1:?usage: ci_under_load.sh N [R] [--host-lane]}
runs=${2:-1}
lane=${3:-}
here=$(cd "$(dirname "$0")/.." && pwd)

spinners=()
cleanup() { [ ${#spinners[@]} -eq 0 ] || kill "${spinners[@]}" 2>/dev/null; }
trap cleanup EXIT INT TERM
for _ in $(seq "$n"); do
  python3 -c 'while True: pass' &
  spinners+=($!)
done

fails=0
for i in $(seq "$runs"); do
  clone=$(mktemp -d /tmp/ci_under_load.XXXXXX)
  log=/tmp/ci_under_load.N$n.$i.log
  git clone -q "$here" "$clone"
  start=$(date +%s)
  if [ "$lane" = --host-lane ]; then
    # .ci/run's install and host lane, without the VM lane
    (cd "$clone" && sed '/^# Lane 2/,$d' .ci/run > .ci/run-host && bash .ci/run-host) > "$log" 2>&1
  else
    (cd "$clone" && ./.ci/run) > "$log" 2>&1
  fi
  rc=$?
  took=$(( $(date +%s) - start ))
  [ $rc -eq 0 ] || fails=$((fails + 1))
  echo "N=$n run $i/$runs: exit $rc in $took s, load $(cut -d' ' -f1-3 /proc/loadavg); $(grep -E '^[0-9]+ (passed|failed)|passed|failed' "$log" | tail -1)"
  rm -rf "$clone"
done
echo "N=$n: $((runs - fails)) of $runs green"
[ $fails -eq 0 ]
