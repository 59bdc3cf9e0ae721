#!/usr/bin/env bash
# Make sure a libLLVM that Dr.Jit 1.5 accepts (19 here; 15/16 crash, 14 is refused) is installed.
set -euo pipefail
# the places leafpipe.backend looks for it (any one is enough)
for pattern in '/usr/lib/*/libLLVM-19.so*' '/usr/lib/*/libLLVM.so.19*' '/usr/lib/llvm-19/lib/libLLVM*.so*'; do
  if compgen -G "$pattern" >/dev/null; then
    exit 0
  fi
done
if [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "${DRJIT_LIBLLVM_PATH}" ]; then
  exit 0
fi
if command -v apt-get >/dev/null 2>&1; then
  echo "make setup: installing libllvm19 for Dr.Jit's LLVM backend" >&2
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19
else
  echo "make setup: install LLVM 19's shared library (libLLVM-19.so) and set DRJIT_LIBLLVM_PATH to it" >&2
  exit 2
fi
