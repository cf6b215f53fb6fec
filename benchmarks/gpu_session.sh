#!/usr/bin/env bash
# Runs benchmark stages on a GPU machine in one go (a bare GPU image lacks
# mujoco, grain and tyro: carry a .whl/ folder of wheels for them and for
# docstring-parser, typeguard, shtab, dacite (train.config imports it), tensorboardx (the
# `checks` stage's tests/test_train.py imports train.loop) and tokamax). Usage:
#   bash benchmarks/gpu_session.sh STAGE[:SECONDS] ...
# Stages: checks mask mask8 decode advance kv_small kv_graphs kv_base kv_serving_small kv_serving_base packed train gemm env eval data serve paper. Logs and RESULTS.md go to $OUT.
# advance: base's cache-writing attention call alone, the block-sparse kernel over a sweep of
#   fwd_key_splits; it writes base's fastest as $OUT/advance_blocks.txt, which both kv_serving_*
#   stages then run as --advance-blocks rows beside the unsplit kernel (fwd_key_splits=1; the
#   presets' own advance_attention_blocks are the plain rows). H200 and H100, 2026-12-24: 64-82 s.
# $STAGE_ARGS (upper case, e.g. TRAIN_ARGS="--experiments base_pi05 --batch-sizes 4") is appended
#   to a stage's command; each stage's full command is the first line of $OUT/STAGE.log.
# A stage may carry a tag, STAGE.TAG (e.g. train.cublas), to run it again in another process:
#   its log is $OUT/STAGE.TAG.log, its arguments $STAGE_TAG_ARGS (else $STAGE_ARGS), and
#   $TAG_XLA_FLAGS (e.g. CUBLAS_XLA_FLAGS=--xla_gpu_enable_triton_gemm=false) is added to XLA_FLAGS.
# The GPU host returns only a few files (8 of 12 in one 2026-12-13 H200 run; the rest were dropped
#   for their count), so $OUT holds only device.txt, the stage logs, RESULTS.md and what the
#   stages write there themselves; profiler traces stay on the machine unless KEEP_TRACES=1.
# serve: benchmarks/serve_load.py (`small`, random weights, 1 and 8 clients, batched), which imports
#   the environments: carry the mujoco, mujoco-core, mujoco-mjx and trimesh wheels too (mujoco-studio,
#   the viewer, is not needed). serve.checkpoint with SERVE_CHECKPOINT_ARGS="--cache-backends
#   checkpoint" times the cache's backends as trained beside the default (fastest).
# paper: experiments/paper_tables.py (plus $PAPER_ARGS) into /tmp/paper;
#   its report, logs, curves and evaluation files (not data or checkpoints) come back
#   as $OUT/paper.tar.gz.
# Measured on an H100 (2026-12-12), to size the limits: `train` compiles `small` in 51 s and
# then needs ~10 s more; `base_pi05` was never reached in 100 s. `kv_small` measured all four
# modes at K=1 and K=2 in ~55 s. `env` at batch 1024 + 4096 took ~80 s. `mask8` (checks + 5
# backends) took 56 s. `packed` compiles K+1 steps per K: allow minutes. `paper` with 4
# variants at --parallel 4 took 414 s after 64 s of data (run b, experiments/RESULTS.md).
# H100, 2026-12-13: `mask` (checks + all K and D, 4 backends) needs more than 240 s (it was cut
# after its last row, before writing RESULTS.md); `packed --attention pallas` with `mask:240`
# took 434 s in one run; `kv_small` with 5 modes, parts and 2 profiles at K=1/8 plus
# `eval` small@2048 took 211 s; `kv_base` (base, K=1/8, 3 modes) 43 s; `train` with three
# base_pi05 rows that ran out of memory 140 s; `mask` tuning at E=256 (5 candidates, K=1/8)
# about 100 s. H100, 2026-12-13 run b: `mask --model base --tune` with 19 sweep candidates took ~190 s,
# a base_pi05 `train` row with a profile ~100 s (compile 57-83 s), `train.small` ~70 s.
# H100, 2026-12-23: `decode` (base, K=1/8, 12 tile candidates, one call per dispatch) 142 s;
#   `base` in kv_cache.py compiles each (mode, K) in ~25-35 s.
# H200, 2026-12-24: kv_cache.py `base` with 2 serving-weights modes at K=1/8 took 59 s,
#   `small` with 3 modes 27 s (`kv_serving_*` run those rows, the goal's same-run ratios).
#   With --advance-blocks rows: kv_serving_base (3 rows) 98 s on an H200 and 160 s on an H100,
#   kv_serving_small (5 rows, H200) about 40 s, (4 rows and a profile of one mode, H100) about 70 s.
# To time a stage at an older commit beside the current code on one machine, unpack that
#   commit's package into an untracked folder with today's benchmarks beside it
#   (`mkdir old && git archive COMMIT reflective_jax | tar x -C old && cp -r benchmarks old/`),
#   and in the same command: `ln -s ../.whl old/.whl; (cd old && OUT=$OUT/old bash benchmarks/gpu_session.sh STAGE)`.
#   Tar $OUT's folders before the command ends: files more than two folders down do not come back.
# H100, 2026-12-24: `checks` with CHECKS_ARGS="-k 'gpu_kernels_match or grouped_dkv'" (six tests)
#   took ~70 s; `mask8` with `--backends pallas,cudnn,tokamax --prepared` ~80 s, a
#   `--backends pallas --prepared --blocks ...` run ~50 s, `--ks 1,2` with three backends ~55 s.
#   `checks` over tests/test_kernels.py alone (its 14 GPU tests) about 200 s on an H200; `mask8 --model base
#   --backends pallas,cudnn` ~60 s; a base_pi05 `train` row (3 steps) 83-100 s.
# H100, 2026-12-25: a base_pi05 `train` row (3 steps) 58-70 s, and 74 s with a profile and
#   --hlo-dir; `checks` with CHECKS_ARGS="-k 'backward_options and delta'" (two tests) 40 s;
#   H200: a reflective_k8 `train` row (batch 32, 6 steps) about 70 s; a base_pi05 `train`
#   row with --layer-loop explicit (and --keep-mlp-layers N) 75-82 s.
# H100, 2026-12-25 (late): a base_pi05 `train` row 60-80 s (explicit loop, kept layers or
#   not, and the layer scan); `checks` with CHECKS_ARGS="-k explicit_layer_loop" ~50 s.
# GPU memory: jax takes $XLA_PYTHON_CLIENT_MEM_FRACTION of the card, 0.95 unless set: a
#   base_pi05 step (72.0 GiB peak) does not fit an H100 at 0.9 (2026-12-23).
# A stage cut by its limit keeps only what it printed: every script prints each row as it
# is measured.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
S=$(mktemp -d)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$S" .whl/*.whl \
  > "$S/pip.log" 2>&1 || { echo "wheel install failed"; tail "$S/pip.log"; }
# tokamax imports xprof but never uses it here (a 30 MB wheel): stub it.
mkdir -p "$S/xprof/cli"; touch "$S/xprof/__init__.py" "$S/xprof/cli/__init__.py"
echo 'get_kernel_stats_tool = None' > "$S/xprof/cli/tools.py"
export PYTHONPATH="$S:$PWD" PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.95}
nvidia-smi -L | tee "$OUT/device.txt"
# DEFAULT, and the advance stage's fastest block-sparse fields if it ran and they differ.
advance_blocks() {
  local best; best=$(tr -d '\n' 2>/dev/null < "$OUT/advance_blocks.txt")
  printf '%s' "$1"; [ -n "$best" ] && [ "$best" != "$1" ] && printf ' %s' "$best"; echo; return 0
}
for spec in "$@"; do
  stage=${spec%%:*}; limit=${spec#*:}; tag=""
  case $stage in *.*) tag=${stage#*.}; stage=${stage%%.*} ;; esac
  if [ "$limit" = "$spec" ]; then   # default limits, from H100 runs on 2026-12-12 (see header)
    case $stage in
      mask) limit=300 ;; mask8) limit=120 ;; decode) limit=180 ;; kv_small) limit=200 ;; kv_graphs) limit=120 ;; kv_base) limit=400 ;;
      kv_serving_small) limit=120 ;; kv_serving_base) limit=300 ;; advance) limit=150 ;;
      packed) limit=300 ;; train) limit=420 ;; env) limit=150 ;; eval) limit=300 ;;
      data) limit=120 ;; paper) limit=540 ;; *) limit=120 ;;
    esac
  fi
  echo "=== $stage${tag:+.$tag} (limit ${limit}s) $(date +%T)"
  case $stage in
    mask) cmd="python3 benchmarks/mask_kernels.py --ks 1,2,4,8,16 --head-dims 128,256 --no-tune --json $OUT/mask_kernels.json --results benchmarks/RESULTS.md" ;;
    mask8) cmd="python3 benchmarks/mask_kernels.py --ks 8 --head-dims 128 --no-tune --kv-heads 0 --json $OUT/mask_kernels.json --results benchmarks/RESULTS.md" ;;
    decode) cmd="python3 benchmarks/decode_kernel.py --model base --ks 1 8 --best $OUT/decode_tiles.txt" ;;
    kv_small) cmd="python3 benchmarks/kv_cache.py --models small --ks 1 2 4 8 --modes fast exact full --parts --write --plot benchmarks/kv_cache_latency.png" ;;
    kv_graphs) cmd="python3 benchmarks/kv_cache.py --models small --ks 1 8 --modes fast 'fast, split' --cuda-graphs --plot $OUT/kv_graphs.png" ;;
    kv_base) cmd="python3 benchmarks/kv_cache.py --models small base --ks 1 2 4 8 --modes fast exact --iters 5 --write --plot benchmarks/kv_cache_latency.png" ;;
    advance) cmd="python3 benchmarks/decode_kernel.py --model base --ks 1 8 --calls advance --candidates 64,256,32,4 --best-pallas $OUT/advance_blocks.txt" ;;
    kv_serving_small) cmd="python3 benchmarks/kv_cache.py --models small --ks 1 8 --modes 'fast, decode, serving weights' 'fast, decode, decode advance, serving weights' 'fast, decode, pallas advance, serving weights' --advance-blocks $(advance_blocks fwd_key_splits=1) --iters 20" ;;
    kv_serving_base) cmd="python3 benchmarks/kv_cache.py --models base --ks 1 8 --modes 'fast, decode, pallas advance, serving weights' --advance-blocks $(advance_blocks fwd_key_splits=1) --iters 10" ;;
    packed) cmd="python3 benchmarks/packed_vs_separate.py --model small --ks 2 4 8 --batch 8 --write" ;;
    train) cmd="python3 benchmarks/train_throughput.py" ;;
    checks) cmd="env JAX_PLATFORMS= python3 -m pytest -m gpu tests/test_kernels.py tests/test_model.py tests/test_train.py -q" ;;
    gemm) cmd="python3 benchmarks/gemm_shapes.py --model base --batch 4" ;;
    env) cmd="python3 benchmarks/env_throughput.py --batches 1 64 1024 4096 --out benchmarks/RESULTS.md" ;;
    eval) cmd="python3 benchmarks/eval_throughput.py --batches 64 256 1024 2048" ;;
    data) cmd="python3 benchmarks/data_throughput.py" ;;
    serve) cmd="python3 benchmarks/serve_load.py --model small --clients 1 8 --chunks 20 --modes batched" ;;
    paper) cmd="python3 -m experiments.paper_tables --out /tmp/paper" ;;
    *) echo "unknown stage $stage"; continue ;;
  esac
  extra_var="$(echo "$stage" | tr a-z A-Z)_ARGS"                       # e.g. TRAIN_ARGS
  tag_var="$(echo "${stage}_$tag" | tr a-z A-Z)_ARGS"                  # e.g. TRAIN_CUBLAS_ARGS
  [ -n "$tag" ] && [ -n "${!tag_var:-}" ] && extra_var=$tag_var
  cmd="$cmd ${!extra_var:-}"; flags="${XLA_FLAGS:-}"
  if [ -n "$tag" ]; then flags_var="$(echo "$tag" | tr a-z A-Z)_XLA_FLAGS"; flags="$flags ${!flags_var:-}"; fi
  log="$OUT/$stage${tag:+.$tag}.log"
  echo "\$ XLA_FLAGS='$flags' $cmd" > "$log"
  XLA_FLAGS="$flags" eval timeout "$limit" $cmd >> "$log" 2>&1; rc=$?
  echo "--- $stage${tag:+.$tag} rc=$rc"; tail -n 25 "$log"
done
if [ -d /tmp/paper ]; then
  eval python3 -m experiments.paper_tables --out /tmp/paper ${PAPER_ARGS:-} --stages report \
    > "$OUT/paper_report.log" 2>&1
  tar czf "$OUT/paper.tar.gz" --exclude=data --exclude=checkpoints --exclude=.jax_cache -C /tmp paper
fi
# Files nested deeply under $OUT do not come back from the GPU host (profiler output is DIR/plugins/profile/DATE/...):
# copy each perfetto trace to $OUT/traces/<DIR relative to $OUT, / as _>.perfetto_trace.json.gz
# (profile_summary.py reads such a file directly), and drop the deep copies.
# Without KEEP_TRACES=1 the profile directories are removed instead (their summaries are in the logs).
find "$OUT" -path "$OUT/traces" -prune -o -name perfetto_trace.json.gz -print | while read -r f; do
  rel=${f#"$OUT"/}; name=$(echo "${rel%%/plugins/*}" | tr / _)
  if [ "${KEEP_TRACES:-0}" = 1 ]; then
    mkdir -p "$OUT/traces" && cp "$f" "$OUT/traces/$name.perfetto_trace.json.gz"
  fi
  rm -rf "$OUT/${rel%%/plugins/*}"
done
cp benchmarks/RESULTS.md "$OUT/RESULTS.md"
# the plot only if a stage of this call drew it (newer than the wheel install)
[ benchmarks/kv_cache_latency.png -nt "$S/pip.log" ] && cp benchmarks/kv_cache_latency.png "$OUT/"
exit 0
