#!/usr/bin/env bash
# The SocketCAN end-to-end run, inside the VM (tests/vm/run-vcan.sh tests/vm/vcan-e2e.sh):
# the virtual drive as its own process on vcan0, identify / apply --store / verify /
# status as separate processes, candump logging the bus all along; then
# tests/drivers/test_socketcan.py and the comparison of candump's log with the run
# files (tests/vm/test_candump_matches.py). Exit code: the first failure's.
set -uo pipefail
set -m # background jobs in their own process groups: Ctrl-C/SIGINT reaches them only when sent
channel="${SERVOTUNE_TEST_CAN:?run this inside tests/vm/run-vcan.sh (SERVOTUNE_TEST_CAN unset)}"
work="$(mktemp -d "${TMPDIR:-/tmp}/vcan-e2e.XXXXXX")"
runs="$work/runs"
bus=(-i socketcan -c "$channel" -n 1)
rc=0
step() { # step NAME CMD...: run, time it, remember the first failure
  local name="$1" start=$SECONDS code
  shift
  echo "== $name: $*"
  "$@"
  code=$?
  echo "== $name: exit $code after $((SECONDS - start)) s"
  if [ "$code" -ne 0 ] && [ "$rc" -eq 0 ]; then rc=$code; fi
  return "$code"
}

candump -L "$channel" >"$work/candump.log" &
candump_pid=$!
# Software emulation cannot keep a 1 kHz SYNC, nor step the plant at 125 us in real time.
# In the guest each SYNC costs the drive some 3.5 ms of CPU on a loaded machine (2 cores,
# load 11), 3.4 ms of it fixed (frames, syscalls) and 0.07 ms a plant step: a 6 ms
# communication cycle (83 Hz Nyquist) and a drive with a 1 ms control period. A capture
# every 6 ms measures the open loop up to 67 Hz, so the drive's loop must cross -180 deg
# below that for verify to measure its margins (verify refuses before moving otherwise):
# the belt (40 Hz) on a slow drive, tests/vm/belt-slow-drive.toml. On the host (`tune
# --sim --sim-plant tests/vm/belt-slow-drive.toml --sync-period 0.006`) that identifies
# 39.99 Hz, applies the FIR, and verify passes (GM 9.6 dB model, 9.7 measured at 60 Hz).
plant="${SERVOTUNE_E2E_PLANT:-tests/vm/belt-slow-drive.toml}"
cycle_s="${SERVOTUNE_E2E_CYCLE_S:-0.006}"
# Emulated processes stall for tenths of a second, and the emulated drive answers its
# SYNCs up to a second late when the guest gets less than its two CPUs: every host
# time-out 10 times longer (drivers/timing.py; the most it accepts), so a stall is not
# taken for a dead drive, and identify stops only when the drive answers more than 2 s
# behind the SYNC (0.2 s on a real bus).
export SERVOTUNE_TIME_SCALE="${SERVOTUNE_TIME_SCALE:-10}"
# The drive keeps the pace of the SYNC: it goes first when the guest's CPUs are short
# (the guest runs as root; without the right, nice warns and runs it unprioritised).
nice -n -10 servotune sim "${bus[@]}" --plant "$plant" --state-file "$work/drive.json" \
  >"$work/sim.log" 2>&1 &
sim_pid=$!
# The sim prints its first line once its node is on the bus (imports take a while here).
for _ in $(seq 1 300); do
  grep -q "servotune sim: node" "$work/sim.log" && break
  kill -0 "$sim_pid" 2>/dev/null || break
  sleep 1
done
if ! grep -q "servotune sim: node" "$work/sim.log"; then
  echo "vcan-e2e: the virtual drive did not start:"
  cat "$work/sim.log"
  exit 1
fi

export SERVOTUNE_ARCHIVE="$runs"
# The SYNC period of each experiment on the command line (the drive's 0x1006, set for the
# experiment and restored after): no process of its own to write it (each costs 30-45 s of
# imports here).
step identify servotune identify "${bus[@]}" --profile virtual --yes --sync-period "$cycle_s" \
  --duration "${SERVOTUNE_E2E_DURATION_S:-8}"
step apply servotune apply "${bus[@]}" --profile virtual --store
step verify servotune verify "${bus[@]}" --profile virtual --yes --sync-period "$cycle_s" \
  --duration "${SERVOTUNE_E2E_DURATION_S:-8}"
step status servotune status "${bus[@]}" --profile virtual

kill -INT "$sim_pid"
wait "$sim_pid"
sim_rc=$?
echo "== sim: exit $sim_rc; its output:"
cat "$work/sim.log"
# Stopped by Ctrl-C (SIGINT): 130, "interrupted", is how it ends.
if [ "$sim_rc" -ne 0 ] && [ "$sim_rc" -ne 130 ] && [ "$rc" -eq 0 ]; then rc=$sim_rc; fi
sleep 0.2 # candump's last frames
kill -INT "$candump_pid"
wait "$candump_pid"
echo "== candump: $(wc -l <"$work/candump.log") frames"

step pytest env SERVOTUNE_CANDUMP_LOG="$work/candump.log" SERVOTUNE_CANDUMP_RUNS="$runs" \
  SERVOTUNE_TEST_CAN_CYCLE_S="$cycle_s" SERVOTUNE_TEST_CAN_PLANT="$plant" \
  python -m pytest -q -p no:cacheprovider -o addopts=-ra --basetemp="$work/pytest" \
  tests/vm/test_candump_matches.py tests/drivers/test_socketcan.py
if [ -n "${SERVOTUNE_VM_KEEP_DIR:-}" ]; then # run-vcan.sh copies it out (SERVOTUNE_VM_KEEP)
  cp -r "$work" "$SERVOTUNE_VM_KEEP_DIR/" || true
fi
echo "vcan-e2e: exit $rc"
exit "$rc"
