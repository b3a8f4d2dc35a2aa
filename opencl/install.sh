#!/usr/bin/env bash
# Installs the other OpenCL implementations this machine can reach into .opencl/ (git-ignored),
# never into the system: nothing is written to /etc/OpenCL/vendors or /usr.
#
#   .opencl/intel/               Intel's CPU runtime from pip (intel-opencl-rt, plus
#                                intel-cmplr-lib-rt, which it needs but does not declare)
#   .opencl/debian/root/         Debian packages unpacked (dpkg -x), where apt has them: PoCL 3.1
#                                (pocl-opencl-icd's library) and Oclgrind
#   .opencl/vendors/NAME/        one ICD folder per implementation, for OCL_ICD_VENDORS: NAME.icd
#                                (the absolute path of its library; the .icd files the packages
#                                ship point at system or placeholder paths) and `env` (the
#                                variables it needs, one KEY=VALUE a line)
#   .opencl/vendors/none/        empty: only the pip PoCL that pyopencl's own loader always adds
#
# Idempotent; a part that cannot be installed is skipped with one line saying why.
# Usage: bash opencl/install.sh   (make test-opencl runs it, then opencl/check.py)
set -u
ROOT=$(cd "$(dirname "$0")/.." && pwd)
DEST="$ROOT/.opencl"
PY="${PY:-$ROOT/.venv/bin/python}"
# Intel's runtime as the `intel-cpu` extra pins it (one version for both uses)
INTEL_PACKAGES=$("$PY" -c "
try:
    import tomllib
except ImportError:     # Python 3.10: the engine's own dependency
    import tomli as tomllib
print(' '.join(tomllib.load(open('$ROOT/pyproject.toml', 'rb'))['project']['optional-dependencies']['intel-cpu']))")
mkdir -p "$DEST/vendors/none" "$DEST/debian/debs" "$DEST/debian/root"

say() { echo "install-opencl: $*"; }

vendor() {   # vendor NAME LIBRARY [KEY=VALUE...]: the ICD folder of one implementation
    local name=$1 lib=$2
    shift 2
    mkdir -p "$DEST/vendors/$name"
    echo "$lib" > "$DEST/vendors/$name/$name.icd"
    printf '%s\n' "$@" > "$DEST/vendors/$name/env"
    say "$name: $lib"
}

# -- Intel's CPU runtime (pip) -------------------------------------------------------------------
intel_lib="$DEST/intel/lib/libintelocl.so"
if [ ! -e "$intel_lib" ]; then
    "$PY" -m pip install -q --disable-pip-version-check --no-warn-script-location \
        --prefix "$DEST/intel" $INTEL_PACKAGES \
        > "$DEST/intel-pip.log" 2>&1 || say "intel-cpu skipped: pip install failed (.opencl/intel-pip.log)"
fi
# its libraries find each other by RUNPATH $ORIGIN; its own .icd names /opt/anaconda1anaconda2anaconda3
[ -e "$intel_lib" ] && vendor intel-cpu "$intel_lib"

# -- Debian packages (apt-get download + dpkg -x) ---------------------------------------------------
installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
have_candidate() { apt-cache policy "$1" 2>/dev/null | grep -q "Candidate: [0-9]"; }

# The packages to unpack for ROOTS: the roots and, recursively, their runtime library
# dependencies (lib*, not -dev, not the 32-bit ones) that the system does not have. Tools
# they depend on (clang for PoCL) are not followed: the libraries compile in-process.
closure() {
    local -A seen=()
    local queue=("$@") pkg dep out=()
    while [ ${#queue[@]} -gt 0 ]; do
        pkg=${queue[0]}
        queue=("${queue[@]:1}")
        [ -n "${seen[$pkg]:-}" ] && continue
        seen[$pkg]=1
        installed "$pkg" && continue
        out+=("$pkg")
        for dep in $(apt-cache depends --no-recommends --no-suggests --no-conflicts --no-breaks \
                         --no-replaces --no-enhances "$pkg" 2>/dev/null |
                     sed -n 's/^ *|\?Depends: \([a-z0-9][^ ]*\)$/\1/p'); do
            case $dep in
            *-dev | lib32* | libx32* | *-i386) ;;
            lib*) queue+=("$dep") ;;
            esac
        done
    done
    printf '%s\n' "${out[@]}"
}

unpack() {   # unpack PACKAGE...: download what is missing into debs/, unpack into root/
    local pkg deb
    for pkg in "$@"; do
        deb=$(ls "$DEST/debian/debs/${pkg}_"*.deb 2>/dev/null | head -n 1)
        if [ -z "$deb" ]; then
            (cd "$DEST/debian/debs" && apt-get download -q "$pkg" > /dev/null 2>&1) || return 1
            deb=$(ls "$DEST/debian/debs/${pkg}_"*.deb | head -n 1)
        fi
        dpkg-deb -x "$deb" "$DEST/debian/root" || return 1
    done
}

if ! command -v apt-get > /dev/null; then
    say "pocl-3.1, oclgrind, rusticl skipped: no apt-get on this machine"
else
    if ! have_candidate pocl-opencl-icd && [ "$(id -u)" = 0 ]; then
        apt-get update -qq > /dev/null 2>&1 || say "apt-get update failed"
    fi
    multiarch=$(dpkg-architecture -qDEB_HOST_MULTIARCH 2>/dev/null || gcc -print-multiarch)
    libdir="$DEST/debian/root/usr/lib/$multiarch"
    libpath="LD_LIBRARY_PATH=$libdir"
    for part in "pocl-3.1 libpocl2" "oclgrind oclgrind"; do
        set -- $part
        name=$1 root=$2
        if ! have_candidate "$root"; then
            say "$name skipped: apt has no $root (apt-get update as root may help)"
            continue
        fi
        # shellcheck disable=SC2046
        if ! unpack $(closure "$root") "$root"; then
            say "$name skipped: apt-get download of $root or a dependency failed"
            continue
        fi
        case $name in
        pocl-3.1)
            lib=$(ls "$libdir"/libpocl.so.[0-9]* 2>/dev/null | head -n 1)
            # its private cache, so the pip PoCL's and this one's never meet
            [ -n "$lib" ] && vendor "$name" "$lib" "$libpath" "POCL_CACHE_DIR=$DEST/cache/pocl-3.1" ;;
        oclgrind)
            lib=$(find "$DEST/debian/root" -name liboclgrind-rt-icd.so | head -n 1)
            # its checks: out-of-bounds accesses always, data races on request
            [ -n "$lib" ] && vendor "$name" "$lib" "$libpath" "OCLGRIND_DATA_RACES=1" ;;
        esac
    done
fi
# Mesa's rusticl (mesa-opencl-icd) reads libclc from the fixed path /usr/lib/clc, which an
# install that leaves the system alone cannot provide.
say "rusticl skipped: it loads libclc only from /usr/lib/clc, outside .opencl/"
exit 0
