#!/usr/bin/env bash
# Runs experiments/calib_tables.py in one call on a GPU machine whose image lacks mujoco,
# grain and tyro (their wheels in .whl/, made by the repository's wheel script; carried),
# and packs what a reader needs to check the figures into $OUT:
#   $OUT/device.txt, $OUT/calib.log (the driver), $OUT/calib.tar.gz (RESULTS.md, plots,
#   per-run config/metrics/norm stats, every results.json/md, probe files, worker logs;
#   no data, checkpoints, GIFs or TensorBoard files), $OUT/NAME.tar per --export package.
# Usage: CALIB_LIMIT=SECONDS bash experiments/calib_gpu.sh [calib_tables flags, no --stages]
# A later call on the same warm machine reuses /tmp/calib (the dataset, finished runs) and
# the compilation cache in /tmp/jax_cache.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
ROOT=${CALIB_OUT:-/tmp/calib}
S=$(mktemp -d)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$S" .whl/*.whl \
  > "$S/pip.log" 2>&1 || { echo "wheel install failed"; tail "$S/pip.log"; }
export PYTHONPATH="$S:$PWD" PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache \
  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1 REFLECTIVE_JAX_COMMIT=${REFLECTIVE_JAX_COMMIT:-unknown}
nvidia-smi -L | tee "$OUT/device.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee -a "$OUT/device.txt"
t0=$(date +%s)
timeout "${CALIB_LIMIT:-540}" python3 -m experiments.calib_tables --out "$ROOT" "$@" \
  --stages generate bounds train > "$OUT/calib.log" 2>&1
echo "driver rc=$? after $(( $(date +%s) - t0 )) s" | tee -a "$OUT/calib.log"
python3 -m experiments.calib_tables --out "$ROOT" "$@" --stages report > "$OUT/report.log" 2>&1
grep -E "^calib:|Error|error" "$OUT/calib.log" | tail -n 40
sed -n '/### Table 2/,/### Commands/p' "$ROOT/RESULTS.md" 2>/dev/null | head -n 80
tar czf "$OUT/calib.tar.gz" -C "$ROOT" --exclude='./data' --exclude='checkpoints' --exclude='./export' \
  --exclude='*.gif' --exclude='tb' --exclude='gifs' . 2>/dev/null
for d in "$ROOT"/export/*/; do
  [ -d "$d" ] && tar cf "$OUT/$(basename "$d").tar" -C "$ROOT/export" "$(basename "$d")"
done
ls -la "$OUT"
