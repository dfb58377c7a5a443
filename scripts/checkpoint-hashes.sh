#!/usr/bin/env bash
# Behaviour fingerprint: runs each algorithm in deterministic mode (one actor that waits for
# every weights version) with the budgets of tests/deterministic.rs and prints the SHA-256 of
# every file of the final checkpoint but state.json (wall-clock seconds). Two builds that give
# the same lines train bit-identically. Usage: scripts/checkpoint-hashes.sh [HERD_BINARY]
set -euo pipefail
cd "$(dirname "$0")/.."
herd=${1:-target/release/herd}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
det=(--set actors.count=1 --set learner.deterministic=true --quiet)
run() { # name preset overrides...
  local name=$1 preset=$2; shift 2
  "$herd" train "configs/$preset.toml" "${det[@]}" "$@" --run-dir "$out/$name" >/dev/null 2>&1 || {
    rc=$?; [ $rc -eq 2 ] || { echo "$name: herd train failed ($rc)" >&2; exit 1; }; }
  local ck; ck=$(ls -d "$out/$name"/checkpoints/ckpt-* | sort -V | tail -1)
  (cd "$ck" && for f in $(ls | grep -v '^state.json$' | sort); do echo "$name $(basename "$ck") $(sha256sum "$f")"; done)
}
run impala cartpole-impala --set total_env_steps=60000
run ppo cartpole-ppo --set total_env_steps=40000
run dqn cartpole-dqn --set total_env_steps=4000 --set 'dqn.hidden=[64, 64]' --set replay.learning_starts=500
run sac pendulum-sac --set total_env_steps=2400 --set replay.learning_starts=400 --set replay.batch_size=64
run sac-pink mountaincarcontinuous-sac --set total_env_steps=2400 --set sac.action_noise=pink --set replay.learning_starts=800 --set replay.batch_size=64
