#!/usr/bin/env bash
# Issue 12's robustness check: the README test command twice in a row on a fresh clone while a
# second full test run shares the machine. Two fresh clones of HEAD run side by side, each running
# the README command twice; it prints one line per run (exit code, seconds, pytest's last line) and
# the names of any failed tests, and exits non-zero unless all four runs passed.
#
#   bench/double_suite.sh [WORKDIR]     # WORKDIR defaults to a new temp dir; logs stay there
set -u
repo=$(git -C "$(dirname "$0")/.." rev-parse --show-toplevel)
work=${1:-$(mktemp -d /tmp/double-suite.XXXXXX)}
mkdir -p "$work"
cmd=$(awk '/<!-- test-command/{found=1; next} found && /^```bash/{getline; print; exit}' "$repo/README.md")
echo "head $(git -C "$repo" rev-parse --short HEAD); logs in $work; command: $cmd"
for name in a b; do
  rm -rf "${work:?}/$name"
  git clone -q "$repo" "$work/$name"
done
run_twice() {  # $1: clone dir
  cd "$1" || exit 1
  for i in 1 2; do
    start=$(date +%s)
    # A background job of a non-interactive shell inherits SIGINT ignored; the suite's tests
    # stop their services with SIGINT, so restore its default before running the command.
    python3 -c 'import signal, subprocess, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); sys.exit(subprocess.call(sys.argv[1:]))' \
      bash -c "$cmd" > "run$i.log" 2>&1
    rc=$?
    echo "$(basename "$1") run$i rc=$rc $(( $(date +%s) - start ))s [$(date +%H:%M)] $(tail -n 1 "run$i.log")"
    grep -E '^(FAILED|ERROR) ' "run$i.log" | sed 's/^/    /'
  done
}
run_twice "$work/a" > "$work/a.summary" &
run_twice "$work/b" > "$work/b.summary" &
wait
cat "$work/a.summary" "$work/b.summary"
! grep -q ' rc=[^0]' "$work/a.summary" "$work/b.summary"
