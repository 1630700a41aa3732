#!/usr/bin/env bash
# benchmarks/gpu_check.sh OUTDIR — the first GPU figures of this repo, in under 10 minutes on an H100.
#
#     bash benchmarks/gpu_check.sh OUTDIR                  # the check (refuses when no GPU is visible)
#     bash benchmarks/gpu_check.sh --install-only OUTDIR   # only step 1: install the wheels, log to OUTDIR
#     GPU_CHECK_DRY_RUN=1 bash benchmarks/gpu_check.sh OUTDIR   # the plan: every step and speed row in
#                                                          # order with its limit; runs and writes nothing
#
# For a CUDA machine with a CUDA build of torch preinstalled (2.11 or later), numpy and tensorboard, but
# none of gymnasium, ale-py or tyro, and no network (this workplace's GPU image: Python 3.12). It
#   0. refuses, in one line and before writing anything, when torch sees no GPU;
#   1. installs the wheels benchmarks/gpu_wheels.txt names from the wheels folder beside this script
#      (benchmarks/wheels/, or $GPU_CHECK_WHEELS) with `pip install --no-index --find-links`; where pip
#      may not write into the interpreter's environment, with `--target OUTDIR/site --no-deps` instead,
#      and PYTHONPATH=OUTDIR/site for every later step (skipped when they import and no folder is there);
#   2. writes the card, driver and versions to OUTDIR/gpu.txt;
#  3a. runs `benchmarks/compile_check.py --device cuda`: DQN, C51 and Rainbow each run a short Breakout run
#      eagerly and with --compile (CUDA graphs), the riskiest code on a GPU first; a row passes when both end,
#      the losses are finite and the first agrees within TF32's tolerance: OUTDIR/compile.md, compile.json,
#      compile.log, the runs under OUTDIR/compile;
#   3. runs `benchmarks/speed.py --quick --device cuda` for Hadamax-PQN (tf32 and bf16 with --compile, the
#      riskiest, first; then tf32, tf32 with cuDNN autotuned, bf16) and Nature-PQN tf32, each row under
#      its own limit (ROWS and ROW_S below) and started only if it can end within the step:
#      OUTDIR/speed.md (the table), speed.json, speed.log. Rows the time did not allow are listed as
#      "not run"; a row over its limit as timed out;
#   4. runs Hadamax-PQN on Pong for 2 minutes (`timeout` stops it if it is slower than the target of
#      7,400 agent steps/s): OUTDIR/pong.log and the TensorBoard run under OUTDIR/pong/runs;
#   5. writes OUTDIR/summary.txt: each step's wall time and exit status, the table and Pong's last
#      progress line.
# Every step runs under `timeout`, sized so that the whole check ends within 570 s (10 minutes less a
# margin). Each step's wall time is printed as it ends. The dry run prints the same arithmetic with
# DRY_SETUP_S seconds counted for steps 0-2 (10-30 s on a GPU machine; the check itself uses the time
# actually left), so that it shows which rows fit the budget.
#
# THE WHEELS FOLDER. On a machine WITH network (any OS), from the repo root:
#   a. Find the GPU image's Python version, on the GPU machine:
#          python -c 'import sys; print("%d.%d" % sys.version_info[:2])'
#      The wheels must be built for exactly that version (ale-py is compiled per version). The GPU
#      image's glibc must be 2.28 or later, as it is wherever a CUDA torch wheel from PyPI (2.6 or
#      later) runs.
#   b. Download, with X.Y that version (3.12 on this workplace's GPU image):
#          pip download --only-binary=:all: --implementation cp --python-version 3.12 \
#              --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
#              --platform manylinux2014_x86_64 \
#              -d benchmarks/wheels -r benchmarks/gpu_wheels.txt
#      (several --platform flags because numpy 2.3 and later ship manylinux_2_28 wheels only, and pip
#      does not widen manylinux_2_28 to the older tags by itself). benchmarks/gpu_wheels.txt names what
#      the image lacks: gymnasium, farama-notifications, ale-py, tyro, docstring-parser, typeguard.
#      pip also fetches what they need beyond that, which the image already has (numpy, cloudpickle,
#      typing-extensions) and pip leaves alone there:
#          gymnasium: numpy, cloudpickle, typing-extensions, farama-notifications
#          ale-py:    numpy (its ROMs are inside the wheel)
#          tyro:      docstring-parser, typeguard, typing-extensions
#      About 20 MB (4 MB without numpy). A machine without tensorboard (torch.utils.tensorboard in every
#      script, the event reader in speed.py) needs it too: add `tensorboard` to the download line and to
#      gpu_wheels.txt; it pulls absl-py, grpcio, markdown, numpy, packaging, pillow, protobuf, setuptools,
#      tensorboard-data-server, werkzeug -> markupsafe (grpcio, pillow, protobuf, markupsafe and
#      tensorboard-data-server are compiled per Python version too).
#      That is every import of the four scripts and of speed.py beyond the standard library and torch;
#      moviepy (--capture-video) and wandb (--track) are optional and not used here. Not sure of the
#      version? Run b. once per candidate version into the same folder: pip install picks the wheels
#      that fit.
#   c. Copy the repo with benchmarks/wheels/ to the GPU machine (the folder is in .gitignore).
#
# Environment: PYTHON (the interpreter; default python, else python3), GPU_CHECK_WHEELS (the wheels
# folder), PIP_EXTRA (more pip install flags, e.g. --user or --break-system-packages);
# GPU_CHECK_DRY_RUN=1 (the plan above); GPU_CHECK_BUDGET_S and GPU_CHECK_PONG_S (570 and 120: the whole
# check's and the Pong run's seconds), e.g. to see in a dry run what a longer or shorter check fits.

set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-$(command -v python || command -v python3 || echo python)}"
WHEELS="${GPU_CHECK_WHEELS:-$ROOT/benchmarks/wheels}"
WHEEL_LIST="$ROOT/benchmarks/gpu_wheels.txt"
PACKAGES="gymnasium, ale-py, tyro and tensorboard"
IMPORTS="import gymnasium, ale_py, tyro, tensorboard; from ale_py.vector_env import AtariVectorEnv; \
from torch.utils.tensorboard import SummaryWriter; \
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator"
BUDGET_S=${GPU_CHECK_BUDGET_S:-570}  # the whole check, under 10 minutes
DRY_RUN=${GPU_CHECK_DRY_RUN:-0}
DRY_SETUP_S=40            # what a dry run counts for steps 0-2 (10-30 s on a GPU machine)
INSTALL_S=60              # each pip try of step 1 (a wheel install takes 5-20 s)
PONG_S=${GPU_CHECK_PONG_S:-120}      # step 4: a 2-minute run, start-up (20-50 s) included
PONG_STEPS=778240         # 190 updates of 128 envs x 32 steps: about 105 s of training at 7,400 steps/s
TARGET_SPS=7400           # twice the paper's A100 figure for Hadamax-PQN
GRACE_S=10                # `timeout -k`: from SIGTERM (speed.py then writes its table) to SIGKILL
# Step 3's rows, riskiest first, and each row's seconds (speed.py --row-timeout): the first row's also
# holds the env-only measurement (136 ale-py envs built serially, 20-30 s), a --compile row's holds
# Inductor's compilation (in learner-only; the end-to-end run then finds most of it in Inductor's cache)
# and the CUDA graphs' recording. A row that cannot end within the step is not started, so rows 4-6 run
# only when the ones before them end early. +autotune: --no-torch-deterministic, cuDNN's autotuned convs.
ROWS=(pqn:hadamax:tf32+compile pqn:hadamax:bf16+compile pqn:hadamax:tf32 pqn:hadamax:tf32+autotune pqn:hadamax:bf16
      pqn:nature:tf32)
ROW_S=(105 85 50 45 45 40)
# Step 3a's rows (benchmarks/compile_check.py --row-timeout): an eager and a compiled run of each script, the
# compiled one with Inductor's compilation and the recording of its CUDA graphs (acting, training, target).
COMPILE_SCRIPTS=(dqn c51 rainbow)
COMPILE_ROW_S=(70 70 80)
START=$SECONDS

die() { echo "error: $*" >&2; exit 2; }

INSTALL_ONLY=0
if [ "${1:-}" = "--install-only" ]; then INSTALL_ONLY=1; shift; fi
[ $# -eq 1 ] && [ -n "$1" ] || die "usage: bash benchmarks/gpu_check.sh [--install-only] OUTDIR"
OUT="$1"
[ "$DRY_RUN" = 1 ] && [ $INSTALL_ONLY -eq 1 ] && die "GPU_CHECK_DRY_RUN=1 plans the whole check; drop --install-only"

# 0. A GPU, before anything is written.
if [ "$DRY_RUN" = 1 ]; then
    echo "dry run (GPU_CHECK_DRY_RUN=1): nothing runs and nothing is written; budget ${BUDGET_S} s"
    echo "0-2 GPU probe, wheels install, gpu.txt: counted as ${DRY_SETUP_S} s (the check uses the time actually left)"
    DRY_ELAPSED=$DRY_SETUP_S  # the dry run's clock: each step counts as its limit
elif [ $INSTALL_ONLY -eq 0 ]; then
    probe="$(timeout 60 "$PY" -c 'import torch; print(torch.__version__, torch.cuda.is_available())' 2>&1 | tail -n 1)"
    case "$probe" in
        *" True") ;;
        *" False") die "no CUDA GPU is visible to torch ${probe% False} (torch.cuda.is_available() is False): this check measures the GPU, so it stops here; run it on the CUDA machine." ;;
        *) die "torch is not importable with $PY: $probe" ;;
    esac
fi

if [ "$DRY_RUN" != 1 ]; then
    mkdir -p "$OUT" || die "cannot create $OUT"
    OUT="$(cd "$OUT" && pwd)"
    SUMMARY="$OUT/summary.txt"
    : > "$SUMMARY"
fi

# One step: name, its timeout in seconds, its log, the command. Prints and records its wall time. A dry
# run prints the step with its limit and its latest end, and counts it as having run to its limit.
step() {
    local name="$1" limit="$2" log="$3"; shift 3
    if [ "$DRY_RUN" = 1 ]; then
        DRY_ELAPSED=$((DRY_ELAPSED + limit))
        echo "$name: limit ${limit} s, ends by ${DRY_ELAPSED} s"
        return 0
    fi
    local began=$SECONDS rc
    echo "[$(date +%T)] $name (limit ${limit} s) ..."
    timeout -k "$GRACE_S" "$limit" "$@" > "$log" 2>&1
    rc=$?
    local line="$name: $((SECONDS - began)) s, exit $rc$( [ $rc -eq 124 ] && echo ' (stopped by timeout)')"
    echo "[$(date +%T)] $line"
    echo "$line" >> "$SUMMARY"
    return $rc
}
elapsed() { if [ "$DRY_RUN" = 1 ]; then echo "$DRY_ELAPSED"; else echo $((SECONDS - START)); fi; }
left() { echo $((BUDGET_S - $(elapsed))); }
pyver() { "$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null; }

# 1. The wheels: into the interpreter's environment, else (an image pip may not write into) into
#    OUTDIR/site, which PYTHONPATH then puts before the environment for every later step.
if [ "$DRY_RUN" != 1 ]; then
    if [ -d "$WHEELS" ]; then
        if ! step "1 install wheels from $WHEELS" "$INSTALL_S" "$OUT/install.log" \
            "$PY" -m pip install --no-index --find-links "$WHEELS" ${PIP_EXTRA:-} -r "$WHEEL_LIST"; then
            echo "1 pip could not install into the environment of $PY ($(tail -n 1 "$OUT/install.log")): trying --target $OUT/site --no-deps" | tee -a "$SUMMARY"
            step "1 install wheels into $OUT/site" "$INSTALL_S" "$OUT/install-target.log" \
                "$PY" -m pip install --no-index --find-links "$WHEELS" --no-deps --target "$OUT/site" -r "$WHEEL_LIST" \
                || die "pip could not install the wheels $WHEEL_LIST names from $WHEELS (last line of $OUT/install-target.log: $(tail -n 1 "$OUT/install-target.log")); the wheels must be for this Python ($(pyver)) on manylinux x86_64: download them again as the header of benchmarks/gpu_check.sh says."
            export PYTHONPATH="$OUT/site${PYTHONPATH:+:$PYTHONPATH}"
            echo "1 PYTHONPATH=$PYTHONPATH for the steps below" | tee -a "$SUMMARY"
        fi
    elif "$PY" -c "$IMPORTS" > /dev/null 2>&1; then
        echo "1 install wheels: no folder $WHEELS, and $PACKAGES import already: skipped" | tee -a "$SUMMARY"
    else
        die "gymnasium, ale-py, tyro or tensorboard is not importable and there is no wheels folder at $WHEELS: download it on a machine with network as the header of benchmarks/gpu_check.sh says (Python $(pyver))."
    fi
    timeout 60 "$PY" -c "$IMPORTS" > "$OUT/imports.log" 2>&1 \
        || die "after the install, $PACKAGES still do not import: $(tail -n 1 "$OUT/imports.log")"
    [ $INSTALL_ONLY -eq 1 ] && { echo "installed: $PACKAGES import with $PY${PYTHONPATH:+ (PYTHONPATH=$PYTHONPATH)}"; exit 0; }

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
fi

# 3a. --compile against eager in the DQN family: CUDA graphs read after a later replay fail here, not in a run.
compile_s=0
for s in "${COMPILE_ROW_S[@]}"; do compile_s=$((compile_s + s)); done
compile_s=$((compile_s + 5))
if [ "$DRY_RUN" = 1 ]; then
    for i in "${!COMPILE_SCRIPTS[@]}"; do
        echo "    compile ${COMPILE_SCRIPTS[$i]}: limit ${COMPILE_ROW_S[$i]} s"
    done
fi
step "3a compile_check.py (${COMPILE_SCRIPTS[*]})" "$compile_s" "${OUT:-.}/compile.log" \
    "$PY" "$ROOT/benchmarks/compile_check.py" --device cuda --scripts "${COMPILE_SCRIPTS[@]}" \
    --row-timeout "${COMPILE_ROW_S[@]}" --out "${OUT:-.}/compile" --markdown "${OUT:-.}/compile.md" \
    --json "${OUT:-.}/compile.json"

# 3. The speed table. TF32 rows where the scripts have --precision tf32, fp32 (plain) ones before that.
if ! grep -Eq 'precision: Literal\[[^]]*"tf32"' "$ROOT/pqn_hadamax.py"; then
    ROWS=("${ROWS[@]//tf32/fp32}"); echo "note: pqn_hadamax.py has no --precision tf32 yet: the rows use fp32"
fi
speed_s=$(( $(left) - PONG_S - 2 * GRACE_S ))
if [ "$speed_s" -lt 60 ]; then
    echo "3 speed.py: skipped, only ${speed_s} s left before the Pong run"
    [ "$DRY_RUN" = 1 ] || echo "3 speed.py: skipped, only ${speed_s} s left before the Pong run" >> "$SUMMARY"
else
    # speed.py's own budget ends 5 s before the step's timeout: the time to write its table.
    speed_args=(--quick --device cuda --rows "${ROWS[@]}" --row-timeout "${ROW_S[@]}" --budget $((speed_s - 5)))
    [ "$DRY_RUN" = 1 ] && "$PY" "$ROOT/benchmarks/speed.py" "${speed_args[@]}" --plan | sed 's/^/    /'
    step "3 speed.py --quick (${ROWS[*]})" "$speed_s" "${OUT}/speed.log" \
        "$PY" "$ROOT/benchmarks/speed.py" "${speed_args[@]}" --timeout 200 \
        --json "$OUT/speed.json" --markdown "$OUT/speed.md"
fi

# 4. Two minutes of Pong, as a user runs it (the script's defaults on CUDA).
pong_s=$(( $(left) - GRACE_S ))
[ "$pong_s" -gt "$PONG_S" ] && pong_s=$PONG_S
if [ "$DRY_RUN" = 1 ]; then
    step "4 pqn_hadamax.py Pong-v5, $PONG_STEPS steps" "$pong_s" -
    echo "5 summary: the check ends by $(( $(elapsed) + GRACE_S )) s at the latest, budget ${BUDGET_S} s (the last step's ${GRACE_S} s from SIGTERM to SIGKILL included)"
    exit 0
fi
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
    echo
    cat "$OUT/compile.md" 2>/dev/null || echo "no --compile table (see compile.log)"
} >> "$SUMMARY"
echo
cat "$SUMMARY"
