#!/usr/bin/env bash
# Builds the fuzz targets with libFuzzer's coverage instrumentation (the flags cargo-fuzz
# passes, on the stable toolchain) and fuzzes each for SECONDS (default 60), as many side by
# side as there are cores. Each starts from its committed corpus (fuzz/corpus/TARGET) and the
# project's own files; what it finds new goes to a working corpus under target/fuzz/corpus, so
# the committed one changes only on purpose. A crash is kept in fuzz/artifacts/TARGET and fails
# the run.
#   fuzz/run.sh [SECONDS] [TARGET...]     fuzz
#   fuzz/run.sh --minimise [TARGET...]    rewrite fuzz/corpus/TARGET as the smallest set with the edge
#                                         coverage of the committed and working corpora (inputs
#                                         named bug-* are kept as they are)
set -euo pipefail
cd "$(dirname "$0")"
mode=fuzz
if [ "${1:-}" = "--minimise" ]; then mode=minimise; shift; seconds=0
else seconds=${1:-60}; shift || true; fi
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(params_loader mission_loader ipc_validator mavlink_input ros2_messages fleet_records)
triple=$(rustc -vV | sed -n 's/^host: //p')
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
 -Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
 -Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing -Cdebug-assertions -Coverflow-checks"
echo "fuzz: building ${targets[*]} (instrumented, $triple)"
cargo build --release --locked -p relocd-fuzz --features libfuzzer --target "$triple" \
  --target-dir ../target/fuzz "${targets[@]/#/--bin=}"
bin() { echo "../target/fuzz/$triple/release/$1"; }
work() { echo "../target/fuzz/corpus/$1"; }
seed() {  # target -> seed files from the project
  case $1 in
    params_loader) ls ../params/*.yaml ;;
    mission_loader) ls ../missions/*.yaml ;;
    *) ;;
  esac
}

if [ "$mode" = minimise ]; then
  for t in "${targets[@]}"; do
    mkdir -p "$(work "$t")" "artifacts/$t"
    fresh=$(mktemp -d)
    cp corpus/"$t"/bug-* "$fresh"/ 2>/dev/null || true
    "$(bin "$t")" -merge=1 -use_counters=0 -max_len=65536 -rss_limit_mb=4096 "$fresh" "corpus/$t" "$(work "$t")" \
      >"artifacts/$t/merge.log" 2>&1
    rm -rf "corpus/$t" && mv "$fresh" "corpus/$t"
    echo "fuzz: $t corpus minimised to $(ls "corpus/$t" | wc -l) inputs ($(du -sh "corpus/$t" | cut -f1))"
  done
  exit 0
fi

# One target: SECONDS of fuzzing from its corpora, its summary; fails when it found a crash.
fuzz_one() {
  local t=$1 log="artifacts/$1/last_run.log" rc=0
  "$(bin "$t")" "$(work "$t")" "corpus/$t" -max_total_time="$seconds" \
    -max_len=65536 -rss_limit_mb=4096 -artifact_prefix="artifacts/$t/" -print_final_stats=1 \
    >"$log" 2>&1 || rc=$?
  echo "fuzz: $t done"
  grep -E "^(#[0-9]+ +DONE|Done [0-9]+ runs|stat::number_of_executed_units|stat::peak_rss_mb|SUMMARY|thread .* panicked)" "$log" || true
  if [ "$rc" -ne 0 ]; then
    tail -n 40 "$log"
    echo "fuzz: $t FOUND A CRASH (input kept in fuzz/artifacts/$t)"
    return 1
  fi
}
# libFuzzer runs one process per target, so as many targets run side by side as there are
# cores: each still gets SECONDS on a core of its own, in less wall time. Each target's output
# is printed once it ends, so the lines of two targets do not interleave.
jobs=$(nproc)
status=0
pids=()
for t in "${targets[@]}"; do
  mkdir -p "$(work "$t")" "artifacts/$t"
  for f in $(seed "$t"); do cp -n "$f" "$(work "$t")/" ; done
  echo "fuzz: $t for ${seconds} s"
  fuzz_one "$t" >"artifacts/$t/summary.txt" 2>&1 &
  pids+=("$!:$t")
  if [ ${#pids[@]} -ge "$jobs" ] || [ "$t" = "${targets[-1]}" ]; then
    for entry in "${pids[@]}"; do
      wait "${entry%%:*}" || status=1
      cat "artifacts/${entry#*:}/summary.txt"
    done
    pids=()
  fi
done
exit $status
