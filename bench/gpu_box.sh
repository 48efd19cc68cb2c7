#!/usr/bin/env bash
# One unattended run on a machine with one GPU and 16 cores: at most 8 minutes in all, from a
# fresh copy of the tree. Results (text and JSON) go to OUT (default results/gpu-box):
#   1. its own venv (.gpu-venv): a CUDA build of torch from the registry when a GPU is there
#      (the CPU build otherwise). Offline, HDQN_WHEELS=DIR installs from a folder of wheels
#      into a venv that sees the machine's own torch (--system-site-packages);
#   2. the learner bench: both networks, batch 32 and 256, float32 and bfloat16, on CUDA;
#   3. `hdqn train` for 5 minutes: 14 actors of 8 environments, the learner on CUDA with the
#      authors' batch of 256 (8 samples per env step per network, as the paper profile's
#      32 per 4 steps), paced at that cadence (replay.pacing = cadence, the default: actors
#      wait whenever the learner or its sample path falls behind; a slack of 15,000 env steps,
#      about a second of what 14 actors make, so the learner is not starved while a hold
#      clears);
#   4. its summary: env steps/s, updates/s per network, per table the samples per inserted
#      env step measured against the configured 8 and the share of time the actors were held,
#      parameter lag, per-goal success, extrinsic return (bench/run_summary.py);
#   5. the run's updates/s per network against the bare learner's at batch 256 (step 2).
#
#   bash bench/gpu_box.sh [OUT]
# HDQN_BOX_SECONDS, HDQN_BOX_ACTORS and HDQN_BOX_ENVS (300, 14, 8) shrink it for a trial on a
# small machine.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/gpu-box}
VENV=.gpu-venv
mkdir -p "$OUT"
started=$(date +%s)
log() { echo "[gpu-box $(( $(date +%s) - started ))s] $*" | tee -a "$OUT/steps.txt"; }

if nvidia-smi -L >/dev/null 2>&1; then DEVICE=cuda; else DEVICE=cpu; fi
log "device: $DEVICE ($(nvidia-smi -L 2>/dev/null | head -1 || echo 'no GPU'))"

if [ ! -x "$VENV/bin/hdqn" ]; then
    if [ -n "${HDQN_WHEELS:-}" ]; then
        python3 -m venv --system-site-packages "$VENV"
        "$VENV/bin/pip" install -q --no-index --find-links "$HDQN_WHEELS" \
            --no-build-isolation -e .
    else
        python3 -m venv "$VENV"
        "$VENV/bin/pip" install -q --upgrade pip
        if [ "$DEVICE" = cuda ]; then
            "$VENV/bin/pip" install -q torch  # PyPI's default build is CUDA's
        else
            "$VENV/bin/pip" install -q torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
        fi
        "$VENV/bin/pip" install -q -e .
    fi
fi
PY="$VENV/bin/python"
log "$("$PY" -c 'import torch; print("torch", torch.__version__, "cuda", torch.cuda.is_available())')"

log "learner bench"
timeout 150 "$PY" -m bench.bench_learner_cuda --seconds 2 --cpu-seconds 1 \
    | tee "$OUT/learner_bench.txt"

SECONDS_=${HDQN_BOX_SECONDS:-300}
ACTORS=${HDQN_BOX_ACTORS:-14}
ENVS=${HDQN_BOX_ENVS:-8}
log "hdqn train: $ACTORS actors of $ENVS envs, learner on $DEVICE, $SECONDS_ s"
rm -rf "$OUT/run"
timeout $(( SECONDS_ + 120 )) "$VENV/bin/hdqn" train --actors "$ACTORS" --envs "$ENVS" \
    --device "$DEVICE" --duration "$SECONDS_" \
    --run gpu-box --run-dir "$OUT/run" \
    --set learner.batch_size=256 --set learner.updates_per_env_step=0.03125 \
    --set replay.d1_capacity=200000 --set replay.snapshot_interval_s=0 \
    --set replay.insert_slack_env_steps=15000 \
    --set actor.torch_threads=1 --set actor.device="$DEVICE" 2>&1 | tail -n 20 \
    | tee "$OUT/train.txt"

"$PY" -m bench.run_summary "$OUT/run" --tail 120 --json "$OUT/summary.json" \
    | tee "$OUT/summary.txt"

# The run's updates/s per network beside the bare learner's at the same batch (256, float32,
# contiguous): how much of the GPU the sample path and the pace leave to the learner.
"$PY" - "$OUT/learner_bench.txt" "$OUT/summary.json" <<'PYEOF' | tee "$OUT/learner_vs_bare.txt"
import json, sys
bare = {}
for line in open(sys.argv[1]):
    cells = line.split()
    if len(cells) >= 6 and cells[1:4] == ["256", "float32", "contiguous"]:
        bare[cells[0]] = float(cells[5]) if len(cells) >= 7 else None
run = json.load(open(sys.argv[2])).get("updates_per_s", {})
for name, rate in run.items():
    base = bare.get(name)
    ratio = f"{rate / base:.2f} of bare" if base else "no bare CUDA figure"
    print(f"{name}: {rate:.1f} updates/s in the run, bare {base or '-'}: {ratio}")
PYEOF
log "done"
