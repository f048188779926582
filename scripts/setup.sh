#!/usr/bin/env bash
# Creates the project's virtual environment and installs everything it needs.
# Idempotent: run it again and it only adds what is missing.
#   - libLLVM 19 for Mitsuba's llvm_ad_rgb variant (LLVM 14/15 crash with
#     "LLVM ERROR: Cannot select"), through apt where it is missing;
#   - torch: kept if the base Python already has one (a CUDA build, say),
#     otherwise the CPU wheel torch==2.13.0;
#   - the project itself, editable, with its test extras;
#   - the C++ CPU kernel of the deformable convolution (fdn/nn/csrc, g++ against
#     the installed torch); where it cannot be built a warning says so and fdn
#     uses its pure-torch path.
set -euo pipefail
VENV=${1:-.venv}
PYTHON=${PYTHON:-python3}

have_llvm19() {
    # Not `grep -q`: it exits at the first match, ldconfig then dies of SIGPIPE and
    # pipefail makes the whole check fail even where LLVM 19 is installed.
    ldconfig -p 2>/dev/null | grep -E 'libLLVM(-19|\.so\.19)' >/dev/null && return 0
    compgen -G '/usr/lib/*/libLLVM-19.so*' >/dev/null || compgen -G '/usr/lib/*/libLLVM.so.19*' >/dev/null \
        || compgen -G '/usr/lib/llvm-19/lib/libLLVM*.so*' >/dev/null
}
if ! have_llvm19; then
    echo "[setup] libLLVM 19 missing: installing libllvm19 with apt"
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19
    elif command -v sudo >/dev/null && command -v apt-get >/dev/null; then
        sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19
    else
        echo "[setup] WARNING: cannot install libllvm19 (no root/apt); Mitsuba rendering will not work" >&2
    fi
fi

if [ ! -x "$VENV/bin/python" ]; then
    if "$PYTHON" -c "import torch" >/dev/null 2>&1; then
        echo "[setup] base Python has torch $("$PYTHON" -c 'import torch; print(torch.__version__)'): keeping it"
        "$PYTHON" -m venv --system-site-packages "$VENV"
    else
        "$PYTHON" -m venv "$VENV"
    fi
fi
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
    echo "[setup] installing torch==2.13.0 (CPU)"
    $PIP install -q torch==2.13.0
fi
$PIP install -q -e ".[test]"
"$VENV/bin/python" -m fdn.nn.build
echo "[setup] done: $("$VENV/bin/python" -c 'import torch, mitsuba; print("torch", torch.__version__, "mitsuba", mitsuba.__version__)')"
