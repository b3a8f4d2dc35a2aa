#!/usr/bin/env bash
# One short run on a GPU machine without network access: find NVIDIA's OpenCL, install the
# engine from wheels copied along (nothing can be fetched there), validate every kernel on
# that device and time it. Results go to $OUT.
#
#   here:  make device-wheels          # cp312 wheels of pyopencl + openexr -> .device/wheels
#   there: with the checkout and .device/ copied over, `bash bench/device_check.sh` (~9 min at most)
#   dry run here (CPU, this venv): SKIP_INSTALL=1 DEVICE=pthread PY=.venv/bin/python bash bench/device_check.sh
set -u
OUT=${OUT:-/tmp/device-check}
DEVICE=${DEVICE:-NVIDIA}
PY=${PY:-python3}
mkdir -p "$OUT"
log() { echo "== $(date -u +%H:%M:%S) $*"; }

log "OpenCL libraries and ICD files"
ldconfig -p | grep -i opencl
ls -l /etc/OpenCL/vendors 2>/dev/null && cat /etc/OpenCL/vendors/*.icd 2>/dev/null
if ! grep -qs nvidia /etc/OpenCL/vendors/*.icd; then
    # no ICD file names NVIDIA's library: point the wheel's ICD loader at it directly
    lib=$(ldconfig -p | awk '/libnvidia-opencl\.so/ {print $NF; exit}')
    [ -n "$lib" ] || lib=$(find /usr /opt -name 'libnvidia-opencl.so*' 2>/dev/null | head -1)
    if [ -n "$lib" ]; then
        mkdir -p /tmp/ocl-vendors && echo "$lib" > /tmp/ocl-vendors/nvidia.icd
        export OCL_ICD_VENDORS=/tmp/ocl-vendors
        log "using $lib through OCL_ICD_VENDORS"
    fi
fi

if [ -z "${SKIP_INSTALL:-}" ]; then
    log "install (no index: the carried wheels and this checkout)"
    $PY -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/giga-deps \
        .device/wheels/*.whl . || exit 1
    export PYTHONPATH=/tmp/giga-deps
fi

step() {  # step NAME SECONDS CMD...: run with a time limit, keep going on failure
    local name=$1 limit=$2; shift 2
    log "$name"
    timeout "$limit" "$@" 2>&1 | tee "$OUT/$name.log" | tail -25
}
# -P: the checkout's own giga_tof_cl/ (its kernels are mapped in by the install) must not
# shadow the installed package
step devices 60 $PY -P -m giga_tof_cl devices --json
step validate 240 $PY -P -m giga_tof_cl validate --device "$DEVICE" --json "$OUT/validate.json"
step profile 90 $PY -P -m giga_tof_cl profile --device "$DEVICE" --model giga-tof-dvtof \
    --frames 50 --json "$OUT/profile.json"
step engine_vs_torch 240 $PY bench/engine_vs_torch.py --device "$DEVICE" --reps 9 \
    --out "$OUT/engine_vs_torch.json"
log done
