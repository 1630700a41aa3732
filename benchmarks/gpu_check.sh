#!/usr/bin/env bash
# benchmarks/gpu_check.sh OUTDIR — the first GPU figures of this repo, in under 8 minutes on an H100.
#
#     bash benchmarks/gpu_check.sh OUTDIR                  # the check (refuses when no GPU is visible)
#     bash benchmarks/gpu_check.sh --install-only OUTDIR   # only step 1: install the wheels, log to OUTDIR
#
# For a CUDA machine with a CUDA build of torch preinstalled (2.11 or later) but none of gymnasium,
# ale-py, tyro or tensorboard, and no network. It
#   0. refuses, in one line and before writing anything, when torch sees no GPU;
#   1. installs gymnasium, ale-py, tyro and tensorboard from the wheels folder beside this script
#      (benchmarks/wheels/, or $GPU_CHECK_WHEELS) with `pip install --no-index --find-links`
#      (skipped when they are importable and no folder is there);
#   2. writes the card, driver and versions to OUTDIR/gpu.txt;
#   3. runs `benchmarks/speed.py --quick --device cuda` for Hadamax-PQN at TF32 and bf16, each with and
#      without --compile, and Nature-PQN at TF32 (fp32 where the scripts have no --precision tf32 yet):
#      OUTDIR/speed.md (the table), speed.json, speed.log. A row not reached in its time is listed as
#      "not run (stopped)";
#   4. runs Hadamax-PQN on Pong for 3 minutes (`timeout` stops it if it is slower than the target of
#      7,400 agent steps/s): OUTDIR/pong.log and the TensorBoard run under OUTDIR/pong/runs;
#   5. writes OUTDIR/summary.txt: each step's wall time and exit status, the table and Pong's last
#      progress line.
# Every step runs under `timeout`, sized so that the whole check ends within 470 s (8 minutes less a
# margin). Each step's wall time is printed as it ends.
#
# THE WHEELS FOLDER. On a machine WITH network (any OS), from the repo root:
#   a. Find the GPU image's Python version, on the GPU machine:
#          python -c 'import sys; print("%d.%d" % sys.version_info[:2])'
#      The wheels must be built for exactly that version (ale-py, numpy, grpcio, pillow, protobuf,
#      markupsafe, tensorboard-data-server are compiled per version). The GPU image's glibc must be 2.28
#      or later, as it is wherever a CUDA torch wheel from PyPI (2.6 or later) runs.
#   b. Download, with X.Y that version (3.11 here):
#          pip download --only-binary=:all: --implementation cp --python-version 3.11 \
#              --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
#              --platform manylinux2014_x86_64 \
#              -d benchmarks/wheels gymnasium ale-py tyro tensorboard numpy
#      (several --platform flags because numpy 2.3 and later ship manylinux_2_28 wheels only, and pip
#      does not widen manylinux_2_28 to the older tags by itself). pip resolves every dependency:
#          gymnasium: numpy, cloudpickle, typing-extensions, farama-notifications
#          ale-py:    numpy (its ROMs are inside the wheel)
#          tyro:      docstring-parser, typeguard, typing-extensions
#          tensorboard (torch.utils.tensorboard in every script, the event reader in speed.py):
#                     absl-py, grpcio, markdown, numpy, packaging, pillow, protobuf, setuptools,
#                     tensorboard-data-server, werkzeug -> markupsafe
#      That is every import of the four scripts and of speed.py beyond the standard library and torch;
#      moviepy (--capture-video) and wandb (--track) are optional and not used here. Wheels the image
#      already satisfies (numpy, typing-extensions, setuptools, pillow, ...) are left alone by pip.
#      Not sure of the version? Run b. once per candidate version into the same folder: pip install
#      picks the wheels that fit. About 60 MB.
#   c. Copy the repo with benchmarks/wheels/ to the GPU machine (the folder is in .gitignore).
#
# Environment: PYTHON (the interpreter; default python, else python3), GPU_CHECK_WHEELS (the wheels
# folder), PIP_EXTRA (more pip install flags, e.g. --user or --break-system-packages);
# GPU_CHECK_BUDGET_S and GPU_CHECK_PONG_S (470 and 180: the whole check's and the Pong run's seconds)
# only to shorten a dry run of the script's own logic.

set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-$(command -v python || command -v python3 || echo python)}"
WHEELS="${GPU_CHECK_WHEELS:-$ROOT/benchmarks/wheels}"
PACKAGES=(gymnasium ale-py tyro tensorboard)
IMPORTS="import gymnasium, ale_py, tyro, tensorboard; from ale_py.vector_env import AtariVectorEnv; \
from torch.utils.tensorboard import SummaryWriter; \
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator"
BUDGET_S=${GPU_CHECK_BUDGET_S:-470}  # the whole check, under 8 minutes
INSTALL_S=90              # step 1's own limit (a wheel install takes 10-30 s)
PONG_S=${GPU_CHECK_PONG_S:-180}      # step 4: a 3-minute run, start-up included
PONG_STEPS=1220608        # 298 updates of 128 envs x 32 steps: about 165 s of training at 7,400 steps/s
TARGET_SPS=7400           # twice the paper's A100 figure for Hadamax-PQN
GRACE_S=10                # `timeout -k`: from SIGTERM (speed.py then writes its table) to SIGKILL
START=$SECONDS

die() { echo "error: $*" >&2; exit 2; }

INSTALL_ONLY=0
if [ "${1:-}" = "--install-only" ]; then INSTALL_ONLY=1; shift; fi
[ $# -eq 1 ] && [ -n "$1" ] || die "usage: bash benchmarks/gpu_check.sh [--install-only] OUTDIR"
OUT="$1"

# 0. A GPU, before anything is written.
if [ $INSTALL_ONLY -eq 0 ]; then
    probe="$(timeout 60 "$PY" -c 'import torch; print(torch.__version__, torch.cuda.is_available())' 2>&1 | tail -n 1)"
    case "$probe" in
        *" True") ;;
        *" False") die "no CUDA GPU is visible to torch ${probe% False} (torch.cuda.is_available() is False): this check measures the GPU, so it stops here; run it on the CUDA machine." ;;
        *) die "torch is not importable with $PY: $probe" ;;
    esac
fi

mkdir -p "$OUT" || die "cannot create $OUT"
OUT="$(cd "$OUT" && pwd)"
SUMMARY="$OUT/summary.txt"
: > "$SUMMARY"

# One step: name, its timeout in seconds, its log, the command. Prints and records its wall time.
step() {
    local name="$1" limit="$2" log="$3"; shift 3
    local began=$SECONDS rc
    echo "[$(date +%T)] $name (limit ${limit} s) ..."
    timeout -k "$GRACE_S" "$limit" "$@" > "$log" 2>&1
    rc=$?
    local line="$name: $((SECONDS - began)) s, exit $rc$( [ $rc -eq 124 ] && echo ' (stopped by timeout)')"
    echo "[$(date +%T)] $line"
    echo "$line" >> "$SUMMARY"
    return $rc
}
left() { echo $((BUDGET_S - (SECONDS - START))); }

# 1. The wheels.
if [ -d "$WHEELS" ]; then
    step "1 install wheels from $WHEELS" "$INSTALL_S" "$OUT/install.log" \
        "$PY" -m pip install --no-index --find-links "$WHEELS" ${PIP_EXTRA:-} "${PACKAGES[@]}" \
        || die "pip could not install ${PACKAGES[*]} from $WHEELS (last line of $OUT/install.log: $(tail -n 1 "$OUT/install.log")); the wheels must be for this Python ($("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null)) on manylinux x86_64: download them again as the header of benchmarks/gpu_check.sh says."
elif "$PY" -c "$IMPORTS" > /dev/null 2>&1; then
    echo "1 install wheels: no folder $WHEELS, and ${PACKAGES[*]} are importable already: skipped" | tee -a "$SUMMARY"
else
    die "gymnasium, ale-py, tyro or tensorboard is not importable and there is no wheels folder at $WHEELS: download it on a machine with network as the header of benchmarks/gpu_check.sh says (Python $("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null))."
fi
timeout 60 "$PY" -c "$IMPORTS" > "$OUT/imports.log" 2>&1 \
    || die "after the install, ${PACKAGES[*]} still do not import: $(tail -n 1 "$OUT/imports.log")"
[ $INSTALL_ONLY -eq 1 ] && { echo "installed: ${PACKAGES[*]} import with $PY"; exit 0; }

# 2. The card and the versions.
{
    command -v nvidia-smi > /dev/null && timeout 30 nvidia-smi
    timeout 60 "$PY" - <<'EOF'
import platform, sys, torch, gymnasium, ale_py, tyro
p = torch.cuda.get_device_properties(0)
print(f"python {platform.python_version()}, torch {torch.__version__}, CUDA {torch.version.cuda}, "
      f"cuDNN {torch.backends.cudnn.version()}, gymnasium {gymnasium.__version__}, ale-py {ale_py.__version__}, "
      f"tyro {tyro.__version__}")
print(f"GPU: {p.name}, {p.total_memory / 2**30:.0f} GiB, {p.multi_processor_count} SMs, capability {p.major}.{p.minor}; "
      f"{torch.get_num_threads()} CPU threads")
EOF
} > "$OUT/gpu.txt" 2>&1
grep -E '^(python|GPU:)' "$OUT/gpu.txt" | tee -a "$SUMMARY"

# 3. The speed table. TF32 rows where the scripts have --precision tf32, fp32 (plain) ones before that.
if grep -Eq 'precision: Literal\[[^]]*"tf32"' "$ROOT/pqn_hadamax.py"; then F32=tf32; else
    F32=fp32; echo "note: pqn_hadamax.py has no --precision tf32 yet: the rows use fp32" | tee -a "$SUMMARY"; fi
ROWS=(pqn:hadamax:$F32 pqn:hadamax:bf16 pqn:nature:$F32 pqn:hadamax:$F32+compile pqn:hadamax:bf16+compile)
speed_s=$(( $(left) - PONG_S - 2 * GRACE_S ))
if [ "$speed_s" -lt 60 ]; then
    echo "3 speed.py: skipped, only ${speed_s} s left before the Pong run" | tee -a "$SUMMARY"
else
    step "3 speed.py --quick (${ROWS[*]})" "$speed_s" "$OUT/speed.log" \
        "$PY" "$ROOT/benchmarks/speed.py" --quick --device cuda --rows "${ROWS[@]}" --timeout 200 \
        --json "$OUT/speed.json" --markdown "$OUT/speed.md"
fi

# 4. Three minutes of Pong, as a user runs it (the script's default precision on CUDA).
pong_s=$(( $(left) - GRACE_S ))
[ "$pong_s" -gt "$PONG_S" ] && pong_s=$PONG_S
mkdir -p "$OUT/pong"
(cd "$OUT/pong" && step "4 pqn_hadamax.py Pong-v5, $PONG_STEPS steps" "$pong_s" "$OUT/pong.log" \
    "$PY" "$ROOT/pqn_hadamax.py" --env-id Pong-v5 --total-timesteps "$PONG_STEPS" --seed 1)

# 5. The summary.
last="$(grep -E '^step ' "$OUT/pong.log" | tail -n 1)"
sps="$(echo "$last" | sed -nE 's/.*SPS +([0-9,]+).*/\1/p' | tr -d ,)"
{
    echo "Pong, last progress line: ${last:-none (see pong.log)}"
    [ -n "$sps" ] && echo "Hadamax-PQN on Pong: $sps agent steps/s against the target of $TARGET_SPS: $( [ "$sps" -ge $TARGET_SPS ] && echo met || echo NOT met)"
    echo "total: $((SECONDS - START)) s"
    echo
    cat "$OUT/speed.md" 2>/dev/null || echo "no speed table (see speed.log)"
} >> "$SUMMARY"
echo
cat "$SUMMARY"
