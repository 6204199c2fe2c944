#!/bin/bash
# bench/ab.sh OLD.json NEW.json: the README's benchmarks of two builds, alternated
# old, new, new, old per bench in one command, so both see the same machine. Each JSON is
# what `cargo bench --workspace --no-run --message-format=json` printed when that revision
# was built (in a git worktree with its own CARGO_TARGET_DIR: the benches that spawn the
# services find the binaries beside them). BENCHES="env_steps ..." picks some.
#   git worktree add /tmp/old REV && (cd /tmp/old && CARGO_TARGET_DIR=/tmp/old-target \
#     cargo build --release --workspace --bins && CARGO_TARGET_DIR=/tmp/old-target \
#     cargo bench --workspace --no-run --message-format=json > /tmp/old.json)
set -u
OLD=${1:?usage: bench/ab.sh OLD.json NEW.json}
NEW=${2:?usage: bench/ab.sh OLD.json NEW.json}
exe() { python3 - "$1" "$2" <<'PY'
import json, sys
for line in open(sys.argv[1]):
    try: m = json.loads(line)
    except Exception: continue
    t = m.get("target") or {}
    if m.get("reason") == "compiler-artifact" and "bench" in t.get("kind", []) and t.get("name") == sys.argv[2] and m.get("executable"):
        print(m["executable"])
PY
}
run() { # side bench
  local side=$1 name=$2 bin json
  json=$OLD; [ "$side" = new ] && json=$NEW
  bin=$(exe "$json" $name | tail -n 1)
  echo "=== $name [$side] $bin  $(date -u +%T)"
  case $name in
    transport) $bin --bench --reps 3 2>&1 | tail -n 25 ;;
    remote_stream) FAIRGNE_BENCH_N=100000 $bin --bench 2>&1 | tail -n 12 ;;
    system_throughput) FAIRGNE_BENCH_SECS=4 $bin --bench 2>&1 | tail -n 12 ;;
    system_throughput_mappo) bin=$(exe "$json" system_throughput | tail -n 1); FAIRGNE_BENCH_ALGO=mappo FAIRGNE_BENCH_SECS=4 $bin --bench 2>&1 | tail -n 12 ;;
    system_throughput_grpc) bin=$(exe "$json" system_throughput | tail -n 1); FAIRGNE_BENCH_GRPC_ACTORS=2 FAIRGNE_BENCH_SECS=4 $bin --bench 2>&1 | tail -n 12 ;;
    policy_broadcast) $bin --bench 2>&1 | tail -n 8 ;;
    coordinator) $bin --bench 2>&1 | tail -n 12 ;;
    env_steps) $bin --bench 2>&1 | tail -n 8 ;;
    ppo_update) $bin --bench 2>&1 | tail -n 10 ;;
    qmix_update) ROOFLINE=only $bin --bench 2>&1 | tail -n 12 ;;
  esac
}
for b in ${BENCHES:-env_steps qmix_update ppo_update policy_broadcast coordinator transport remote_stream system_throughput system_throughput_mappo system_throughput_grpc}; do
  run old $b; run new $b; run new $b; run old $b
done
